"""The reset-free MDP (envs/mdp.py), tested with stand-in base policies of known output so
that it is tested apart from MPPI; and the env as built by envs.make."""
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import EnvConfig
from envs.mdp import SPEED_BOUNDS, downsample_indices
from mppi import SCAN_ANGLES


class StandIn:
    """A base policy that always answers the same action."""

    def __init__(self, action=(1.0, 0.1)):
        self.action = np.array(action, dtype=float)
        self.seeds = []

    def __call__(self, reading):
        return self.action

    def seed(self, seed):
        self.seeds.append(seed)


def make(base=(1.0, 0.1), residual=False, **kw):
    kw.setdefault("lidar_noise", 0.0)
    return envs.make(EnvConfig(**kw), residual=residual, base=StandIn(base))


def drive_into_wall(env, action=(3.0, 0.0)):
    for k in range(500):
        obs, r, term, trunc, info = env.step(np.array(action))
        if term:
            return k + 1, r, info
    raise AssertionError("never collided")


def test_spaces_and_layout():
    env = make()
    assert env.observation_space.shape == (3 * 25,)  # L = 3 x (5 + 18 ranges + 2)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.low.tolist() == pytest.approx([-1.0, -0.4189])
    assert env.action_space.high.tolist() == pytest.approx([3.0, 0.4189])
    res = make(residual=True)
    assert res.action_space.high.tolist() == pytest.approx([2.0, 0.4189])  # half the range
    assert res.action_space.low.tolist() == pytest.approx([-2.0, -0.4189])
    assert downsample_indices(18).tolist()[:3] == [0, 63, 127]
    assert downsample_indices(18)[-1] == 1080


def test_observation_entries_are_the_normalised_readings():
    env = make(base=(1.5, -0.2))
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(np.array([2.0, 0.1]))
    r = env.unwrapped.reading
    last = obs[-25:]
    lo, hi = SPEED_BOUNDS
    assert last[0] == pytest.approx((r.speed - lo) / (hi - lo), abs=1e-6)
    assert last[4] == pytest.approx((r.steering + 0.4189) / (2 * 0.4189), abs=1e-6)
    d = r.scan[downsample_indices(18)]
    assert last[5:23] == pytest.approx(np.clip(d / EnvConfig().range_max, 0, 1), abs=1e-6)
    assert last[23] == pytest.approx((1.5 + 1.0) / 4.0) and last[24] == pytest.approx(0.5 - 0.2 / 0.8378, abs=1e-6)
    # the history holds the previous steps in order (oldest first)
    assert obs[25] != obs[50] or obs[0] != obs[25]


def test_reward_is_eq2_on_the_state_reached():
    env = make(w_v=1.0, w_c=2.0)
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.array([2.0, 0.0]))
    assert not info["collision"] and r == pytest.approx(info["speed"])
    steps, r, info = drive_into_wall(env)
    v = info["speed"]
    assert info["collision"]
    assert r == pytest.approx(v - 2.0 * abs(v))  # w_v v - w_c |v| I


def test_full_command_and_residual_semantics():
    env = make(base=(1.0, 0.1))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([2.0, -0.3]))
    assert info["applied_action"] == pytest.approx([2.0, -0.3])  # w_b = 0
    _, _, _, _, info = env.step(np.array([5.0, -1.0]))
    assert info["applied_action"] == pytest.approx([3.0, -0.4189])  # clipped to the bounds
    env = make(base=(1.0, 0.1), residual=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, -0.3]))
    assert info["applied_action"] == pytest.approx([1.5, -0.2])  # a + w_b a_base, w_b = 1
    _, _, _, _, info = env.step(np.array([2.0, 0.4]))
    assert info["applied_action"] == pytest.approx([3.0, 0.4189])


def test_collision_terminates_and_the_base_policy_overrides():
    env = make(base=(1.0, 0.0), max_reset_steps=5)  # a base that cannot back out
    env.reset(seed=0)
    steps, r, info = drive_into_wall(env)
    assert info["collision"] and info["override"] is False
    with pytest.warns(UserWarning, match="restartable"):
        obs, info = env.reset()
    assert info["reset_timeout"] and info["reset_steps"] == 5 and info["collision"]
    # still in collision: the learner's action is replaced by the base action (Eq. 3)
    _, _, term, _, info = env.step(np.array([-1.0, 0.3]))
    assert info["override"] and info["applied_action"] == pytest.approx([1.0, 0.0])
    assert term


def test_reset_free_reset_drives_out_with_the_base_policy_and_never_teleports():
    env = make(base=(-1.0, 0.0), restart_clear_steps=10)  # a base that reverses
    env.reset(seed=0)
    drive_into_wall(env)
    before = env.unwrapped.car.info()["pose"]
    obs, info = env.reset()
    after = info["pose"]
    assert 10 <= info["reset_steps"] < 200 and not info["reset_timeout"]
    assert not info["collision"]
    moved = math.hypot(after[0] - before[0], after[1] - before[1])
    assert 0 < moved <= info["reset_steps"] * 1.0 * 0.02 + 1e-6  # driven, at <= 1 m/s
    # after a truncation there is no reset driving at all, and the pose is kept
    env = make(base=(0.0, 0.0), max_episode_steps=30)
    env.reset(seed=0)
    for k in range(30):
        _, _, term, trunc, info = env.step(np.array([0.5, 0.2]))
    assert trunc and not term
    pose = info["pose"]
    _, info = env.reset()
    assert info["reset_steps"] == 0 and info["pose"] == pose


def test_truncation_after_500_steps():
    env = make(base=(0.0, 0.0))
    env.reset(seed=0)
    for k in range(500):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0]))
        assert not term
        assert trunc == (k == 499)
    assert info["episode_path"].shape == (500, 3) and info["episode_path"].dtype == np.float32


def test_seeded_reset_restarts_from_the_initial_pose_and_reseeds():
    env = make(lidar_noise=0.01)
    base = env.unwrapped.base_policy
    o1, i1 = env.reset(seed=7)
    for _ in range(30):
        env.step(np.array([2.0, 0.3]))
    o2, i2 = env.reset(seed=7)
    mid_track = -EnvConfig().wall_radius / 2  # mid-way between the centre and the wall
    assert np.array_equal(o1, o2) and i1["pose"] == i2["pose"] == (0.0, mid_track, 0.0)
    assert base.seeds == [7, 7]


def test_nonfinite_actions_are_replaced_by_the_base_action_and_counted():
    env = make(base=(1.0, 0.1))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([np.nan, 0.0]))
    assert info["applied_action"] == pytest.approx([1.0, 0.1]) and info["nonfinite_actions"] == 1
    _, _, _, _, info = env.step(np.array([0.0, np.inf]))
    assert info["nonfinite_actions"] == 2
    with pytest.raises(ValueError, match="2 entries"):
        env.step(np.zeros(3))


def test_observations_stay_in_the_unit_box_over_long_random_rollouts():
    # a reversing stand-in and short resets keep this about driving, not about resetting
    env = make(base=(-0.5, 0.0), residual=True, lidar_noise=0.05, imu_noise=0.5,
               max_reset_steps=30)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    low, high, ends = 1.0, 0.0, 0
    for _ in range(3000):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and obs.shape == (75,)
        low, high = min(low, obs.min()), max(high, obs.max())
        if term or trunc:
            ends += 1
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                obs, _ = env.reset()
    assert 0.0 <= low and high <= 1.0 and ends > 0


def test_bad_settings_are_refused_with_the_flag_named():
    for kw, flag in [({"wall_radius": 0.0}, "--env.wall-radius"), ({"history": 0}, "--env.history"),
                     ({"mu": -0.1}, "--env.mu"), ({"tyre_model": "magic"}, "--env.tyre-model"),
                     ({"speed_min": 4.0}, "--env.speed-min"), ({"obs_delay": -1}, "--env.obs-delay"),
                     ({"mu": float("nan")}, "--env.mu"),
                     ({"dynamics": "exact"}, "--env.dynamics")]:
        with pytest.raises(ValueError, match=flag):
            envs.make(EnvConfig(**kw))


def test_gymnasium_env_checker_and_registration():
    from gymnasium.utils.env_checker import check_env
    env = envs.make(EnvConfig())  # the real MPPI base policy: determinism needs its seeding
    check_env(env, skip_render_check=True)
    env = gym.make(envs.SIM_ID, cfg=EnvConfig(mu=0.3))
    assert env.unwrapped.cfg.mu == 0.3
    env.reset(seed=0)
    env.step(env.action_space.sample())


def test_render_draws_the_arena_the_car_and_the_scan():
    env = envs.make(EnvConfig(), base=StandIn(), render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.array([1.0, 0.0]))
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    car = np.all(frame == (240, 150, 30), axis=-1)
    scan = np.all(frame == (30, 170, 60), axis=-1)
    wall = np.all(frame == (60, 60, 60), axis=-1)
    assert car.sum() > 50 and scan.sum() > 200 and wall.sum() > 500
    rows, cols = np.nonzero(car)
    assert rows.mean() > 250  # the car starts below the centre (y = -0.75)


# ------------------------------------------------- a scripted car: every reading known in advance
class ScriptedCar:
    """Answers start/resume/step with the next reading of a script and records the commands,
    so that a test knows the state before and after every step."""

    def __init__(self, start, steps, resume=None):
        self.start_reading, self.steps, self.resume_reading = start, list(steps), resume
        self.commands = []
        self.holds = 0

    def start(self, seed):
        return self.start_reading

    def step(self, speed, steering):
        self.commands.append((speed, steering))
        return self.steps.pop(0)

    def hold(self):
        self.holds += 1

    def resume(self):
        return self.resume_reading

    def close(self):
        pass

    def info(self):
        return {}


def reading(speed, hit=False, ahead=3.0, held=""):
    """A reading of that speed; ``hit``: beam 0 at 5 cm (the scripted indicator's collision);
    ``ahead``: the range straight ahead (beam 540); ``held``: the car stopped itself."""
    scan = np.full(1081, 3.0)
    scan[0] = 0.05 if hit else 3.0
    scan[540] = ahead
    return envs.Reading(speed=speed, steering=0.0, yaw_rate=0.0, accel_x=0.0, accel_y=0.0,
                        scan=scan, stamp=0.0, held=held)


def scripted_env(car, base=(1.0, 0.1), **kw):
    return envs.ResetFreeEnv(car, EnvConfig(**kw), StandIn(base), lambda scan: bool(scan[0] < 0.1))


def test_reward_weights_and_collision_are_those_of_the_state_reached():
    # speeds 0.5 (start) -> 1.0 -> 2.0 -> -1.5 with a collision: every reward must use the new
    # speed and the new indicator, never the previous ones
    car = ScriptedCar(reading(0.5), [reading(1.0), reading(2.0), reading(-1.5, hit=True)])
    env = scripted_env(car, w_v=0.5, w_c=3.0)
    env.reset(seed=0)
    rewards, terms = [], []
    for _ in range(3):
        _, r, term, trunc, info = env.step(np.array([2.0, 0.0]))
        rewards.append(r)
        terms.append(term)
    # w_v v: 0.5, 1.0; then w_v v - w_c |v| I = -0.75 - 4.5
    assert rewards == pytest.approx([0.5, 1.0, -5.25])
    assert terms == [False, False, True] and info["speed"] == -1.5


def test_history_is_oldest_first():
    car = ScriptedCar(reading(0.5), [reading(1.0), reading(2.0), reading(-1.0)])
    env = scripted_env(car)
    obs, _ = env.reset(seed=0)
    norm = lambda v: (v - SPEED_BOUNDS[0]) / (SPEED_BOUNDS[1] - SPEED_BOUNDS[0])  # noqa: E731
    assert obs[[0, 25, 50]] == pytest.approx([norm(0.5)] * 3)  # filled with the first reading
    obs, *_ = env.step(np.zeros(2))
    assert obs[[0, 25, 50]] == pytest.approx([norm(0.5), norm(0.5), norm(1.0)])
    obs, *_ = env.step(np.zeros(2))
    obs, *_ = env.step(np.zeros(2))
    assert obs[[0, 25, 50]] == pytest.approx([norm(1.0), norm(2.0), norm(-1.0)])


def test_restart_needs_consecutive_clear_steps_without_collision_or_a_wall_ahead():
    # after the collision the reset drives the base action; the clear count restarts on a
    # collision and on a return closer than 0.45 m straight ahead; a NaN ahead is free
    drive_out = [reading(-0.5), reading(-0.5, hit=True), reading(-0.5), reading(-0.5, ahead=0.3),
                 reading(-0.5, ahead=np.nan), reading(-0.5), reading(-0.5), reading(-0.5)]
    car = ScriptedCar(reading(0.5), [reading(1.0, hit=True)] + drive_out,
                      resume=reading(0.0, hit=True))
    env = scripted_env(car, base=(-1.0, 0.2), restart_clear_steps=3)
    env.reset(seed=0)
    assert env.step(np.array([2.0, 0.0]))[2]  # the collision
    _, info = env.reset()
    # clear counts 1, 0, 1, 0, 1, 2, 3: seven steps (of the eight scripted), all with the base action
    assert info["reset_steps"] == 7 and not info["reset_timeout"] and not info["collision"]
    assert car.commands[1:] == [(-1.0, 0.2)] * 7


def test_every_entry_of_a_step_is_normalised_over_its_bounds_by_hand():
    scan = np.full(1081, 3.0)
    scan[0], scan[63], scan[127] = np.nan, 9.0, 1.5  # kept beams 0, 1, 2: no return, far, near
    start = envs.Reading(speed=1.0, steering=0.2, yaw_rate=2.0, accel_x=-5.0, accel_y=10.0,
                         scan=scan, stamp=0.0)
    over = envs.Reading(speed=9.0, steering=-0.5, yaw_rate=20.0, accel_x=-30.0, accel_y=30.0,
                        scan=np.full(1081, 0.6), stamp=0.0)
    env = scripted_env(ScriptedCar(start, [over]), base=(1.0, 0.1))
    obs, _ = env.reset(seed=0)
    s = 2 * 0.4189
    # v over -3..4, yaw rate -8..8, a_x and a_y -20..20, steering +-0.4189
    assert obs[50:55] == pytest.approx([4 / 7, 10 / 16, 15 / 40, 30 / 40, (0.2 + 0.4189) / s])
    # ranges over 0..range_max (6 m): no return counts as range_max, beyond it clipped
    assert obs[55:58] == pytest.approx([1.0, 1.0, 0.25]) and obs[58:73] == pytest.approx(0.5)
    assert obs[73:75] == pytest.approx([2 / 4, (0.1 + 0.4189) / s])  # the base action
    obs, *_ = env.step(np.zeros(2))
    assert obs[50:75] == pytest.approx([1, 1, 0, 1, 0] + [0.1] * 18 + [0.5, (0.1 + 0.4189) / s])


class Recovering(StandIn):
    """A stand-in that records the ``recovering`` flag the env sets before each call."""

    def __init__(self, action=(-1.0, 0.0)):
        super().__init__(action)
        self.recovering, self.seen = False, []

    def __call__(self, reading):
        self.seen.append(self.recovering)
        return self.action


def test_the_reset_policy_is_told_it_recovers_until_the_state_is_restartable():
    drive_out = [reading(-0.5, ahead=0.3), reading(-0.5), reading(-0.5, hit=True), reading(-0.5),
                 reading(-0.5), reading(0.5)]
    car = ScriptedCar(reading(0.5), [reading(1.0, hit=True)] + drive_out,
                      resume=reading(0.0, hit=True))
    base = Recovering()
    env = envs.ResetFreeEnv(car, EnvConfig(restart_clear_steps=2), base,
                            lambda scan: bool(scan[0] < 0.1))
    env.reset(seed=0)
    env.step(np.zeros(2))  # the collision: no reset yet, not recovering
    assert base.seen == [False] * 4
    base.seen.clear()
    _, info = env.reset()
    # resume (hit), wall ahead, clear, hit, clear, clear: restartable after the last two
    assert base.seen == [True, True, False, True, False, False] and info["reset_steps"] == 5
    assert base.recovering is False  # the reset is over
    env.step(np.zeros(2))
    assert base.seen[-1] is False
    # a reset that gives up in the wall ends recovering too
    car = ScriptedCar(reading(0.5), [reading(1.0, hit=True)] + [reading(0.0, hit=True)] * 3,
                      resume=reading(0.0, hit=True))
    base = Recovering()
    env = envs.ResetFreeEnv(car, EnvConfig(max_reset_steps=2), base,
                            lambda scan: bool(scan[0] < 0.1))
    env.reset(seed=0)
    env.step(np.zeros(2))
    with pytest.warns(UserWarning, match="restartable"):
        _, info = env.reset()
    assert info["reset_timeout"] and base.seen[-3:] == [True] * 3 and base.recovering is False
    env.step(np.zeros(2))
    assert base.seen[-1] is False


def test_a_held_reading_truncates_and_the_reset_counts_from_the_reading_after_it():
    # the car stopped itself (a pause, the deadman): the episode ends truncated even in a
    # contact, and the car is held once
    car = ScriptedCar(reading(0.5), [reading(1.0), reading(1.0, hit=True, held="deadman")])
    env = scripted_env(car, w_v=1.0, w_c=1.0)
    env.reset(seed=0)
    assert env.step(np.zeros(2))[2:4] == (False, False) and car.holds == 0
    _, r, term, trunc, info = env.step(np.zeros(2))
    assert (term, trunc, info["held"]) == (False, True, "deadman") and car.holds == 1
    # during a reset, a held reading is replaced by the car's fresh reading after it (here
    # still in the wall): the clear count starts again from it
    drive_out = [reading(-0.5), reading(-0.5, held="pause"), reading(-0.5), reading(-0.5)]
    car = ScriptedCar(reading(0.5), [reading(1.0, hit=True)] + drive_out,
                      resume=reading(0.0, hit=True))
    env = scripted_env(car, restart_clear_steps=2)
    env.reset(seed=0)
    assert env.step(np.zeros(2))[2] and car.holds == 1
    _, info = env.reset()
    assert info["reset_steps"] == 4 and not info["collision"]


def test_truncation_at_max_episode_steps_and_a_collision_on_that_step_terminates():
    car = ScriptedCar(reading(0.5), [reading(1.0)] * 3 + [reading(1.0)] * 2
                      + [reading(1.0, hit=True)], resume=reading(1.0))
    env = scripted_env(car, max_episode_steps=3)
    env.reset(seed=0)
    ends = [env.step(np.zeros(2))[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)] and car.holds == 1
    _, info = env.reset()  # restartable: straight on, the step count from 0
    assert info["reset_steps"] == 0
    ends = [env.step(np.zeros(2))[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (True, False)] and car.holds == 2


@pytest.mark.parametrize("beam, distance, restartable", [
    (620, 0.3, False),   # 80 beams (0.349 rad) off the nose: inside the 0.35 rad sector
    (621, 0.3, True),    # 0.353 rad: outside it
    (460, 0.3, False),   # the same on the right
    (459, 0.3, True),
    (540, 0.45, True),   # at the free distance: free
    (540, 0.449, False)])
def test_restartable_sector_and_distance_edges(beam, distance, restartable):
    start = reading(0.0)
    start.scan[beam] = distance
    env = scripted_env(ScriptedCar(start, []))
    env.reset(seed=0)
    assert env.unwrapped.restartable() is restartable


class SpeedBase(StandIn):
    """A base policy whose action depends on the reading: (speed / 2, 0.01 * speed)."""

    def __call__(self, reading):
        return np.array([reading.speed / 2, 0.01 * reading.speed])


class TickRecorder:
    """Stands in for envs.ticklog.TickLog: keeps what the env hands it."""

    def __init__(self):
        self.ticks, self.events, self.closed, self.cars = [], [], False, []

    def record(self, phase, reading, collision, sent, arrived, car=None, **tick):
        self.ticks.append((phase, reading.speed, collision, sent, arrived, tick))
        self.cars.append(car)

    def event(self, kind, detail=None):
        self.events.append((kind, detail))

    def close(self):
        self.closed = True


def test_step_info_names_the_base_actions_of_both_states_and_the_tick_log_gets_every_tick():
    car = ScriptedCar(reading(0.5), [reading(1.0), reading(2.0, hit=True), reading(-1.0),
                                     reading(-1.0)], resume=reading(0.0, hit=True))
    env = envs.ResetFreeEnv(car, EnvConfig(restart_clear_steps=2), SpeedBase(),
                            lambda scan: bool(scan[0] < 0.1))
    log = env.tick_log = TickRecorder()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([[2.0, 0.1]]))  # a (1, 2) batch of one action
    assert info["base_action"] == pytest.approx([0.25, 0.005])  # of the state stepped from
    assert info["next_base_action"] == pytest.approx([0.5, 0.01])  # of the state reached
    assert info["applied_action"] == pytest.approx([2.0, 0.1])
    env.step(np.array([1.0, 0.0]))  # the collision
    env.reset()
    phases = [t[0] for t in log.ticks]
    assert phases == ["start", "learner", "learner", "resume", "reset", "reset"]
    assert [t[1:3] for t in log.ticks] == [(0.5, False), (1.0, False), (2.0, True),
                                           (0.0, True), (-1.0, False), (-1.0, False)]
    assert all(isinstance(t[3], float) and t[3] <= t[4] for t in log.ticks)  # sent, arrived
    learner = log.ticks[1][5]
    assert learner["applied"] == pytest.approx([2.0, 0.1]) and learner["reward"] == 1.0
    assert learner["base"] == pytest.approx([0.25, 0.005])
    assert learner["learner"] == pytest.approx([2.0, 0.1])
    assert not learner["override"] and not learner["nonfinite"] and learner["episode_step"] == 1
    assert (learner["terminated"], learner["truncated"]) == (False, False)
    assert learner["info"]["next_base_action"] == pytest.approx([0.5, 0.01])
    crash = log.ticks[2][5]
    assert (crash["terminated"], crash["truncated"], crash["episode_step"]) == (True, False, 2)
    reset = log.ticks[4][5]  # the reset drives the base action of the contact (0 m/s)
    assert reset["applied"] == pytest.approx([0.0, 0.0]) and reset["base"] == pytest.approx([0.0, 0.0])
    assert [e[0] for e in log.events] == ["episode_start", "episode_start"]
    assert log.events[1][1] == {"reset_steps": 2, "reset_timeout": False, "seed": None}
    assert log.events[0][1]["seed"] == 0
    closed = []
    car.close = lambda: closed.append("car") or None
    env.close()
    assert closed == ["car"] and log.closed
    with pytest.raises(ValueError, match=r"got shape \(3,\)"):
        env.step(np.zeros(3))


def test_an_unseeded_first_reset_draws_the_run_seed_from_the_env_rng():
    # the first reset without a seed draws the run's seed from env.np_random, a non-negative
    # 31-bit int, and hands it to the base policy and the car; the tick log records it
    def unseeded_start(k):
        car = ScriptedCar(reading(0.5), [])
        started = []
        car.start = lambda seed: started.append(seed) or car.start_reading
        env = scripted_env(car)
        env.np_random = np.random.default_rng(k)  # the env's rng in a known state
        log = env.tick_log = TickRecorder()
        env.reset()
        seeds = env.base_policy.seeds
        assert len(seeds) == 1 and type(seeds[0]) is int and 0 <= seeds[0] < 2**31
        assert started == seeds and log.events[0] == ("episode_start", {
            "reset_steps": 0, "reset_timeout": False, "seed": seeds[0]})
        return seeds[0]

    seeds = [unseeded_start(k) for k in range(20)]
    assert len(set(seeds)) == 20 and max(seeds) > 2**30  # spread over the 31 bits
    assert unseeded_start(3) == seeds[3]  # the same rng state, the same seed
    # gymnasium's contract: reset(seed) seeds env.np_random
    draws = []
    for _ in range(2):
        env = scripted_env(ScriptedCar(reading(0.5), []))
        env.reset(seed=7)
        assert env.np_random_seed == 7
        draws.append(env.np_random.integers(2**31, size=4))
    assert np.array_equal(draws[0], draws[1])


def test_close_without_a_tick_log_closes_the_car():
    car = ScriptedCar(reading(0.5), [])
    closed = []
    car.close = lambda: closed.append("car")
    env = scripted_env(car)
    with pytest.raises(RuntimeError, match=r"^call reset\(\) before step\(\)$"):
        env.step(np.zeros(2))
    assert car.commands == []
    env.reset(seed=0)
    env.close()
    assert closed == ["car"]


def test_defaults_spaces_and_an_out_of_bounds_base_action():
    car = ScriptedCar(reading(0.5), [reading(1.0)])
    env = scripted_env(car, base=(5.0, -1.0))  # residual defaults to off: full commands
    assert env.action_space.high.tolist() == pytest.approx([3.0, 0.4189])
    assert env.action_space.dtype == np.float32 and env.action_space.low.dtype == np.float32
    assert env.observation_space.low.max() == 0.0 and env.observation_space.high.min() == 1.0
    _, info = env.reset(seed=0)
    assert info["base_action"] == pytest.approx([3.0, -0.4189])  # clipped to the bounds
    res = envs.ResetFreeEnv(ScriptedCar(reading(0.5), []), EnvConfig(), StandIn(), lambda s: False,
                            residual=True)
    assert res.action_space.high.dtype == np.float32 and res.action_space.low.dtype == np.float32
    with pytest.raises(ValueError, match="render_mode"):
        envs.ResetFreeEnv(car, EnvConfig(), StandIn(), lambda s: False, render_mode="human")


def test_the_tick_log_gets_the_car_the_override_after_a_contact_and_a_nonfinite_action():
    # the car (the real car's overrun count), the override of a step from a contact and the
    # learner's NaN, each as the tick log's own argument
    car = ScriptedCar(reading(0.5, hit=True), [reading(1.0), reading(1.0)])
    env = scripted_env(car, base=(1.0, 0.1))
    log = env.tick_log = TickRecorder()
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([2, 0]))  # from the contact: the base action
    assert not term and info["override"] is True
    assert info["applied_action"] == pytest.approx([1.0, 0.1])
    assert info["applied_action"].dtype == np.float64
    _, _, _, _, info = env.step(np.array([np.nan, 0.0]))
    assert info["applied_action"] == pytest.approx([1.0, 0.1])
    assert info["applied_action"].dtype == np.float64
    over, nan = log.ticks[1][5], log.ticks[2][5]
    assert over["override"] is True and over["nonfinite"] is False
    assert nan["override"] is False and nan["nonfinite"] is True
    assert len(log.cars) == 3 and all(c is car for c in log.cars)


def test_reset_info_gives_the_speed_of_the_reading_the_episode_starts_from():
    car = ScriptedCar(reading(0.5), [reading(1.0, hit=True), reading(-0.25), reading(-0.75)],
                      resume=reading(0.0, hit=True))
    env = scripted_env(car, base=(-1.0, 0.0), restart_clear_steps=2)
    _, info = env.reset(seed=0)
    assert info["speed"] == 0.5
    env.step(np.zeros(2))  # the collision
    _, info = env.reset()
    assert info["reset_steps"] == 2 and info["speed"] == -0.75


def test_the_seeded_start_never_tells_the_base_policy_it_recovers():
    # a run that starts in a contact is not a reset: the base policy plans as a driver
    car = ScriptedCar(reading(0.0, hit=True), [reading(0.0)])
    base = Recovering()
    env = envs.ResetFreeEnv(car, EnvConfig(), base, lambda scan: bool(scan[0] < 0.1))
    _, info = env.reset(seed=0)
    assert info["collision"] and base.seen == [False] * 3 and base.recovering is False
    env.step(np.zeros(2))
    assert base.seen == [False] * 4


def test_a_beam_exactly_at_the_sector_edge_counts_as_ahead():
    edge = float(SCAN_ANGLES[620])  # 80 beams left of the nose; beam 460 is its mirror
    assert -float(SCAN_ANGLES[460]) == edge
    for beam, restartable in [(620, False), (460, False), (621, True), (459, True)]:
        start = reading(0.0)
        start.scan[beam] = 0.3
        env = scripted_env(ScriptedCar(start, []), restart_free_angle=edge)
        env.reset(seed=0)
        assert env.front.tolist() == list(range(460, 621))
        assert env.restartable() is restartable


class PosedCar(ScriptedCar):
    """A scripted car that reports its pose: after its k-th step at (0.01 k, -0.02 k, 0.5)."""

    def __init__(self, start, steps, resume=None):
        super().__init__(start, steps, resume)
        self.k = 0

    def step(self, speed, steering):
        self.k += 1
        return super().step(speed, steering)

    def info(self):
        return {"pose": (0.01 * self.k, -0.02 * self.k, 0.5)}


def test_the_trail_holds_the_last_250_positions_only_with_a_render_mode():
    car = PosedCar(reading(0.5), [reading(1.0)] * 260)
    env = envs.ResetFreeEnv(car, EnvConfig(), StandIn(), lambda scan: False,
                            render_mode="rgb_array")
    env.reset(seed=0)
    assert list(env.path) == []  # a seeded start begins a new trail
    for _ in range(3):
        env.step(np.zeros(2))
    assert list(env.path) == [(0.01 * k, -0.02 * k) for k in (1, 2, 3)]  # x, y of each pose
    for _ in range(257):
        env.step(np.zeros(2))
    assert list(env.path) == [(0.01 * k, -0.02 * k) for k in range(11, 261)]  # the last 250
    env = envs.ResetFreeEnv(PosedCar(reading(0.5), [reading(1.0)] * 5), EnvConfig(), StandIn(),
                            lambda scan: False)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(2))
    assert len(env.path) == 0  # no render mode: no trail


def test_render_draws_the_trail_behind_the_car_and_the_car_red_in_a_contact():
    car = PosedCar(reading(0.5), [reading(1.0)] * 99 + [reading(1.0, hit=True)])
    env = envs.ResetFreeEnv(car, EnvConfig(), StandIn(), lambda scan: bool(scan[0] < 0.1),
                            render_mode="rgb_array", arena=(3.0, 1.0))
    env.reset(seed=0)
    assert not np.any(np.all(env.render() == (80, 120, 230), axis=-1))  # no trail yet
    for _ in range(100):
        _, _, term, _, _ = env.step(np.zeros(2))
    assert term  # the last step ends in a contact, at (1, -2)
    frame = env.render()
    half = 3.0 * 1.05
    scale = 400 / (2 * half)

    def world(mask):  # the world (x, y) of each pixel of the mask
        rows, cols = np.nonzero(mask)
        return (cols + 0.5) / scale - half, half - (rows + 0.5) / scale

    x, y = world(np.all(frame == (80, 120, 230), axis=-1))  # the trail, one pixel a pose
    assert len(x) > 50 and np.max(np.abs(y + 2 * x)) < 0.03  # on the line y = -2 x
    assert x.min() < 0.05 and x.max() > 0.6  # from the first pose to the car's tail
    x, y = world(np.all(frame == (220, 40, 40), axis=-1))  # the car, red: in a contact
    assert len(x) > 300 and not np.any(np.all(frame == (240, 150, 30), axis=-1))
    assert x.mean() == pytest.approx(1.0, abs=0.02) and y.mean() == pytest.approx(-2.0, abs=0.02)
    x, y = world(np.all(frame == (30, 170, 60), axis=-1))  # the scan: 3 m returns (in view)
    assert len(x) > 500 and np.max(np.hypot(x - 1.0, y + 2.0)) < 3.2


def test_episode_stats_count_slow_steps_and_speed_command_sign_changes_by_hand():
    # measured speeds 0.1, 0.3 (not below 0.3), -0.2, 1.0, 0.25, 0.5, 2.0 (in collision: the
    # end); commanded speeds -1, +0.05 (the dead band's edge: a direction), -1, +0.02 (inside
    # the dead band: no direction, the - goes on), -0.5, +1, -1
    speeds = [0.1, 0.3, -0.2, 1.0, 0.25, 0.5, 2.0]
    commands = [-1.0, 0.05, -1.0, 0.02, -0.5, 1.0, -1.0]
    car = ScriptedCar(reading(0.5), [reading(v, hit=(k == 6)) for k, v in enumerate(speeds)]
                      + [reading(0.2, hit=True)], resume=reading(0.0))
    env = scripted_env(car)
    env.reset(seed=0)
    for cmd in commands[:-1]:
        *_, info = env.step(np.array([cmd, 0.0]))
        assert "episode_stats" not in info  # only on the episode's last step
    _, _, terminated, _, info = env.step(np.array([commands[-1], 0.0]))
    assert terminated
    # slow: |v| < 0.3 on 3 of 7 steps; directions - + - (none) - + -: four changes
    assert info["episode_stats"] == pytest.approx(
        {"mean_speed": 3.95 / 7, "slow_share": 3 / 7, "speed_sign_changes": 4})
    assert [c[0] for c in car.commands] == pytest.approx(commands)
    env.reset()  # the next episode counts from zero
    assert env.episode_stats() == {"mean_speed": 0.0, "slow_share": 0.0, "speed_sign_changes": 0}
    # a one-step episode: its own speed, and a first command has nothing to change from
    *_, info = env.step(np.array([-1.0, 0.0]))
    assert info["episode_stats"] == pytest.approx(
        {"mean_speed": 0.2, "slow_share": 1.0, "speed_sign_changes": 0})


def test_render_draw_frame_pixel_by_pixel():
    from envs.render import SIZE, draw_frame
    half = 2.0 * 1.05
    scale = SIZE / (2 * half)

    def px(x, y, cx=0.0, cy=0.0, h=half):  # (row, column) of a world point
        return int(np.floor((h + cy - y) * scale)), int(np.floor((x - cx + h) * scale))

    # the car at (0.5, -0.5) facing +y (long axis vertical); one return 1 m ahead of the LiDAR
    scan = np.full(1081, np.nan)
    scan[540] = 1.0
    img = draw_frame((2.0, 1.0), (0.5, -0.5, math.pi / 2), scan, [(-1.0, 0.5), (-0.5, 1.0)],
                     False)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    colour = lambda x, y: tuple(img[px(x, y)])  # noqa: E731
    assert colour(0.5, -0.5) == (240, 150, 30)                 # the body
    assert colour(0.5, -0.5 + 0.27) == colour(0.5 + 0.14, -0.5) == (240, 150, 30)
    assert colour(0.5, -0.5 + 0.32) == colour(0.5 + 0.18, -0.5) == (255, 255, 255)
    assert colour(2.0, 0.0) == colour(0.0, -1.0) == (60, 60, 60)  # outer and inner wall
    assert colour(1.5, 0.0) == (255, 255, 255)
    r, c = px(0.5, -0.5 + 0.10 + 1.0)  # the return: LiDAR 0.10 ahead of the CG, 3 x 3 dots
    assert (img[r - 1:r + 2, c - 1:c + 2] == (30, 170, 60)).all()
    assert tuple(img[r - 2, c]) == tuple(img[r, c + 2]) == (255, 255, 255)
    for x, y in ((-1.0, 0.5), (-0.5, 1.0)):  # the path, one pixel each
        assert colour(x, y) == (80, 120, 230)
        rr, cc = px(x, y)
        assert tuple(img[rr + 1, cc]) == (255, 255, 255)
    assert (np.all(img == (80, 120, 230), axis=-1)).sum() == 2
    # in a contact the body is red; the real car's view (no arena) centres on the car, 3 m
    ahead = np.full(1081, np.nan)
    ahead[540] = 1.0  # a return 1 m ahead of the LiDAR, 1.1 m ahead of the car, at (11.1, 20)
    red = draw_frame(None, (10.0, 20.0, 0.0), ahead, [(9.0, 21.0)], True)
    h = 3.0 * 1.05
    s = SIZE / (2 * h)
    assert tuple(red[int(h * s), int(h * s)]) == (220, 40, 40)
    assert tuple(red[int(h * s), int((1.1 + h) * s)]) == (30, 170, 60)  # the car's own frame
    assert tuple(red[int((h - 1.0) * s), int((h - 1.0) * s)]) == (80, 120, 230)  # the path
    assert not np.any(np.all(red == (60, 60, 60), axis=-1))  # no walls drawn
    car = np.all(red == (220, 40, 40), axis=-1)
    rows, cols = np.nonzero(car)
    assert cols.max() - cols.min() + 1 == pytest.approx(0.58 * s, abs=1.5)  # facing +x
    assert rows.max() - rows.min() + 1 == pytest.approx(0.31 * s, abs=1.5)
    blank = draw_frame((2.0, 0.0), None, None, [], False)  # no pose: the car at the centre
    assert tuple(blank[SIZE // 2, SIZE // 2]) == (240, 150, 30)
    assert (np.all(blank == (60, 60, 60), axis=-1)).sum() > 500  # the outer wall only
    assert tuple(blank[px(1.0, 0.0)]) == (255, 255, 255)  # inner radius 0: no inner wall


def test_render_draw_frame_edges_rotation_and_pixel_centres():
    from envs.render import SIZE, draw_frame
    half = 2.0 * 1.05
    scale = SIZE / (2 * half)
    centre = -half + (np.arange(SIZE) + 0.5) / scale  # world x of each column's centre

    # a car turned by 0.5 rad: body along the heading, not across it
    yaw = 0.5
    img = draw_frame((2.0, 0.0), (0.3, 0.2, yaw), None, [], False)
    body = np.all(img == (240, 150, 30), axis=-1)

    def at(x, y):
        return body[int(np.floor((half - y) * scale)), int(np.floor((x + half) * scale))]

    c, s = math.cos(yaw), math.sin(yaw)
    assert at(0.3 + 0.26 * c, 0.2 + 0.26 * s) and at(0.3 - 0.26 * c, 0.2 - 0.26 * s)
    assert not at(0.3 - 0.26 * s, 0.2 + 0.26 * c) and not at(0.3 + 0.26 * s, 0.2 - 0.26 * c)
    assert not at(0.0, 0.0)  # inner radius 0: no wall at the centre either
    assert tuple(img[int(half * scale), int(half * scale)]) == (255, 255, 255)
    # facing +x at the origin: the body's columns are those whose centre lies within 0.29 m
    flat = np.all(draw_frame((2.0, 0.0), (0.0, 0.0, 0.0), None, [], False) == (240, 150, 30),
                  axis=-1)
    assert np.flatnonzero(flat.any(axis=0)).tolist() == np.flatnonzero(
        np.abs(centre) <= 0.29).tolist()
    rows_y = half - (np.arange(SIZE) + 0.5) / scale  # world y of each row's centre
    assert np.flatnonzero(flat.any(axis=1)).tolist() == np.flatnonzero(
        np.abs(rows_y) <= 0.155).tolist()
    # no pose: the car at the origin facing +x, as above
    assert (np.all(draw_frame((2.0, 0.0), None, None, [], False) == (240, 150, 30), axis=-1)
            == flat).all()
    # the wall is 2 pixels either side of its radius: 2.5 pixels out is blank
    wall = np.all(img == (60, 60, 60), axis=-1)
    r0 = int(np.floor((half - 0.0) * scale))  # the row through the centre
    dist = np.abs(np.abs(centre) - 2.0) * scale  # pixels from the wall along that row
    np.testing.assert_array_equal(wall[r0], dist < 2.0)
    # path dots on the first and last row and column are drawn, those beyond are dropped
    edge = 1e-6
    path = [(-half + edge, half - edge), (half - edge, -half + edge), (half + 0.1, 0.0),
            (0.0, -half - edge)]  # the last two: one column and one row beyond the frame
    e = np.all(draw_frame((2.0, 0.0), (0.0, 0.0, 0.0), None, path, False) == (80, 120, 230),
               axis=-1)
    assert e[0, 0] and e[SIZE - 1, SIZE - 1] and e.sum() == 2
    # a return seen by a car facing +x: the LiDAR sits 0.10 m ahead of the CG
    scan = np.full(1081, np.nan)
    scan[540] = 1.0
    dots = np.all(draw_frame((2.0, 0.0), (-0.5, 0.0, 0.0), scan, [], False) == (30, 170, 60),
                  axis=-1)
    rows, cols = np.nonzero(dots)
    j = int(np.floor((-0.5 + 0.10 + 1.0 + half) * scale))
    assert sorted(set(cols.tolist())) == [j - 1, j, j + 1] and len(rows) == 9


@pytest.mark.parametrize("gap", [False, True])
def test_a_restored_env_drives_on_exactly_as_the_one_it_was_saved_from(gap):
    """snapshot -> torch.save -> torch.load(weights_only) -> restore into a fresh env: the same
    actions give the same observations, rewards and reset-free resets, bit for bit, with the
    MPPI base policy, sensor noise, late readings and commands, and the braking pause."""
    import io

    import torch
    cfg = EnvConfig()
    if gap:
        cfg = EnvConfig(lidar_noise=0.03, imu_noise=0.05, obs_delay=1, action_delay=2,
                        tyre_model="saturating", pause_brake=True)
    acts = np.random.default_rng(0).uniform([-1, -0.4], [3, 0.4], (3000, 2))

    def drive(env, k, episodes):
        log = []
        while episodes:
            obs, r, term, trunc, _ = env.step(acts[k % len(acts)])
            k += 1
            log.append((obs, r))
            if term or trunc:
                episodes -= 1
                obs, info = env.reset()
                log.append((obs, info["reset_steps"]))
        return k, log

    a = envs.make(cfg)
    a.reset(seed=5)
    k, _ = drive(a, 0, 3)
    buf = io.BytesIO()
    torch.save({"env": a.unwrapped.snapshot()}, buf)
    buf.seek(0)
    b = envs.make(cfg)
    obs_b = b.unwrapped.restore(torch.load(buf, weights_only=True)["env"])
    assert np.array_equal(obs_b, a.unwrapped._obs())
    (_, log_a), (_, log_b) = drive(a, k, 4), drive(b, k, 4)
    assert any(isinstance(r, int) and r > 0 for _, r in log_a)  # a reset drove
    assert len(log_a) == len(log_b)
    for (oa, ra), (ob, rb) in zip(log_a, log_b):
        assert np.array_equal(oa, ob) and ra == rb
    # a fresh env from the seeded start drives otherwise: the state is what carried over
    c = envs.make(cfg)
    c.reset(seed=5)
    assert not np.array_equal(drive(c, k, 1)[1][0][0], log_a[0][0])


@pytest.mark.parametrize("gap", [False, True])
def test_a_state_saved_mid_episode_continues_the_episode_when_asked(gap):
    """restore(..., continue_episode=True) of a car 25 steps into its episode: the episode
    goes on step for step as in the env it was saved from (the same observations, rewards,
    end and driving measures), with sensor noise, late readings and commands in the gap."""
    cfg = EnvConfig(max_episode_steps=60)
    if gap:
        cfg = EnvConfig(max_episode_steps=60, lidar_noise=0.03, imu_noise=0.05, obs_delay=1,
                        action_delay=2, tyre_model="saturating", pause_brake=True)
    acts = np.random.default_rng(1).uniform([0.5, -0.3], [2.5, 0.3], (60, 2))
    a = envs.make(cfg)
    a.reset(seed=4)
    for k in range(25):
        assert not any(a.step(acts[k])[2:4])
    saved = a.unwrapped.snapshot()
    b = envs.make(cfg)
    obs_b = b.unwrapped.restore(saved, continue_episode=True)
    assert np.array_equal(obs_b, a.unwrapped._obs()) and not b.unwrapped.episode_over
    assert b.unwrapped.car.state == a.unwrapped.car.state  # not held
    k, done = 25, False
    while not done:
        oa, ra, ta, ua, _ = a.step(acts[k])
        ob, rb, tb, ub, _ = b.step(acts[k])
        assert np.array_equal(oa, ob) and (ra, ta, ua) == (rb, tb, ub)
        done, k = ta or ua, k + 1
    assert b.unwrapped.episode_steps == k and a.unwrapped.episode_stats() == b.unwrapped.episode_stats()


def test_a_state_saved_mid_episode_holds_the_car_and_resumes_with_a_reset_free_reset():
    a = envs.make(EnvConfig(pause_brake=True))
    a.reset(seed=2)
    for _ in range(30):
        _, _, term, trunc, _ = a.step([2.0, 0.0])
        assert not (term or trunc)
    saved = a.unwrapped.snapshot()
    assert saved["episode_steps"] == 30 and not saved["episode_over"]
    assert saved["car"]["state"][3] > 1.0  # moving
    b = envs.make(EnvConfig(pause_brake=True))
    b.unwrapped.restore(saved)
    assert b.unwrapped.episode_over and b.unwrapped.car.state[3] == 0.0  # held: braked to rest
    x, y = saved["car"]["state"][:2]
    _, info = b.reset()  # reset-free: from where it stood, not the initial pose
    assert math.hypot(info["pose"][0] - x, info["pose"][1] - y) < 1.0
    assert b.unwrapped.episode_steps == 0
    # the real car has no state to save: None, and the scripts start it afresh
    a.unwrapped.car.snapshot = None
    assert a.unwrapped.snapshot() is None
