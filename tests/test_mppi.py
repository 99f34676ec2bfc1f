"""mppi.py: cost map, collision indicator and model against hand-computed values, and the
planner's behaviour (braking for walls, speeding in open space, stochasticity, reset)."""
import math
import warnings

import numpy as np
import pytest

import envs
import mppi
from mppi import (MPPI, SCAN_ANGLES, CostMap, MPPIConfig, collision_indicator,
                  capsule_returns, footprint_circles)


def scan_of_points(points):
    """A scan whose only returns are the given (x, y) points in the LiDAR frame."""
    scan = np.full(1081, np.nan)
    for x, y in points:
        i = int(round(math.atan2(y, x) / (2 * math.pi / 1440))) + 540
        scan[i] = math.hypot(x, y)
    return scan


def wall_ahead(distance):
    """A flat wall across the front at x = distance (LiDAR frame)."""
    c = np.cos(SCAN_ANGLES)
    with np.errstate(divide="ignore"):
        r = np.where(c > 0.05, distance / c, np.nan)
    return np.where(r < 20.0, r, np.nan)


def test_footprint_capsule_covers_the_car():
    offsets, radius = footprint_circles(0.58, 0.31, 0.05)
    assert radius == pytest.approx(0.205)
    assert offsets == pytest.approx([-0.2125, 0.0, 0.2125])
    # every point of the 0.58 x 0.31 rectangle is inside the capsule
    xs, ys = np.meshgrid(np.linspace(-0.29, 0.29, 59), np.linspace(-0.155, 0.155, 32))
    d = np.min([np.hypot(xs - o, ys) for o in offsets], axis=0)
    assert d.max() < radius - 0.015  # with at least 1.5 cm to spare


def test_collision_indicator_on_known_scans():
    # LiDAR 0.10 m ahead of the CG: the front circle centre is at x = 0.1125 in its frame
    assert collision_indicator(scan_of_points([(0.1125 + 0.20, 0.0)]))
    assert not collision_indicator(scan_of_points([(0.1125 + 0.21, 0.0)]))
    assert collision_indicator(scan_of_points([(-0.1, 0.20)]))       # beside the car
    assert not collision_indicator(scan_of_points([(-0.1, 0.21)]))
    # LiDAR error codes are no returns: NaN, inf, 0 and below 20 mm never collide
    bad = np.full(1081, np.nan)
    bad[::4], bad[1::4], bad[2::4] = 0.0, np.inf, 0.01
    assert not collision_indicator(bad)
    with pytest.raises(ValueError, match="1081"):
        collision_indicator(np.ones(10))


def test_cost_map_levels_against_hand_computed_values():
    cfg = MPPIConfig()
    cm = CostMap(cfg).build(scan_of_points([(0.5, 0.0)]))
    r_l, w = cm.r_lethal, cfg.clearance
    look = lambda x, y: float(cm.lookup(np.array([x], np.float32), np.array([y], np.float32))[0])
    assert look(0.5, 0.0) == 1.0                  # on the return
    assert look(0.5, r_l - 0.03) == 1.0           # inside the lethal disk
    # on the cone: level = 1 - (d - r_lethal) / clearance (one grid cell of tolerance)
    d = r_l + 0.5 * w
    assert look(0.5, d) == pytest.approx(0.5, abs=0.1)
    assert look(0.5, -(r_l + 0.8 * w)) == pytest.approx(0.2, abs=0.1)
    assert look(0.0, -0.8) == 0.0                 # far from everything
    assert look(-0.5, 0.0) == 0.0                 # behind the car, unseen: free
    cm.build(wall_ahead(0.6))
    assert look(1.0, 0.3) == 1.0                  # behind the wall: unknown, lethal
    assert look(-0.5, 0.0) == 0.0


def test_footprint_lookup_against_hand_computed_capsule():
    cfg = MPPIConfig()
    cm = CostMap(cfg).build(scan_of_points([(0.5, 0.0)]))
    r_l, w = cm.r_lethal, cfg.clearance
    f32 = np.float32

    def level(x, y, yaw):  # poses of the CG in the LiDAR frame
        a = lambda v: np.array([v], f32)
        return float(cm.footprint(a(x), a(y), a(math.cos(yaw)), a(math.sin(yaw)))[0])

    # heading along x: the front circle's centre is 0.2125 m ahead of the CG
    assert level(0.5 - 0.2125 - 0.15, 0.0, 0.0) == 1.0                  # front circle: 0.15 m
    assert level(0.5 + 0.2125 + 0.15, 0.0, 0.0) == 1.0                  # rear circle: 0.15 m
    # beside the return, 0.30 m from the middle circle: on the cone, 1 - (0.30 - r_l) / w
    cone = 1 - (0.30 - r_l) / w
    assert level(0.5, -0.30, 0.0) == pytest.approx(cone, abs=0.1)
    # turned by 90 degrees the capsule lies along y: its front circle is now 0.15 m away
    assert level(0.5, -0.2125 - 0.15, math.pi / 2) == 1.0
    assert level(0.5 - 0.30, -0.2125 - 0.15, math.pi / 2) < 1.0
    # a batch answers like single poses, and a pose beyond the map gets a border cell's level
    xs = np.array([[0.1375, 0.5], [5.0, -5.0]], f32)
    ys = np.array([[0.0, -0.30], [5.0, -5.0]], f32)
    got = cm.footprint(xs, ys, np.ones_like(xs), np.zeros_like(xs))
    assert got[0, 0] == 1.0 and got[0, 1] == pytest.approx(cone, abs=0.1)
    assert np.all((got[1] >= 0) & (got[1] <= 1))


def test_a_warm_solve_allocates_no_large_arrays():
    """Fresh large temporaries cost page faults on every solve (about 0.3 ms of the 1 ms
    budget, measured): the planner keeps its arrays. What remains is the inverse FFT's own
    work space (about 0.1 MB); the planner without reuse peaked at 1.4 MB, and with numpy's
    irfft2 (which ignores out=) and take's default mode (which buffers) at 0.23 MB."""
    import tracemalloc
    planner = MPPI(MPPIConfig(), seed=0)
    scan = wall_ahead(0.8)
    for _ in range(3):
        planner.solve(scan, 1.0, 0.0)
    tracemalloc.start()
    try:
        planner.solve(scan, 1.0, 0.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 192 * 1024, f"a solve allocated {peak / 1024:.0f} KiB"


def test_model_rollout_against_hand_computed_values():
    p = MPPI(MPPIConfig(num_samples=2), seed=0)
    T, dt, L = 10, 0.01, 0.3302
    act = np.zeros((T, 2, 2), np.float32)
    act[:, 0, :] = 2.0                        # hold 2 m/s
    act[:, 1, 1] = 0.1                        # sample 1 holds 0.1 rad
    roll = p.predict(act, 2.0, 0.1, dt)
    x, yaw, v = roll.x, roll.yaw, roll.v
    assert v == pytest.approx(np.full((T, 2), 2.0))
    assert x[-1, 0] == pytest.approx(-0.10 + 2.0 * T * dt, abs=1e-3)  # sample 0 straightens
    rate = 2.0 * math.tan(0.1) / L                                  # sample 1: yaw' = v tan/L
    assert yaw[:, 1] == pytest.approx(rate * dt * np.arange(1, T + 1), rel=1e-4)
    beta = math.atan(0.17145 / L * math.tan(0.1))
    # the heading of a step: the yaw before it plus beta (as cos and sin)
    heading = np.arctan2(roll.sin_heading[:, 1], roll.cos_heading[:, 1])
    assert heading == pytest.approx(beta + rate * dt * np.arange(T), rel=1e-4)
    assert roll.cos_yaw[:, 1] == pytest.approx(np.cos(yaw[:, 1]), abs=1e-6)
    assert roll.sin_yaw[:, 1] == pytest.approx(np.sin(yaw[:, 1]), abs=1e-6)
    # the position: the sum of v dt along each step's heading (the CG starts at -lidar_x)
    assert roll.y[:, 1] == pytest.approx(np.cumsum(2.0 * dt * np.sin(beta + rate * dt * np.arange(T))),
                                         rel=1e-4)
    # speed follows the command with the low-level gain, bounded by a_max
    act[:, 0, :] = 3.0
    v = p.predict(act, 0.5, 0.0, dt).v
    assert v[0, 0] == pytest.approx(0.5 + min(4.755 * 2.5, 9.51) * dt, rel=1e-5)
    # steering slews at sv_max: 0.032 rad per 10 ms step
    act[:, 1, :] = 0.4
    tan_d = p.predict(act, 1.0, 0.0, dt).tan_delta
    assert math.atan(tan_d[0, 0]) == pytest.approx(0.032, rel=1e-4)
    # with a friction limit the yaw rate is at most lateral_accel / |v|: 2.45 / 2 rad/s here,
    # where the kinematic model alone turns at 2 tan(0.1) / L = 0.61 rad/s (unchanged) or, at
    # full lock, 2 tan(0.4189) / L = 2.69 rad/s (limited)
    act[:, 0, :], act[:, 1, :] = 2.0, 0.1
    yaw = p.predict(act, 2.0, 0.1, dt, lateral_accel=2.45).yaw
    assert yaw[-1, 0] == pytest.approx(2.0 * math.tan(0.1) / L * dt * T, rel=1e-4)
    act[:, 1, :] = 0.4189
    yaw = p.predict(act, 2.0, 0.4189, dt, lateral_accel=2.45).yaw
    assert yaw[-1, 0] == pytest.approx(2.45 / 2.0 * dt * T, rel=1e-4)
    # in open space the reward is Eq. (2) alone: sum of w_v v
    p.costmap.build(np.full(1081, np.nan))
    act[:, 0, :], act[:, 1, :] = 2.0, 0.0
    assert p.rollout_reward(act, 2.0, 0.0) == pytest.approx([20.0, 20.0], rel=1e-5)


def solve_many(planner, scan, speed, steering, n):
    return np.array([planner.solve(scan, speed, steering) for _ in range(n)])


def test_wall_straight_ahead_brakes_or_steers_away():
    planner = MPPI(MPPIConfig(temperature=0.1), seed=0)
    scan = wall_ahead(0.9)
    speed = 2.5
    acts = solve_many(planner, scan, speed, 0.0, 5)
    a = acts[-1]
    assert a[0] < speed - 0.5 or abs(a[1]) > 0.25


def test_open_space_accelerates_toward_the_speed_limit():
    planner = MPPI(MPPIConfig(temperature=0.1), seed=0)
    acts = solve_many(planner, np.full(1081, np.nan), 1.0, 0.0, 20)
    assert acts[-5:, 0].mean() > 2.7


def test_small_temperature_makes_repeated_solves_vary_more():
    scan = wall_ahead(1.2)
    spread = {}
    for lam in (0.001, 0.1):
        planner = MPPI(MPPIConfig(temperature=lam), seed=1)
        acts = []
        for _ in range(80):
            planner.reset()  # the same state and warm start every time: only sampling differs
            acts.append(planner.solve(scan, 1.5, 0.0))
        spread[lam] = np.std(acts, axis=0)
    assert spread[0.001][1] > 1.2 * spread[0.1][1]
    assert spread[0.001][0] > spread[0.1][0]


def test_bad_scans_plan_without_failing():
    planner = MPPI(MPPIConfig(), seed=0)
    scan = wall_ahead(1.0)
    scan[::3] = np.nan
    scan[1::7] = np.inf
    scan[2::11] = 0.0
    scan[5::13] = 0.005
    a = planner.solve(scan, 1.0, 0.0)
    assert np.all(np.isfinite(a))
    assert -1.0 <= a[0] <= 3.0 and abs(a[1]) <= 0.4189
    with pytest.raises(ValueError, match="finite"):
        planner.solve(scan, float("nan"), 0.0)


def test_inconsistent_settings_are_refused():
    for kw, name in [({"horizon": 0}, "horizon"), ({"num_samples": 0}, "num_samples"),
                     ({"temperature": 0.0}, "temperature"), ({"temperature": -1.0}, "temperature"),
                     ({"speed_min": 5.0}, "speed_min"), ({"dt": float("nan")}, "dt"),
                     ({"stall_solves": -1}, "stall_solves"), ({"stall_steer": 0.0}, "stall_steer")]:
        with pytest.raises(ValueError, match=name):
            MPPI(MPPIConfig(**kw))


def _wedged_env(seed, **mppi_fields):
    """The car of the capped resets at 4.0 m (docs/calibration.md) as it rested in the replay of
    plain saturating seed 2, episode 48: in contact with both right-hand corners on the wall,
    at rest, the wheels at 0.336 rad with a full-lock command queued. Returns the env, ready
    for its reset."""
    env = envs.make(envs.EnvConfig(wall_radius=4.0, tyre_model="saturating"))
    env.reset(seed=seed)
    car, base = env.unwrapped.car, env.unwrapped.base_policy
    for name, value in mppi_fields.items():
        setattr(base.cfg, name, value)
    car.state = (-3.3271207351654795, 1.9056227964634043, 0.336, 0.0, math.radians(240.25), 0.0,
                 0.17938821143043363)
    car.steer_buffer.extend([-0.4188, -0.4188])
    car.contact = True
    car.readings.extend([car._sense(0.0, 0.0)] * len(car.readings))
    env.unwrapped.reading = car.readings[0]
    assert env.unwrapped.indicator(car.readings[0].scan)
    return env


@pytest.mark.parametrize("seed", [0, 1, 6])
def test_a_wedged_reset_steers_less_after_stall_solves_and_gets_out(seed):
    """At rest against the wall the planner keeps choosing full lock, which swings the rear
    overhang into the wall (tests/test_sim.py): without the stall rule seed 1 runs to the cap
    (seeds 0 and 6 take 738 and 690 steps); with it, 400 solves at rest limit the steering to
    +-0.21 rad and the car is out within 1 s after (433, 435 and 436 steps)."""
    env = _wedged_env(seed)
    commands = []

    class Commands:  # on the env's logging hook, as a TickLog sits
        def record(self, phase, reading, collision, *args, **tick):
            if phase == "reset":
                commands.append(np.array(tick["applied"]))

        def event(self, *args, **kwargs):
            pass

    env.unwrapped.tick_log = Commands()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a reset timeout would warn
        _, info = env.reset()
    assert 400 < info["reset_steps"] <= 450
    # the rule's bound from solve 401 on, until the car is restartable and the count stops
    assert np.abs(np.array(commands[401:421])[:, 1]).max() <= 0.21 + 1e-6
    assert np.abs(np.array(commands[:400])[:, 1]).max() > 0.4  # full lock before it


def test_without_the_stall_rule_the_wedged_reset_runs_to_its_cap():
    env = _wedged_env(1, stall_solves=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, info = env.reset()
    assert info["reset_timeout"] and info["reset_steps"] == 1000


def test_the_stall_rule_counts_only_at_rest_within_one_reset():
    """The count runs over the solves of one env reset with |v| < 0.05 m/s, in a row or not,
    and starts again with the next reset; below stall_solves a solve is the same as without
    the rule (same samples, same plan)."""
    scan = wall_ahead(0.3)  # in contact
    a, b = MPPI(MPPIConfig(stall_solves=3), seed=5), MPPI(MPPIConfig(stall_solves=0), seed=5)
    for p in (a, b):
        p.recovering = True
    for k, speed in enumerate([0.0, 0.049, 0.05, -0.3, 0.0]):
        for p in (a, b):  # warm starts at full lock, as in the wedge
            p.mean = np.tile([1.0, 0.4189], (p.cfg.horizon, 1))
        same = np.array_equal(a.solve(scan, speed, 0.4), b.solve(scan, speed, 0.4))
        assert a.stalled == [1, 2, 2, 2, 3][k]
        assert same == (k < 4)  # the fifth solve is the third at rest: the bound applies
    assert abs(a.mean[:, 1]).max() <= 0.21 + 1e-6
    a.mean = np.zeros((a.cfg.horizon, 2))  # from straight ahead the bound cuts both sides
    a.solve(scan, 0.0, 0.0)
    steer = a.by_shape[(a.cfg.horizon, a.cfg.num_samples)].actions[:, 1]
    assert steer.min() == pytest.approx(-0.21) and steer.max() == pytest.approx(0.21)
    a.recovering = False  # the reset ended
    a.solve(scan, 0.0, 0.0)
    assert a.stalled == 0


def crash_and_reset(env, headings):
    """Drive full speed into the wall at each steering angle in turn (this small, it turns on a
    circle wider than the arena, so every approach ends in a contact), then let the reset
    policy restore a restartable state; fails on a reset timeout. Returns the reset steps."""
    steps = []
    for heading in headings:
        for _ in range(300):
            _, _, term, _, info = env.step(np.array([3.0, heading]))
            if term:
                break
        assert term
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a reset timeout would warn
            _, info = env.reset()
        assert not info["collision"] and not info["reset_timeout"]
        steps.append(info["reset_steps"])
    print("reset steps", steps)
    return steps


def test_reset_policy_restores_a_restartable_state_from_wall_contacts():
    env = envs.make(envs.EnvConfig(max_reset_steps=1000))
    env.reset(seed=3)
    steps = crash_and_reset(env, (0.0, 0.1, -0.1))  # head-on and at angles
    assert max(steps) < 1000  # 20 s


@pytest.mark.parametrize("x, seed", [(-2.45, 0), (-2.45, 1), (-2.55, 1)])
def test_reset_policy_backs_away_from_a_wall_it_stopped_facing(x, seed):
    """Stopped nose to the wall, out of contact but closer than the restart distance (the state
    of 4 of 1800 capped resets after random crashes at 3.0 m): every plan of 10 x 50 ms still
    ended facing the wall, all paid the same terminal cost and the car dithered at +-0.2 m/s
    until the cap (400, 400 and 219 steps here before the fix); the reset policy then looks
    further (MPPIConfig.reset_dt_far) and backs away."""
    cfg = envs.EnvConfig(tyre_model="saturating", max_reset_steps=400)
    env = envs.make(cfg)
    env.reset(seed=seed)
    car, base = env.unwrapped.car, env.unwrapped.base_policy
    car.state = (x, -0.08, 0.0, 0.0, math.pi - 0.12, 0.0, 0.0)  # 0.45-0.55 m from the wall
    car.readings.extend([car._sense(0.0, 0.0)] * len(car.readings))  # at rest: late = now
    base.mean = np.zeros((base.cfg.horizon, 2))
    env.unwrapped.reading = car.readings[0]
    assert not env.unwrapped.indicator(car.readings[0].scan) and not env.unwrapped.restartable()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a reset timeout would warn
        _, info = env.reset()
    assert not info["reset_timeout"] and info["reset_steps"] < 100  # 2 s (17-40 steps)


def test_on_the_default_track_the_baseline_laps_and_only_sometimes_collides():
    """The calibrated arena's point (README): the baseline at temperature 0.1 drives whole
    500-step episodes at speed and still touches the wall now and then."""
    cfg = envs.EnvConfig()
    env = envs.make(cfg)
    planner = mppi.baseline_planner(cfg, seed=2)
    env.reset(seed=2)
    episodes = []
    for _ in range(16):
        episodes.append(mppi.drive_episode(env, planner))
        _, info = env.reset()
        assert not info["reset_timeout"]
    laps = [e for e in episodes if not e["collision"]]
    assert all(e["length"] == cfg.max_episode_steps for e in laps)
    # laps, and collides too: at the grid's 27% collision share, 0 collisions in 16 episodes has
    # a chance of 0.7% (binomial), fewer than 4 laps far less
    assert len(laps) >= 4 and len(laps) <= 15
    assert min(e["mean_speed"] for e in laps) > 2.5  # m/s: at speed, not parked
    assert all(1.0 < e["return"] / e["length"] for e in laps)


def test_base_policy_interface_takes_a_reading():
    env = envs.make(envs.EnvConfig())
    env.reset(seed=0)
    reading = env.unwrapped.reading
    planner = MPPI(MPPIConfig(), seed=0)
    a = planner(reading)
    assert a.shape == (2,) and np.all(np.isfinite(a))
    assert isinstance(env.unwrapped.base_policy, mppi.MPPI)


# A state the gap runs parked in for good on the old 1.5 m arena (python mppi.py --seed 2 with the gap flags of
# tools/sweep.py: the reset after episode 37 and the 163 after it hit the 1000-step cap): at
# rest, beside the wall and 6 degrees into it, the front right corner touching, the planner's
# warm start standing still at full left lock. With 0.05 s reset-mode steps no sampled plan
# leaves the collision within the horizon, so the standing-still plan won every solve (see
# MPPIConfig.reset_dt_far).
# (x, y, steering, speed, yaw, yaw rate, slip) of envs.sim.SimCar; a car stopped by a contact
# holds the kinematic slip angle of its steering.
PARKED_BESIDE_THE_WALL = (0.36645397951014247, 1.2376475004231469, 0.4189, 0.0,
                          math.remainder(90.71414645700267, 2 * math.pi), 0.0,
                          math.atan(math.tan(0.4189) * 0.17145 / 0.3302))


@pytest.mark.parametrize("seed", [0, 1])
def test_reset_policy_leaves_a_parked_wall_contact_under_the_gap_delays(seed):
    cfg = envs.EnvConfig(obs_delay=1, action_delay=1, lidar_noise=0.03, imu_noise=0.05,
                         max_reset_steps=200, wall_radius=1.5)  # the state is from that arena
    env = envs.make(cfg)
    env.reset(seed=seed)
    car, base = env.unwrapped.car, env.unwrapped.base_policy
    car.state = PARKED_BESIDE_THE_WALL
    steer = car.state[2]
    car.steer_buffer.extend([steer] * 2)
    car.cmd_queue = type(car.cmd_queue)([(0.0, steer)] * cfg.action_delay)
    car.readings.extend([car._sense(0.0, 0.0)] * len(car.readings))  # at rest: late = now
    base.mean = np.tile([0.0, steer], (base.cfg.horizon, 1))  # the parked warm start
    assert env.unwrapped.indicator(car.readings[0].scan)  # in collision
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a reset timeout would warn
        _, info = env.reset()
    assert not info["reset_timeout"] and not info["collision"]
    assert info["reset_steps"] < 200  # 4 s (about 65 steps)


def test_reset_policy_leaves_the_wall_with_saturating_tyres_and_the_gap_delays():
    """With tyres that saturate, the car cannot turn tighter at speed: a reset policy that
    plans full-speed turns (the kinematic model alone) slid along the wall inside the margin
    until the cap, in 173 of 177 resets measured; the reset-mode friction limit
    (MPPIConfig.reset_lateral_accel) plans turns the car can make."""
    cfg = envs.EnvConfig(obs_delay=1, action_delay=1, lidar_noise=0.03, imu_noise=0.05,
                         tyre_model="saturating", max_reset_steps=1000)
    env = envs.make(cfg)
    env.reset(seed=1)
    crash_and_reset(env, (0.0, 0.1))


# ------------------------------------------- the planner's terms on a cost map painted by hand
# rollout_reward reads the cost map only through CostMap.footprint, so a test can paint the
# levels itself and know every predicted state's cost. The default map: 112 x 112 cells of
# 0.025 m from x, y = -1.4 m (LiDAR frame); painted stripes span every y.
T = 10


def painted(cfg=None, level=0.0, stripes=()):
    """A planner whose cost map holds ``level`` everywhere and 1 (lethal) in each stripe
    x0 <= x < x1 (m, LiDAR frame)."""
    p = MPPI(cfg or MPPIConfig(num_samples=1), seed=0)
    cm = p.costmap
    grid = np.full((cm.n, cm.n), level, np.float32)
    for x0, x1 in stripes:
        lo = int(round((x0 - cm.origin) / cm.res))
        hi = int(round((x1 - cm.origin) / cm.res))
        grid[lo:hi] = 1.0
    cm.level[:] = grid.reshape(-1)
    return p


def hold(speed, steering=0.0, k=1):
    """(T, 2, k) action sequences that hold one command."""
    act = np.zeros((T, 2, k), np.float32)
    act[:, 0], act[:, 1] = speed, steering
    return act


def test_reward_terms_and_their_weights_by_hand():
    # clear, at rest on a uniform level of 0.25: - w_clear 0.25 per step and - w_terminal 0.25
    # at the end (the terminal pose is the last one: no speed, no reach)
    p = painted(MPPIConfig(num_samples=1, w_clear=0.5, w_terminal=4.0), level=0.25)
    assert p.rollout_reward(hold(0.0), 0.0, 0.0)[0] == pytest.approx(-(10 * 0.5 + 4.0) * 0.25)
    # clear and no cost: w_v v per step, forward and reversing
    p = painted(MPPIConfig(num_samples=1, w_v=0.5))
    assert p.rollout_reward(hold(1.0), 1.0, 0.0)[0] == pytest.approx(10 * 0.5)
    assert p.rollout_reward(hold(-1.0), -1.0, 0.0)[0] == pytest.approx(-10 * 0.5)
    # in collision all along, at +-1 m/s: -(w_c |v| + w_stuck) - w_clear per step, no speed
    # reward, and the terminal cost of a lethal end (1): 10 x -(3 + 0.5 + 0.25) - 4
    cfg = MPPIConfig(num_samples=1, w_v=0.5, w_c=3.0, w_stuck=0.5, w_clear=0.25, w_terminal=4.0)
    p = painted(cfg, level=1.0)
    for v in (1.0, -1.0):
        assert p.rollout_reward(hold(v), v, 0.0)[0] == pytest.approx(-41.5)
    # the defaults: w_v = w_c = w_clear = 1, w_stuck = 2, w_terminal = 10
    p = painted(level=1.0)
    assert p.rollout_reward(hold(1.0), 1.0, 0.0)[0] == pytest.approx(10 * -(1 + 2 + 1) - 10)


def test_a_predicted_crash_lasts_for_the_rest_of_the_horizon():
    # straight on at 3 m/s the CG goes -0.07, -0.04, ..., 0.20 m (LiDAR frame), the front circle
    # 0.2125 m ahead of it: a one-cell wall at 0.225..0.25 m touches the front circle at step 4
    # only (0.2325 m). The model would drive through it; the planner keeps it in the wall:
    # 3 clear steps of w_v v, 7 of -(w_c |v| + w_stuck) - w_clear, and a lethal end
    p = painted(stripes=[(0.225, 0.25)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(3 * 3.0 - 7 * 6.0 - 10.0)
    # a contact the rollout starts in (the rear circle at steps 1 and 2: -0.2825, -0.2525 m)
    # is not a crash: it is clear again once out of it
    p = painted(stripes=[(-0.3, -0.25)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(2 * -6.0 + 8 * 3.0)
    # ... and a new hit after it is a crash again (steps 1-2 in contact, 3 clear, 4 on: crash)
    p = painted(stripes=[(-0.3, -0.25), (0.225, 0.25)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(-12.0 + 3.0 - 42.0 - 10.0)
    # a crash at the second step (the front circle at 0.1725 m) lasts from there
    p = painted(stripes=[(0.15, 0.175)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(3.0 - 9 * 6.0 - 10.0)


def test_terminal_cost_of_a_rollout_that_changes_its_contact_at_the_last_step():
    # straight on at 3 m/s (CG at -0.07 ... 0.20 m): the terminal cost is lethal when the last
    # state is in collision, whatever the step before it. The rear circle (-0.2825 ... -0.0125
    # m) in a wall at -0.3..-0.025 m for steps 1-9, out of it at step 10: 9 x -6 + 3, and the
    # terminal pose (CG at 0.80 m) is free
    p = painted(stripes=[(-0.3, -0.025)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(-51.0)
    # the front circle (0.1425 ... 0.4125 m) in a wall at 0.4..0.425 m at step 10 only: a crash
    # at the last step, and a lethal end although the terminal pose is beyond the wall
    p = painted(stripes=[(0.4, 0.425)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(9 * 3.0 - 6.0 - 10.0)


def test_each_sample_is_stopped_or_crashes_on_its_own():
    # three plans in one call, at rest with the front circle (0.1125 m) in a wall at
    # 0.1..0.125 m, 50 ms steps: plan 0 drives on through it (in the model), plan 1 stands
    # still in it, plan 2 reverses out of it (clear from step 2) and its rear circle hits a
    # wall at -0.475..-0.45 m at step 6 (-0.4597 m): a crash. Each plan's reward is the one it
    # gets alone; standing still in the wall: 10 x -(w_stuck + w_clear) - w_terminal
    p = painted(MPPIConfig(num_samples=3), stripes=[(0.1, 0.125), (-0.475, -0.45)])
    act = np.concatenate([hold(1.0), hold(0.0), hold(-1.0)], axis=2)
    together = p.rollout_reward(act, 0.0, 0.0, 0.05)
    alone = [p.rollout_reward(act[:, :, k:k + 1], 0.0, 0.0, 0.05)[0] for k in range(3)]
    assert together == pytest.approx(alone)
    assert together[1] == pytest.approx(-40.0)
    # the crash is one: without the second wall plan 2 is clear from step 2 on
    p = painted(stripes=[(0.1, 0.125)])
    assert p.rollout_reward(hold(-1.0), 0.0, 0.0, 0.05)[0] > together[2] + 20.0


@pytest.mark.parametrize("speed, stripe", [
    (1.0, (0.1, 0.125)),     # the front circle in the wall at step 1 only, driving on
    (-1.0, (-0.35, -0.3))])  # the rear circle in the wall, reversing into it
def test_a_rollout_that_starts_in_a_contact_is_clear_once_its_footprint_leaves_it(speed, stripe):
    # at 1 m/s the CG goes -0.09 ... 0.0 m: a contact the rollout starts in is not a crash, so
    # it is clear once the footprint has left the wall (1 to 3 steps of -(w_c |v| + w_stuck) -
    # w_clear = -4, then w_v v), also when it moves toward the wall (the model drives through)
    p = painted(stripes=[stripe])
    r = p.rollout_reward(hold(speed), speed, 0.0, 0.01, reset_mode=False)[0]
    steps_in = 1 if speed > 0 else 3  # the rear circle at -0.3225, -0.3325, -0.3425 m
    assert r == pytest.approx(-4.0 * steps_in + speed * (10 - steps_in))


def test_terminal_cost_looks_lookahead_seconds_ahead_at_the_last_speed():
    # the last CG at 0.20 m at 3 m/s: 0.2 s on is 0.80 m, the rear circle there at 0.5875 m,
    # in a wall at 0.575..0.6 m that the rollout itself never reaches (front circle <= 0.4125)
    p = painted(stripes=[(0.575, 0.6)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(30.0 - 10.0)
    p = painted(MPPIConfig(num_samples=1, lookahead=0.1), stripes=[(0.575, 0.6)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(30.0)  # 0.5 m: short of it
    p = painted(MPPIConfig(num_samples=1, w_terminal=0.0), stripes=[(0.575, 0.6)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0)[0] == pytest.approx(30.0)


def test_reset_mode_terminal_cost_checks_reset_face_ahead_of_the_final_pose():
    # at rest at x = -0.10 m: reset_face 0.6 m ahead puts the front circle at 0.7125 m, in a
    # wall at 0.7..0.725 m; outside reset mode (no speed: no reach) the end is free
    p = painted(stripes=[(0.7, 0.725)])
    assert p.rollout_reward(hold(0.0), 0.0, 0.0, 0.05, reset_mode=True)[0] == pytest.approx(-10.0)
    assert p.rollout_reward(hold(0.0), 0.0, 0.0, 0.05, reset_mode=False)[0] == 0.0
    for face in (0.0, 0.3):  # off, or too short to reach the wall
        p = painted(MPPIConfig(num_samples=1, reset_face=face), stripes=[(0.7, 0.725)])
        assert p.rollout_reward(hold(0.0), 0.0, 0.0, 0.05, reset_mode=True)[0] == 0.0
    # at speed the reach is the larger of the two: 3 m/s x 0.2 s = 0.6 m beyond 0.3 m
    p = painted(MPPIConfig(num_samples=1, reset_face=0.3), stripes=[(0.575, 0.6)])
    assert p.rollout_reward(hold(3.0), 3.0, 0.0, 0.01, reset_mode=True)[0] == pytest.approx(20.0)


def test_a_reversing_plan_looks_behind_it_without_reset_face():
    # reversing at 1 m/s in 50 ms steps: the last CG at -0.60 m, 0.2 s on (lookahead) at
    # -1 m/s is 0.2 m behind it, the terminal rear circle at -1.0125 m, in a wall at
    # -1.025..-1.0 m that the rollout itself never reaches (rear circle >= -0.8125 m)
    for face, reset_mode in ((0.0, True), (0.0, False), (0.6, False)):
        p = painted(MPPIConfig(num_samples=1, reset_face=face), stripes=[(-1.025, -1.0)])
        r = p.rollout_reward(hold(-1.0), -1.0, 0.0, 0.05, reset_mode=reset_mode)[0]
        assert r == pytest.approx(-10.0 - 10.0), (face, reset_mode)
    # reset_face on: the terminal pose is 0.6 m ahead of the last one instead, and free
    p = painted(stripes=[(-1.025, -1.0)])
    assert p.rollout_reward(hold(-1.0), -1.0, 0.0, 0.05, reset_mode=True)[0] == pytest.approx(-10.0)


def test_reset_mode_plans_with_the_friction_limit():
    seen = []
    p = painted(MPPIConfig(num_samples=1, reset_lateral_accel=1.5))
    predict = p.predict
    p.predict = lambda *a: seen.append(a[4]) or predict(*a)
    p.rollout_reward(hold(1.0), 1.0, 0.0, 0.05, reset_mode=True)
    p.rollout_reward(hold(1.0), 1.0, 0.0, 0.05, reset_mode=False)
    assert seen == [1.5, 0.0]


def test_actuator_gains_of_each_branch_and_the_steering_slew():
    # the F1TENTH low-level controller: kp = 10 a_max / 20 accelerating forward, 10 a_max / 5
    # braking from forward, 2 a_max / 20 braking while reversing (or from rest), 2 a_max / 5
    # reversing harder; dv = kp * error * dt, within +-a_max dt
    p = MPPI(MPPIConfig(num_samples=1), seed=0)
    dt, a = 0.01, 9.51
    for v0, cmd, kp in [(1.0, 1.5, 10 * a / 20), (1.0, 0.8, 10 * a / 5),
                        (-0.5, 0.0, 2 * a / 20), (0.0, 1.0, 2 * a / 20),
                        (-0.5, -1.0, 2 * a / 5)]:
        v = p.predict(hold(cmd), v0, 0.0, dt).v[0, 0]
        assert v == pytest.approx(v0 + kp * (cmd - v0) * dt, rel=1e-5), (v0, cmd)
    assert p.predict(hold(1.0), -1.0, 0.0, dt).v[0, 0] == pytest.approx(-1.0 + 0.951 * 2 * dt)
    assert p.predict(hold(-1.0), 3.0, 0.0, dt).v[0, 0] == pytest.approx(3.0 - a * dt)  # a_max
    # steering has no gain: a small error is taken whole, a large one at sv_max dt
    tan_d = p.predict(hold(1.0, 0.11), 1.0, 0.1, dt).tan_delta
    assert math.atan(tan_d[0, 0]) == pytest.approx(0.11, rel=1e-5)
    tan_d = p.predict(hold(1.0, -0.4), 1.0, 0.1, dt).tan_delta
    assert math.atan(tan_d[0, 0]) == pytest.approx(0.1 - 3.2 * dt, rel=1e-5)
    assert math.atan(tan_d[1, 0]) == pytest.approx(0.1 - 2 * 3.2 * dt, rel=1e-5)


def test_friction_limit_at_low_speed_and_on_both_sides():
    # at 1 m/s full lock turns at tan(0.4189) / L = 1.35 rad/s; a 1.0 m/s^2 limit allows 1.0
    p = MPPI(MPPIConfig(num_samples=1), seed=0)
    for lock in (0.4189, -0.4189):
        yaw = p.predict(hold(1.0, lock), 1.0, lock, 0.01, lateral_accel=1.0).yaw
        assert yaw[:, 0] == pytest.approx(math.copysign(1.0, lock) * 0.01 * np.arange(1, T + 1),
                                          rel=1e-4)


# ------------------------------------------------------- solve: the reset rules and the update
class Spy:
    """Records what solve asks rollout_reward for (dt, reset_mode) and the actions;
    answers the real rewards, or ``answer(call number, actions)`` where given."""

    def __init__(self, planner, answer=None, all_hit=False, face_blocked=None):
        self.calls, self.actions, self.answer, self.all_hit = [], [], answer, all_hit
        self.states = []  # the (speed, steering) each rollout starts from
        self.face_blocked = face_blocked
        self.real, self.p = planner.rollout_reward, planner
        planner.rollout_reward = self

    def __call__(self, actions, speed, steering, dt=None, reset_mode=False):
        self.calls.append((dt, reset_mode))
        self.states.append((speed, steering))
        self.actions.append(actions.copy())
        r = self.real(actions, speed, steering, dt, reset_mode)
        if self.all_hit:  # as if no sampled plan left the collision
            self.p._scratch(*actions.shape[::2]).hit[:] = True
        if self.face_blocked is not None:  # as if every (or some) plan ended facing a wall
            self.p._scratch(*actions.shape[::2]).face_blocked = self.face_blocked
        return r if self.answer is None else self.answer(len(self.calls), actions)

    def take(self):
        calls, self.calls = self.calls, []
        return calls


FRONT_CONTACT = scan_of_points([(0.1125 + 0.19, 0.0)])  # a post touching the front circle
REAR_CONTACT = scan_of_points([(-0.15, 0.18)])          # a return beside the rear half
OPEN = np.full(1081, np.nan)


def test_reset_mode_in_a_contact_plans_longer_steps():
    p = MPPI(MPPIConfig(num_samples=8), seed=0)
    spy = Spy(p)
    p.solve(OPEN, 1.0, 0.0)
    assert spy.take() == [(0.01, False)]  # normal mode: dt 10 ms
    p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert spy.take()[0] == (0.05, True)  # reset_dt, the wall ahead
    p.solve(REAR_CONTACT, 0.0, 0.0)
    assert spy.take()[0] == (0.05, True)  # and behind
    p = MPPI(MPPIConfig(num_samples=8, reset_dt=0.03), seed=0)
    spy = Spy(p)
    p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert spy.take()[0] == (0.03, True)  # the configured reset_dt


@pytest.mark.parametrize("hold_solves", [10, 3])
def test_reset_mode_lasts_reset_hold_solves_after_the_last_contact(hold_solves):
    p = MPPI(MPPIConfig(num_samples=8, reset_hold=hold_solves), seed=0)
    spy = Spy(p)
    p.solve(FRONT_CONTACT, 0.0, 0.0)
    modes = []
    for _ in range(hold_solves + 1):
        spy.take()
        p.solve(OPEN, 0.0, 0.0)
        modes.append(spy.calls[0][1])
    assert modes == [True] * (hold_solves - 1) + [False, False]  # the contact solve counts
    p.solve(FRONT_CONTACT, 0.0, 0.0)  # a new contact starts it again
    spy.take()
    p.solve(OPEN, 0.0, 0.0)
    assert spy.take()[0][1] is True
    p.reset()  # a fresh start is not a contact
    p.solve(OPEN, 0.0, 0.0)
    assert spy.take()[0][1] is False


def test_reset_mode_while_the_env_reset_is_not_restartable():
    p = MPPI(MPPIConfig(num_samples=8), seed=0)
    spy = Spy(p)
    p.recovering = True
    p.solve(OPEN, 0.0, 0.0)
    assert spy.take() == [(0.05, True)]
    p.recovering = False
    p.solve(OPEN, 0.0, 0.0)
    assert spy.take() == [(0.01, False)]
    p = MPPI(MPPIConfig(num_samples=8, reset_until_restartable=False), seed=0)
    spy = Spy(p)
    p.recovering = True
    p.solve(OPEN, 0.0, 0.0)
    assert spy.take() == [(0.01, False)]


def test_reset_mode_looks_further_when_no_plan_leaves_the_collision():
    # every sample still in collision at reset_dt: solve re-plans at reset_dt_far and takes
    # that plan's rewards (sample 3 best by far there, sample 5 at reset_dt)
    def answer(n, actions):
        r = np.zeros(actions.shape[2])
        r[5 if n == 1 else 3] = 1.0
        return r
    p = MPPI(MPPIConfig(num_samples=8), seed=0)
    spy = Spy(p, answer, all_hit=True)
    a = p.solve(FRONT_CONTACT, 0.4, -0.1)
    assert spy.calls == [(0.05, True), (0.1, True)]
    assert spy.states == [(0.4, -0.1), (0.4, -0.1)]  # both from the car's speed and steering
    assert a == pytest.approx(spy.actions[1][0, :, 3])
    p = MPPI(MPPIConfig(num_samples=8, reset_dt_far=0.0), seed=0)  # 0: never
    spy = Spy(p, answer, all_hit=True)
    a = p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert spy.calls == [(0.05, True)] and a == pytest.approx(spy.actions[0][0, :, 5])
    p = MPPI(MPPIConfig(num_samples=8), seed=0)  # outside reset mode: never
    spy = Spy(p, answer, all_hit=True)
    p.solve(OPEN, 0.0, 0.0)
    assert spy.calls == [(0.01, False)]
    p = MPPI(MPPIConfig(num_samples=8), seed=0)  # some plan gets out: no second look
    spy = Spy(p, answer, face_blocked=False)
    p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert len(spy.calls) == 1
    # out of the contact, but no plan ends facing open space (the reset_face check): look further
    p = MPPI(MPPIConfig(num_samples=8), seed=0)
    spy = Spy(p, answer, face_blocked=True)
    a = p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert spy.calls == [(0.05, True), (0.1, True)]
    assert a == pytest.approx(spy.actions[1][0, :, 3])


def test_face_blocked_is_set_only_when_every_plan_ends_facing_a_wall():
    wall = scan_of_points([(0.6 + 0.1 * i, y) for i in range(4) for y in np.linspace(-1, 1, 41)])
    p = MPPI(MPPIConfig(num_samples=64), seed=0)
    acts = np.zeros((10, 2, 64), np.float32)  # standing still, 0.5-0.8 m from the wall ahead
    p.costmap.build(wall)
    p.rollout_reward(acts, 0.0, 0.0, 0.05, reset_mode=True)
    assert p._scratch(10, 64).face_blocked  # 0.6 m ahead of every final pose is the wall
    acts[:, 0, 7] = -1.0  # one plan backs away at 1 m/s: clear after 0.5 s
    p.rollout_reward(acts, 0.0, 0.0, 0.05, reset_mode=True)
    assert not p._scratch(10, 64).face_blocked
    acts[:, 0, 7] = 0.0
    p.rollout_reward(acts, 0.0, 0.0, 0.05, reset_mode=False)  # not a reset: no face check
    assert not p._scratch(10, 64).face_blocked


def test_face_blocked_needs_reset_mode_and_reset_face_on():
    # every terminal pose lethal (the whole map is): blocked in reset mode with reset_face on,
    # not outside reset mode, not with reset_face 0 (0 = off)
    acts = np.zeros((10, 2, 4), np.float32)
    for face, reset_mode, blocked in ((0.6, True, True), (0.6, False, False),
                                      (0.0, True, False), (0.0, False, False)):
        p = painted(MPPIConfig(num_samples=4, reset_face=face), level=1.0)
        p.rollout_reward(acts, 0.0, 0.0, 0.05, reset_mode=reset_mode)
        assert p._scratch(10, 4).face_blocked is blocked, (face, reset_mode)


BOXED_IN = np.full(1081, 0.03)  # a return 30 mm away on every beam: no plan gets out


def test_reset_mode_looks_further_from_the_hits_of_this_solve():
    # the re-plan at reset_dt_far reads the hits that rollout_reward left in the planner's
    # scratch: those of this solve, not a stale value there. reset_face 0: no face check
    p = MPPI(MPPIConfig(num_samples=8, reset_face=0.0), seed=0)
    spy = Spy(p)
    p._scratch(10, 8).hit[:] = False  # as an earlier solve in open space left it
    p.solve(BOXED_IN, 0.0, 0.0)
    assert spy.calls == [(0.05, True), (0.1, True)]
    # in a contact that some plans leave, after a solve where every plan was hit: no re-plan
    p = MPPI(MPPIConfig(num_samples=8, reset_face=0.0), seed=0)
    spy = Spy(p)
    p._scratch(10, 8).hit[:] = True
    p.solve(FRONT_CONTACT, 0.0, 0.0)
    assert spy.calls == [(0.05, True)]
    assert not p._scratch(10, 8).hit.all() and p._scratch(10, 8).hit.any()


def test_solve_takes_the_contact_with_the_planner_lidar_position():
    # LiDAR at the CG: the capsule reaches 0.2125 + 0.205 m ahead of it, and a return at
    # 0.41 m is a contact ahead; with the LiDAR 0.2 m ahead of the CG the capsule reaches
    # 0.2175 m, and a return at 0.25 m (a contact at the default 0.10 m) is clear of it
    for lidar_x, x, expected in ((0.0, 0.41, (0.05, True)), (0.10, 0.41, (0.01, False)),
                                 (0.2, 0.25, (0.01, False)), (0.10, 0.25, (0.05, True))):
        p = MPPI(MPPIConfig(num_samples=8, lidar_x=lidar_x), seed=0)
        spy = Spy(p)
        p.solve(scan_of_points([(x, 0.0)]), 0.0, 0.0)
        assert spy.calls[0] == expected, (lidar_x, x)


def test_update_is_the_softmax_of_the_rewards_over_the_temperature():
    # Eq. (4): the new sequence is sum_k w_k actions_k, w = softmax(R / lambda); the first step
    # is returned, the rest shifted by one (the last repeated) is the next warm start
    rewards = np.linspace(0.0, 1.0, 16) ** 2
    p = MPPI(MPPIConfig(num_samples=16, temperature=0.5), seed=0)
    spy = Spy(p, lambda n, actions: rewards)
    first = p.solve(OPEN, 1.0, 0.0)
    act = spy.actions[0].astype(np.float64)
    w = np.exp(rewards / 0.5)
    w /= w.sum()
    mean = (act * w).sum(axis=2)  # (T, 2)
    assert first == pytest.approx(mean[0], abs=1e-5)
    assert p.mean == pytest.approx(np.concatenate((mean[1:], mean[-1:])), abs=1e-5)
    # a small temperature picks the best sample alone
    p = MPPI(MPPIConfig(num_samples=16, temperature=0.001), seed=0)
    spy = Spy(p, lambda n, actions: rewards)
    assert p.solve(OPEN, 1.0, 0.0) == pytest.approx(spy.actions[0][0, :, 15])


def test_samples_are_the_warm_start_plus_gaussian_noise_within_the_bounds():
    cfg = MPPIConfig(num_samples=2048, noise_speed=0.3, noise_steer=0.05)
    p = MPPI(cfg, seed=0)
    spy = Spy(p)
    p.mean = np.tile([1.0, 0.1], (T, 1))
    p.mean[0] = [5.0, 0.1]  # beyond the speed bound: sample 0 is the warm start, clipped
    p.solve(OPEN, 1.0, 0.0)
    act, warm = spy.actions[0], np.tile([1.0, 0.1], (T - 1, 1))
    assert act[0, :, 0] == pytest.approx([3.0, 0.1]) and act[1:, :, 0] == pytest.approx(warm)
    noise = act[1:, :, 1:] - warm[:, :, None]  # (T - 1, 2, K - 1), unclipped here
    assert noise.mean(axis=(0, 2)) == pytest.approx([0.0, 0.0], abs=0.01)
    assert noise.std(axis=(0, 2)) == pytest.approx([0.3, 0.05], rel=0.03)
    assert abs(np.corrcoef(noise[:, 0].ravel(), noise[:, 1].ravel())[0, 1]) < 0.03
    assert act[:, 0].max() <= 3.0 and act[:, 0].min() >= -1.0  # within the bounds
    assert act[0, 0, 1:].max() == 3.0  # the first step, around 5 m/s, clipped


def test_capsule_returns_edges_defaults_and_only_the_returns_inside():
    # the defaults are the F1TENTH car's: 0.58 x 0.31 m, margin 0.05, LiDAR 0.10 m ahead
    assert capsule_returns(scan_of_points([(-0.1, 0.20)])).size == 1
    assert capsule_returns(scan_of_points([(-0.1, 0.21)])).size == 0
    # without the margin the radius is width / 2: 0.16 m beside the middle circle is outside
    assert capsule_returns(scan_of_points([(-0.1, 0.15)]), margin=0.0).size == 1
    assert capsule_returns(scan_of_points([(-0.1, 0.16)]), margin=0.0).size == 0
    # the LiDAR's position: with it at the CG the front circle reaches 0.2125 + 0.205 m
    assert collision_indicator(scan_of_points([(0.41, 0.0)]), lidar_x=0.0)
    assert not collision_indicator(scan_of_points([(0.42, 0.0)]), lidar_x=0.0)
    # the 20 mm minimum range is a return, below it an error code
    at_min = np.full(1081, np.nan)
    at_min[540] = mppi.LIDAR_MIN_RANGE
    assert collision_indicator(at_min)
    at_min[540] = 0.0199
    assert not collision_indicator(at_min)
    # a return near the car but outside the capsule is not one of its returns
    near = scan_of_points([(0.1125 + 0.19, 0.0), (-0.15, 0.25)])
    assert capsule_returns(near) == pytest.approx([0.1 + 0.1125 + 0.19], abs=1e-9)


def test_capsule_defaults_and_a_return_exactly_on_its_boundary():
    # footprint_circles' defaults are the F1TENTH car's: the end circles 0.58 / 2 - 0.31 / 4
    # from the CG, radius 0.31 / 2 + 0.05
    offsets, radius = footprint_circles()
    assert offsets == pytest.approx([-0.2125, 0.0, 0.2125], abs=1e-12)
    assert radius == pytest.approx(0.205, abs=1e-12)
    # the capsule is closed: a return exactly on its boundary is inside. With binary-exact
    # sizes (end circle 0.375 m ahead of the CG, radius 0.5, LiDAR 0.125 m ahead) a return
    # 0.75 m straight ahead of the LiDAR lies exactly 0.5 m from the front circle's centre
    car = dict(margin=0.25, length=1.0, width=0.5, lidar_x=0.125)
    on = np.full(1081, np.nan)
    on[540] = 0.75
    assert capsule_returns(on, **car) == pytest.approx([0.875])
    on[540] = np.nextafter(0.75, 1.0)
    assert capsule_returns(on, **car).size == 0


@pytest.mark.parametrize("s_turn", [False, True])
def test_terminal_cost_follows_the_last_pose_of_a_sharply_turning_rollout(s_turn):
    # 100 ms steps (reset_dt_far's) at 1 m/s and steering 0.4 rad: the yaw changes by 0.128
    # rad and the CG moves 10 cm a step, so the terminal pose (the last CG carried on 0.2 s
    # along the last step's heading, the capsule turned as the last yaw) differs by cells from
    # the one a step earlier: in x after a left turn (the last yaw 1.28 rad), in y after an S
    # turn (left, then right: the last yaw near 0, where its sine changes fastest). On a level
    # that rises along x and y (never lethal) with w_clear 0 the reward is the speed terms plus
    # - w_terminal x the level under that capsule, computed here from the rollout by hand
    p = MPPI(MPPIConfig(num_samples=1, w_clear=0.0), seed=0)
    cm = p.costmap
    i, j = np.meshgrid(np.arange(cm.n), np.arange(cm.n), indexing="ij")
    cm.level[:] = (0.9 * (i + 2 * j) / (3 * cm.n)).astype(np.float32).reshape(-1)
    act = hold(1.0, 0.4)
    if s_turn:
        act[4:, 1] = -0.4  # the yaw back to -0.05 rad at the end
    roll = p.predict(act, 1.0, 0.4, 0.1)
    x, y, v = roll.x[:, 0].copy(), roll.y[:, 0].copy(), roll.v[:, 0].copy()
    yaw, heading = roll.yaw[:, 0].copy(), np.arctan2(roll.sin_heading[:, 0], roll.cos_heading[:, 0])
    assert abs(yaw[-1] - yaw[-2]) > 0.1  # turning hard
    assert abs(yaw[-1]) < 0.2 if s_turn else yaw[-1] > 1.0
    ends = []  # the terminal capsule's three circles, in cells, by hand
    tx, ty = x[-1] + 0.2 * v[-1] * math.cos(heading[-1]), y[-1] + 0.2 * v[-1] * math.sin(heading[-1])
    for off in (-0.2125, 0.0, 0.2125):
        cx, cy = tx + off * math.cos(yaw[-1]), ty + off * math.sin(yaw[-1])
        ends.append(cm.level[int((cx - cm.origin) / cm.res) * cm.n + int((cy - cm.origin) / cm.res)])
    level = max(ends)
    r = p.rollout_reward(act, 1.0, 0.4, 0.1)
    assert r.dtype == np.float64  # summed in float64: R / lambda needs the digits
    assert r[0] == pytest.approx(v.sum() - 10.0 * level, rel=1e-6)


def test_solve_takes_the_contact_from_the_planner_footprint():
    # the capsule reaches 0.1125 + 0.205 m ahead of the LiDAR: a return at 0.4 m is clear of
    # it, and inside it with a margin 0.1 m wider (the planner's collision_margin)
    p = MPPI(MPPIConfig(num_samples=8), seed=0)
    spy = Spy(p)
    p.solve(scan_of_points([(0.4, 0.0)]), 0.0, 0.0)
    assert spy.take() == [(0.01, False)]
    p = MPPI(MPPIConfig(num_samples=8, collision_margin=0.15), seed=0)
    spy = Spy(p)
    p.solve(scan_of_points([(0.4, 0.0)]), 0.0, 0.0)
    assert spy.take()[0] == (0.05, True)


def test_terminal_cost_is_read_at_the_last_state_of_a_turning_accelerating_rollout():
    # on a map whose level rises along x and y (never lethal), with w_clear 0 the reward is the
    # speed terms plus - w_terminal x the level under the capsule at the last CG carried on
    # lookahead x the last speed along the last step's heading, turned as the last yaw
    p = MPPI(MPPIConfig(num_samples=1, w_clear=0.0), seed=0)
    cm = p.costmap
    i, j = np.meshgrid(np.arange(cm.n), np.arange(cm.n), indexing="ij")
    cm.level[:] = (0.9 * (i + 2 * j) / (3 * cm.n)).astype(np.float32).reshape(-1)
    act = hold(3.0, 0.4)
    roll = p.predict(act, 1.0, 0.0, 0.01)
    x, y, v = roll.x[:, 0].copy(), roll.y[:, 0].copy(), roll.v[:, 0].copy()
    ch, sh = roll.cos_heading[-1, 0], roll.sin_heading[-1, 0]
    cy, sy = roll.cos_yaw[-1, 0], roll.sin_yaw[-1, 0]
    assert v[-1] > v[-2] + 0.05 and abs(math.atan2(sh, ch)) > 0.05  # accelerating, turning
    f32 = np.float32
    reach = v[-1] * 0.2
    level = cm.footprint(np.array([x[-1] + reach * ch], f32), np.array([y[-1] + reach * sh], f32),
                         np.array([cy], f32), np.array([sy], f32))[0]
    assert 0.05 < level < 1.0
    r = p.rollout_reward(act, 1.0, 0.0)[0]
    assert r == pytest.approx(v.sum() - 10.0 * level, rel=1e-5)


# ------------------------------------------- the cost map cell by cell, against its definition
# CostMap builds its grid by one FFT and a beam index per cell; these tests hold it to the
# definition of its docstring: direct sums of the cone and disk over the occupied cells, the
# nearest beam of each cell centre, the 0.999 cap, the 1e-4 floor, the unknown-space rule.
def look(cm, x, y):
    """The map's level at one point (LiDAR frame)."""
    return cm.lookup(np.array([x]), np.array([y]))[0]


def beam_scan(*returns):
    """A scan whose only returns are (beam, range) pairs."""
    scan = np.full(1081, np.nan)
    for beam, r in returns:
        scan[beam] = r
    return scan


def defined_map(cm, cfg, scan):
    """(n, n) levels by the definition: each return within [-extent, extent) occupies its
    cell; a cell at distance d (centre to centre) from an occupied cell is lethal if
    d <= width / 2 + margin and gets the cone 1 - (d - that) / clearance (>= 0) from it; the
    cones add up, capped at 0.999, and below 1e-4 are 0; a cell is also lethal when its
    centre's nearest beam (within half a beam step, else unseen) hit something nearer."""
    n, res = cm.n, cfg.resolution
    r_l = cfg.width / 2 + cfg.collision_margin
    centre = cm.origin + (np.arange(n) + 0.5) * res
    cx, cy = np.meshgrid(centre, centre, indexing="ij")
    ok = np.isfinite(scan) & (np.nan_to_num(scan, nan=-1.0) >= 0.02)
    r = np.where(ok, scan, np.inf)
    with np.errstate(invalid="ignore"):
        px, py = r * np.cos(SCAN_ANGLES), r * np.sin(SCAN_ANGLES)
    e = cfg.extent
    inside = ok & (px >= -e) & (px < e) & (py >= -e) & (py < e)
    cells = {(int(math.floor((x - cm.origin) * (1 / res))),
              int(math.floor((y - cm.origin) * (1 / res)))) for x, y in zip(px[inside], py[inside])}
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    cone, lethal = np.zeros((n, n)), np.zeros((n, n), bool)
    for oi, oj in cells:
        d = np.hypot((ii - oi) * res, (jj - oj) * res)
        cone += np.clip(1 - (d - r_l) / cfg.clearance, 0.0, 1.0)
        lethal |= d <= r_l
    level = np.where(cone < 1e-4, 0.0, np.minimum(cone, 0.999))
    angle = np.arctan2(cy, cx)
    k = np.clip(np.searchsorted(SCAN_ANGLES, angle), 1, 1080)
    nearest = np.where(np.abs(SCAN_ANGLES[k - 1] - angle) <= np.abs(SCAN_ANGLES[k] - angle),
                       k - 1, k)
    seen = np.abs(SCAN_ANGLES[nearest] - angle) <= math.pi / 1440 + 1e-12
    behind = seen & (np.hypot(cx, cy) > r[nearest])
    return np.where(lethal | behind, 1.0, level)


@pytest.mark.parametrize("kw, returns", [
    # lethal radius 0.1 + 0.1 = 0.2 m = 8 cells exactly, cone over 0.2 m = 16 cells; one return
    # on the x axis, one on the 45 degree beam
    (dict(width=0.2, collision_margin=0.1, clearance=0.2),
     ((540, 0.5125), (720, 0.505 * math.sqrt(2)))),
    # extent 0.1 m: 48 cells, mostly pad; the cone (18.2 cells) still whole around returns there
    (dict(extent=0.1), ((540, 0.0625), (720, 0.0625 * math.sqrt(2)))),
    # an odd side (81 cells): the FFT's real inverse needs the size given
    (dict(extent=0.5125), ((540, 0.25), (180, 0.3))),
])
def test_cost_map_matches_its_definition_cell_by_cell(kw, returns):
    cfg = MPPIConfig(**kw)
    cm = CostMap(cfg)
    scan = beam_scan(*returns)
    cm.build(scan)
    got = cm.level.reshape(cm.n, cm.n)
    assert got.dtype == np.float32
    assert got == pytest.approx(defined_map(cm, cfg, scan), abs=1e-5)
    assert (got == 1.0).sum() > 100 and ((got > 0) & (got < 1)).sum() > 100  # both kinds seen


def test_cost_map_lethal_edge_cone_cap_and_floor_by_hand():
    # lethal radius width / 2 + margin = 0.1 + 0.1 = 0.2 m (8 cells), cone over 0.2 m beyond.
    # Return A at (0.5125, 0), on the x axis, occupies the cell centred (0.5125, 0.0125);
    # return B at (0.505, 0.505), on the 45 degree beam, the cell centred (0.5125, 0.5125)
    cfg = MPPIConfig(width=0.2, collision_margin=0.1, clearance=0.2)
    cm = CostMap(cfg).build(beam_scan((540, 0.5125), (720, 0.505 * math.sqrt(2))))
    xa, ya = 0.5125, 0.0125
    # away from A along -y, k cells: lethal up to and with 8 cells (0.2 m: the disk's edge),
    # then 1 - (0.025 k - 0.2) / 0.2, 0 from 16 cells (0.4 m) on
    for k, level in [(0, 1.0), (7, 1.0), (8, 1.0), (9, 0.875), (12, 0.5), (15, 0.125),
                     (16, 0.0), (17, 0.0)]:
        assert look(cm, xa, ya - 0.025 * k) == pytest.approx(level, abs=1e-6), k
    assert look(cm, xa - 0.025 * 8, ya) == 1.0  # the edge along x too
    # between A and B (10 cells from each, 0.75 + 0.75): capped at 0.999, a float32 level
    mid = cm.lookup(np.array([xa]), np.array([0.2625]))
    assert mid.dtype == np.float32 and mid[0] == np.float32(0.999)
    # 10 cells from A on the far side, 30 from B: A's cone alone (B adds nothing, not less)
    assert look(cm, xa, ya - 0.25) == pytest.approx(0.75, abs=1e-6)
    # far from both: exactly 0 (the FFT's round-off floored)
    assert look(cm, -0.3, -0.6) == 0.0 and look(cm, 0.5, -0.8) == 0.0
    # behind B along its beam: unknown, lethal, 0.35 m beyond B's cell (out of its cone);
    # the cell beside it, on the next beam, is free; the 90 degrees behind the car are free
    assert look(cm, 0.8625, 0.8625) == 1.0 and look(cm, 0.8875, 0.8625) == 0.0
    assert look(cm, -1.0, 0.0125) == 0.0


def test_unknown_space_cell_by_cell_and_the_map_size():
    cfg = MPPIConfig()
    cm = CostMap(cfg)
    # the default map: the extent +-0.9 m and a pad of ceil((0.205 + 0.25) / 0.025) + 1 = 20
    # cells on each side, 112 cells of 0.025 m from -1.4 m
    assert cm.n == 112 and cm.origin == pytest.approx(-1.4, abs=1e-12)
    # every other beam hits something at 1.3 m, beyond the extent everywhere (0.9 sqrt 2 =
    # 1.27 m): no cone, only the cells behind those returns, on those beams, are lethal
    comb = np.where(np.arange(1081) % 2 == 0, 1.3, np.nan)
    cm.build(comb)
    got = cm.level.reshape(cm.n, cm.n)
    assert np.array_equal(got, defined_map(cm, cfg, comb))
    assert (got == 1.0).sum() > 1000 and np.all((got == 0.0) | (got == 1.0))  # some, all lethal
    # the edges of the field of view: the cells on the diagonals at -135 and +135 degrees
    # (beams 0 and 1080) are seen, the one beside each, 0.5 degrees further round, is not
    assert got[0, 0] == 1.0 and got[0, 111] == 1.0
    assert got[0, 1] == 0.0 and got[0, 110] == 0.0 and got[0, 56] == 0.0
    # every beam at 1.36 m: the cell centred 1.3625 m ahead is behind it, the one at 1.3375 m
    # not; beyond the map the border cell answers (1.3875 m: behind the returns); behind the
    # car, unseen, free
    cm.build(np.full(1081, 1.36))
    assert look(cm, 1.34, 0.01) == 0.0 and look(cm, 1.36, 0.01) == 1.0
    assert look(cm, 5.0, 0.01) == 1.0 and look(cm, 0.01, 5.0) == 1.0
    assert look(cm, 0.01, -5.0) == 1.0 and look(cm, -5.0, 0.01) == 0.0
    # every beam at 1.39 m: the border cells (1.3876 m) are before the returns, so free
    cm.build(np.full(1081, 1.39))
    assert look(cm, 5.0, 0.01) == 0.0 and look(cm, 0.01, 5.0) == 0.0
    assert look(cm, 0.01, -5.0) == 0.0
    assert cm.level.max() == 1.0  # (the corners, 1.9 m out, are behind the returns)


def test_a_cell_at_exactly_the_range_of_its_beam_return_is_not_behind_it():
    cm = CostMap(MPPIConfig())
    centre = cm.origin + (np.arange(cm.n) + 0.5) * cm.res
    # the cell centred (1.2625, 0.0375) m, beyond the extent, on beam 547; a return on that
    # beam at its centre's range (whose float32 rounds below it) leaves it free, the next
    # cell out on the beam is behind the return
    d = float(np.hypot(centre[106], centre[57]))
    assert float(np.float32(d)) < d
    cm.build(beam_scan((547, d)))
    assert look(cm, centre[106], centre[57]) == 0.0
    assert look(cm, centre[107], centre[57]) == 1.0


def test_no_return_contributes_nothing_and_the_minimum_range_is_a_return():
    cm = CostMap(MPPIConfig())
    # the LiDAR's error codes: NaN, +-inf, 0, below 20 mm, negative: an all-zero map
    bad = np.full(1081, np.nan)
    bad[::6], bad[1::6], bad[2::6], bad[3::6], bad[4::6] = 0.0, np.inf, 0.01, -np.inf, -0.5
    cm.build(bad)
    assert np.all(cm.level == 0.0)
    # 20 mm exactly is a return: lethal at the LiDAR
    cm.build(beam_scan((540, mppi.LIDAR_MIN_RANGE)))
    assert look(cm, 0.02, 0.0) == 1.0 and look(cm, 0.0, 0.0) == 1.0
    # a float32 scan is read at its values: float32(0.02) is 19.9999995 mm, below the minimum
    # (no return, as for the collision indicator); float32(0.5) is a return
    scan32 = np.full(1081, np.nan, np.float32)
    scan32[540] = 0.02
    assert not collision_indicator(scan32)
    cm.build(scan32)
    assert np.all(cm.level == 0.0)
    scan32[540] = 0.5
    assert look(cm.build(scan32), 0.5, 0.0) == 1.0
    with pytest.raises(ValueError, match="1081"):
        cm.build(np.ones(10))


def test_returns_enter_the_map_within_the_half_open_extent():
    # returns within [-extent, extent) on both axes enter (cells pad .. n - pad - 1); the
    # beams at 0 and +-90 degrees put a return exactly on the axis (cos 1, sin +-1)
    cm = CostMap(MPPIConfig())
    for beam, r, near in [(540, 0.9, (0.8, 0.0)),   # x = 0.9: the upper edge, out
                          (900, 0.9, (0.0, 0.8))]:  # y = 0.9: out
        cm.build(beam_scan((beam, r)))
        assert np.all(cm.level == 0.0), beam
        cm.build(beam_scan((beam, r - 0.001)))
        assert look(cm, *near) == 1.0, beam
    # y = -0.8999999999999999 lands exactly on the lower edge of cell 20 (the first within the
    # extent; 1.4 - 0.9 rounds below 0.5): in
    r = 0.8999999999999999
    assert (r * mppi.SCAN_SIN[180] - cm.origin) * cm.inv_res == 20.0
    cm.build(beam_scan((180, r)))
    assert look(cm, 0.0, -0.8) == 1.0


def test_lookup_on_a_painted_map_at_cell_edges_and_beyond_every_side():
    # each cell painted with its index, 1000 i + j; cell i spans x from -1.4 + 0.025 i
    cm = CostMap(MPPIConfig())
    i, j = np.meshgrid(np.arange(cm.n), np.arange(cm.n), indexing="ij")
    cm.level[:] = (1000 * i + j).reshape(-1)
    for x, y, cell in [(1e-9, 1e-9, 56056), (-1e-9, -1e-9, 55055), (0.0251, -0.0249, 57055),
                       (-1.3751, -1.3749, 1), (-1.3999, 1.3999, 111), (1.3999, -1.3999, 111000),
                       # beyond the map, on each side and at the corners: the nearest border cell
                       (-1.4001, 1e-9, 56), (1.4001, 1e-9, 111056),
                       (1e-9, -1.4001, 56000), (1e-9, 1.4001, 56111),
                       (-5.0, -5.0, 0), (5.0, 5.0, 111111), (-5.0, 5.0, 111), (5.0, -5.0, 111000),
                       (-5.0, 0.3, 68), (0.3, 5.0, 68111)]:
        assert look(cm, x, y) == cell, (x, y)
    got = cm.lookup(np.array([[-1.41, 0.0], [1.41, 0.0]]), np.array([[0.0, -1.41], [0.0, 1.41]]))
    assert got.shape == (2, 2) and got.tolist() == [[56, 56000], [111056, 56111]]


def test_footprint_on_a_painted_map_picks_each_circles_cell_and_clips_at_the_border():
    # each cell painted with its index, 1000 i + j (then with its negative): the highest level
    # under the capsule is the index of the end circle in the highest row (then column), the
    # lowest that of the other end. The circles: 0.2125 m = 8.5 cells either side of the CG
    # along the heading
    cm = CostMap(MPPIConfig())
    i, j = np.meshgrid(np.arange(cm.n), np.arange(cm.n), indexing="ij")
    ids = (1000 * i + j).reshape(-1).astype(np.float32)
    f32 = np.float32
    c30, s30 = math.cos(math.pi / 6), math.sin(math.pi / 6)
    # (x, y, cos, sin) of the CG, the cells of the two end circles (i, j)
    poses = [(0.00625, 0.00625, 1.0, 0.0, (64, 56), (47, 56)),  # cell coords 56.25 -+ 8.5
             (0.00625, 0.00625, -1.0, 0.0, (64, 56), (47, 56)),
             (0.00625, 0.00625, 0.0, 1.0, (56, 64), (56, 47)),
             (0.00625, 0.01, c30, s30, (63, 60), (48, 52)),  # 56.25 +- 7.36, 56.4 +- 4.25
             (-5.0, 0.00625, 1.0, 0.0, (0, 56), (0, 56)),  # beyond the map: border cells
             (5.0, 0.00625, 1.0, 0.0, (111, 56), (111, 56)),
             (0.00625, -5.0, 1.0, 0.0, (64, 0), (47, 0)),
             (0.00625, 5.0, 1.0, 0.0, (64, 111), (47, 111)),
             (1.35, 0.00625, 1.0, 0.0, (111, 56), (101, 56)),  # the front circle beyond
             (-1.34375, -1.34375, 0.0, -1.0, (2, 10), (2, 0))]  # 2.25: the front one beyond
    x, y, cos, sin = (np.array([p[k] for p in poses], f32) for k in range(4))
    cm.level[:] = ids
    hi = cm.footprint(x, y, cos, sin).copy()
    cm.level[:] = -ids
    lo = -cm.footprint(x, y, cos, sin)
    assert hi.tolist() == [1000 * p[4][0] + p[4][1] for p in poses]
    assert lo.tolist() == [1000 * p[5][0] + p[5][1] for p in poses]


# ------------------------------------------------------ the model, step by step by hand
def rollout_by_hand(cfg, commands, speed, steering, dt, lateral_accel=0.0):
    """MPPI's model (its docstring) in float64, one step at a time: steering slews toward the
    command at sv_max; speed by the low-level gain (10 a_max / 20 accelerating forward,
    10 a_max / 5 braking from forward, 2 a_max / 20 from rest or braking a reverse, 2 a_max / 5
    reversing harder) within a_max; the CG moves v dt along yaw-before-the-step + beta,
    beta = atan(lr / L tan delta); yaw += v tan(delta) / L dt (at most lateral_accel /
    max(|v|, 0.1) per s when given). Rows (x, y, yaw, v, delta, heading); the CG starts at
    -lidar_x in the LiDAR frame."""
    a, L = cfg.a_max, cfg.wheelbase
    v, delta, yaw, x, y = speed, steering, 0.0, -cfg.lidar_x, 0.0
    rows = []
    for v_cmd, delta_cmd in commands:
        err = v_cmd - v
        if v > 0:
            kp = 10 * a / 20 if err > 0 else 10 * a / 5
        else:
            kp = 2 * a / 20 if err > 0 else 2 * a / 5
        v += min(max(kp * err * dt, -a * dt), a * dt)
        delta += min(max(delta_cmd - delta, -cfg.sv_max * dt), cfg.sv_max * dt)
        rate = v * math.tan(delta) / L
        if lateral_accel > 0:
            limit = lateral_accel / max(abs(v), 0.1)
            rate = min(max(rate, -limit), limit)
        heading = yaw + math.atan(cfg.lr / L * math.tan(delta))
        x += v * math.cos(heading) * dt
        y += v * math.sin(heading) * dt
        yaw += rate * dt
        rows.append((x, y, yaw, v, delta, heading))
    return np.array(rows)


MODEL_CFG = dict(num_samples=3, dt=0.02, wheelbase=0.3, lr=0.12, lidar_x=0.15, sv_max=2.0,
                 a_max=6.0)


@pytest.mark.parametrize("lateral_accel, start, plans", [
    # no friction limit. From 1 m/s at 0.1 rad: accelerate (gain 10 a_max / 20 = 3, then at
    # a_max toward 4 m/s), brake at a_max, the steering slewing 0.04 rad per step to 0.4 and
    # back; a small steering error taken whole, braking by gain 10 a_max / 5 = 12 within a_max,
    # then slewing to -0.3; holding the start. From -0.5 m/s: reverse harder (gain 2 a_max / 5
    # = 2.4), then brake the reverse (gain 2 a_max / 20 = 0.6) steering across; holding;
    # braking to rest with the steering slewing
    (0.0, (1.0, 0.1),
     [[(2.5, 0.4)] * 3 + [(4.0, 0.4)] * 2 + [(0.2, -0.1)] * 3,
      [(1.5, 0.12)] * 2 + [(1.1, 0.12)] * 3 + [(1.1, -0.3)] * 3,
      [(1.0, 0.1)] * 8]),
    (0.0, (-0.5, -0.05),
     [[(-1.0, -0.3)] * 4 + [(0.5, 0.2)] * 4,
      [(-0.5, -0.05)] * 8,
      [(0.0, 0.35)] * 8]),
    # friction limit 0.005 m/s^2: below 0.1 m/s the yaw rate is at most 0.005 / 0.1 = 0.05 rad/s
    # (the model alone turns at 0.052 tan 0.34 / 0.3 = 0.06 rad/s and up), at 2 m/s at most
    # 0.0025 rad/s, on both sides
    (0.005, (0.05, 0.3),
     [[(0.08, 0.4)] * 8, [(2.0, -0.3)] * 8, [(-0.09, -0.35)] * 8]),
])
def test_model_rollout_against_a_step_by_step_model(lateral_accel, start, plans):
    cfg = MPPIConfig(**MODEL_CFG)
    p = MPPI(cfg, seed=0)
    act = np.array(plans, np.float32).transpose(1, 2, 0)  # (T, 2, K)
    roll = p.predict(act, *start, cfg.dt, lateral_accel)
    for k, plan in enumerate(plans):
        ref = rollout_by_hand(cfg, [tuple(map(float, np.float32(c))) for c in plan], *start,
                              cfg.dt, lateral_accel)
        x, y, yaw, v, delta, heading = ref.T
        assert roll.v[:, k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
        assert np.arctan(roll.tan_delta[:, k]) == pytest.approx(delta, rel=1e-5, abs=1e-6), k
        assert roll.yaw[:, k] == pytest.approx(yaw, rel=1e-5, abs=1e-7), k
        assert roll.x[:, k] == pytest.approx(x, rel=1e-5, abs=1e-7), k
        assert roll.y[:, k] == pytest.approx(y, rel=1e-5, abs=1e-7), k
        assert roll.cos_yaw[:, k] == pytest.approx(np.cos(yaw), abs=1e-6), k
        assert roll.sin_yaw[:, k] == pytest.approx(np.sin(yaw), abs=1e-6), k
        assert roll.cos_heading[:, k] == pytest.approx(np.cos(heading), abs=1e-6), k
        assert roll.sin_heading[:, k] == pytest.approx(np.sin(heading), abs=1e-6), k


def test_model_rollout_decisive_steps_by_hand():
    cfg = MPPIConfig(**MODEL_CFG)
    p = MPPI(cfg, seed=0)
    # the first step's heading is beta of the first step's steering: from 0.1 rad slewing
    # 0.04 rad per 20 ms step toward 0.4, delta = 0.14 then 0.18
    roll = p.predict(hold(1.0, 0.4, 3)[:2], 1.0, 0.1, 0.02)
    beta0 = math.atan(0.12 / 0.3 * math.tan(0.14))
    assert roll.cos_heading[0, 0] == pytest.approx(math.cos(beta0), abs=1e-7)
    assert roll.sin_heading[0, 0] == pytest.approx(math.sin(beta0), abs=1e-7)
    assert roll.x[0, 0] == pytest.approx(-0.15 + 1.0 * math.cos(beta0) * 0.02, abs=1e-7)
    # friction limit below 0.1 m/s: 0.005 / 0.1 rad/s, not 0.005 / 0.08
    yaw = p.predict(hold(0.08, 0.3, 3), 0.08, 0.3, 0.02, lateral_accel=0.005).yaw
    assert yaw[0, 0] == pytest.approx(0.05 * 0.02, rel=1e-5)


def test_model_rollout_and_footprint_work_in_their_scratch():
    # a warm predict allocates no (T, K) array (only numpy's ufunc buffers, about 64 KiB): at
    # T = 100, K = 1024 one such array is 400 KiB. footprint answers in its scratch: the same
    # array on every call of one shape
    import tracemalloc
    steps, k = 100, 1024
    p = MPPI(MPPIConfig(num_samples=k), seed=0)
    act = np.zeros((steps, 2, k), np.float32)
    act[:, 0], act[:, 1] = np.linspace(-1.0, 3.0, k), np.linspace(-0.4, 0.4, k)
    for _ in range(2):
        p.predict(act, 1.0, 0.1, 0.01, lateral_accel=2.45)
    tracemalloc.start()
    try:
        p.predict(act, 1.0, 0.1, 0.01, lateral_accel=2.45)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 128 * 1024, f"predict allocated {peak / 1024:.0f} KiB"
    cm = p.costmap
    x = np.zeros((T, 8), np.float32)
    first = cm.footprint(x, x, x + 1, x)
    assert cm.footprint(x + 0.5, x, x + 1, x) is first


def test_cost_map_build_and_footprint_lookup_allocate_no_output_sized_arrays_and_warn_nothing():
    # a footprint lookup of 10 x 1024 poses gathers 30720 levels: np.take's default mode
    # ("raise") buffers them in a fresh 120 KiB array on every call; the indices are clipped
    # into the map already, so mode="clip" writes in place. A build warns nothing (numpy's
    # irfftn deprecates a shape given without its axes)
    import tracemalloc
    p = MPPI(MPPIConfig(), seed=0)
    cm = p.costmap
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cm.build(wall_ahead(0.8))
    rng = np.random.default_rng(0)
    x, y = (rng.uniform(-1.0, 1.0, (T, 1024)).astype(np.float32) for _ in range(2))
    yaw = rng.uniform(-math.pi, math.pi, (T, 1024))
    c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    cm.footprint(x, y, c, s)
    tracemalloc.start()
    try:
        cm.footprint(x, y, c, s)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 1024, f"a footprint lookup allocated {peak / 1024:.0f} KiB"
