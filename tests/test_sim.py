"""The simulated car: dynamics against hand-computed values, the scan against analytic
ray-circle distances, wall contact, sensors and the sim-to-real gap settings."""
import math

import numpy as np
import pytest

from envs import EnvConfig
from envs.sim import (P, SCAN_ANGLES, SimCar, constrain, derivatives, footprint_hits_wall,
                      pid, ray_ranges, rk4)
from gym_reference import GymCar

G = 9.81
L = P.lf + P.lr


def quiet(**kw):
    """A config without sensor noise, so readings are exact."""
    return EnvConfig(lidar_noise=0.0, **kw)


def test_kinematic_regime_matches_hand_computed_rates():
    # below 0.5 m/s, F1TENTH-Gym's centre-of-gravity kinematic model: position along
    # yaw + beta_k with beta_k = atan(lr/L tan(delta)), yaw' = v cos(beta_k) tan(delta) / L,
    # beta' = d beta_k / dt, and the yaw rate state follows the state's own beta
    v, delta, yaw, beta = 0.3, 0.2, 0.4, 0.05
    d = derivatives((0.0, 0.0, delta, v, yaw, 0.7, beta), sv=0.5, accel=1.0, mu=0.25,
                    saturating=False)
    beta_k = math.atan(math.tan(0.2) * 0.17145 / 0.3302)
    assert d[0] == pytest.approx(0.3 * math.cos(0.4 + beta_k))
    assert d[1] == pytest.approx(0.3 * math.sin(0.4 + beta_k))
    assert d[4] == pytest.approx(0.3 * math.cos(beta_k) * math.tan(0.2) / 0.3302)
    # d/dt atan(c tan(delta)) = c sv / (cos^2(delta) (1 + c^2 tan^2(delta))), c = lr / L
    c = 0.17145 / 0.3302
    beta_rate = c * 0.5 / (math.cos(0.2) ** 2 * (1 + (c * math.tan(0.2)) ** 2))
    assert d[6] == pytest.approx(beta_rate)
    # yaw rate' = (a cos(beta) tan(delta) - v sin(beta) tan(delta) beta'
    #              + v cos(beta) sv / cos^2(delta)) / L
    assert d[5] == pytest.approx((1.0 * math.cos(0.05) * math.tan(0.2)
                                  - 0.3 * math.sin(0.05) * math.tan(0.2) * beta_rate
                                  + 0.3 * math.cos(0.05) * 0.5 / math.cos(0.2) ** 2) / 0.3302)
    assert d[2] == 0.5 and d[3] == 1.0
    # the corrected variant: yaw' = v tan(delta) / L, yaw rate' = a tan/L + v sv / (L cos^2),
    # beta' = 0 (yaw rate and beta are reset after each step instead)
    d = derivatives((0.0, 0.0, delta, v, yaw, 0.7, beta), sv=0.5, accel=1.0, mu=0.25,
                    saturating=False, corrected=True)
    assert d[0] == pytest.approx(0.3 * math.cos(0.4 + beta_k))
    assert d[4] == pytest.approx(0.3 * math.tan(0.2) / 0.3302)
    assert d[5] == pytest.approx(1.0 * math.tan(0.2) / 0.3302
                                 + 0.3 * 0.5 / (0.3302 * math.cos(0.2) ** 2))
    assert d[6] == 0.0


def test_reversing_stays_kinematic_and_stable():
    car = SimCar(quiet(wall_radius=20.0))
    car.start(0)
    for _ in range(150):  # 3 s of reversing at -1 m/s with the wheel turned
        car.step(-1.0, 0.3)
    _, _, delta, v, _, r, beta = car.state
    assert v == pytest.approx(-1.0, abs=0.05)
    # F1TENTH-Gym integrates yaw rate and slip angle in the kinematic branch; from rest they
    # stay on the kinematic values beta_k = atan(lr/L tan(delta)), v cos(beta_k) tan(delta) / L
    beta_k = math.atan(math.tan(delta) * P.lr / L)
    assert beta == pytest.approx(beta_k, rel=1e-6)
    assert r == pytest.approx(v * math.cos(beta_k) * math.tan(delta) / L, rel=1e-6)
    assert abs(r) < 2.0
    # the corrected variant resets them to v tan(delta) / L and beta_k after every step
    car = SimCar(quiet(wall_radius=20.0, dynamics="corrected"))
    car.start(0)
    for _ in range(150):
        car.step(-1.0, 0.3)
    _, _, delta, v, _, r, beta = car.state
    assert v == pytest.approx(-1.0, abs=0.05)
    assert r == pytest.approx(v * math.tan(delta) / L, rel=1e-12)
    assert beta == pytest.approx(math.atan(math.tan(delta) * P.lr / L), rel=1e-12)


def test_straight_line_acceleration_follows_the_low_level_controller():
    car = SimCar(quiet(wall_radius=50.0))
    car.start(0)
    y0 = car.state[1]
    # hand-integrated: accel = kp (3 - v) clipped to a_max, kp = 2 a_max / v_max at v <= 0
    # (F1TENTH-Gym's branch at standstill), 10 a_max / v_max once moving; Euler is exact for
    # a constant input over each 10 ms step
    v, x = 0.0, 0.0
    for _ in range(50):
        car.step(3.0, 0.0)
        for _ in range(2):
            kp = 10 * 9.51 / 20.0 if v > 0 else 2 * 9.51 / 20.0
            a = min(kp * (3.0 - v), 9.51)
            x += v * 0.01 + 0.5 * a * 0.01 ** 2
            v += a * 0.01
    assert car.state[3] == pytest.approx(v, rel=1e-9)
    assert car.state[0] == pytest.approx(x, rel=1e-9)
    assert car.state[1] == pytest.approx(y0) and car.state[4] == pytest.approx(0.0)


def test_steady_circle_radius_matches_the_linear_single_track_solution():
    # steady state (accel 0): yaw_rate' = 0 and beta' = 0 are two linear equations in
    # (beta, r); solved by hand below with F1TENTH's parameters at mu = 0.25
    mu, v, delta = 0.25, 3.0, 0.2
    Cf, Cr, lf, lr, h, m, I = P.C_Sf, P.C_Sr, P.lf, P.lr, P.h, P.m, P.I
    A = np.array([
        [lr * Cr * G * lf - lf * Cf * G * lr, -(lf ** 2 * Cf * G * lr + lr ** 2 * Cr * G * lf) / v],
        [-mu / (v * L) * (Cr * G * lf + Cf * G * lr),
         mu / (v * L) * (Cr * G * lf * lr - Cf * G * lr * lf) / v - 1.0]])
    b = -np.array([lf * Cf * G * lr * delta, mu / (v * L) * Cf * G * lr * delta])
    beta, r = np.linalg.solve(A, b)
    radius = v / r
    assert radius > 1.3 * L / math.tan(delta)  # heavy understeer: far wider than the KBM's
    # integrate the model itself with the steering and speed held: it settles there
    s = (0.0, 0.0, delta, v, 0.0, 0.0, 0.0)
    for _ in range(800):
        s = rk4(s, 0.0, 0.0, 0.01, mu, False)
    assert s[5] == pytest.approx(r, rel=1e-4) and s[6] == pytest.approx(beta, rel=1e-4)
    # the full car (low-level controller, steering delay) circles with that radius too
    car = SimCar(quiet(wall_radius=50.0))
    car.start(0)
    for _ in range(400):
        car.step(3.0, delta)
    _, _, d, vv, _, rr, _ = car.state
    assert d == pytest.approx(delta, abs=0.033)  # bang-bang steering chatters within one step
    assert vv == pytest.approx(3.0, abs=1e-3)
    assert vv / rr == pytest.approx(radius, rel=0.08)


# 12 s of mixed driving: speed up, full lock left then right at 3 m/s, brake below the 0.5 m/s
# kinematic switch and turn there, reverse at full lock, drive off again
MIXED_COMMANDS = ([(3.0, 0.0)] * 75 + [(3.0, 0.4189)] * 100 + [(3.0, -0.4189)] * 100
                  + [(0.3, 0.2)] * 60 + [(0.3, -0.4189)] * 40 + [(-1.0, 0.4189)] * 75
                  + [(-1.0, -0.3)] * 25 + [(2.0, 0.1)] * 75 + [(2.5, -0.4189)] * 50)


def replay_mixed_commands(**settings):
    """(project car states, reference states) after every control step, wall out of reach."""
    car = SimCar(quiet(wall_radius=1000.0, **settings))
    car.start(0)
    ref = GymCar(car.state[0], car.state[1], car.state[4], mu=0.25)
    ours, theirs = [], []
    for cmd in MIXED_COMMANDS:
        car.step(*cmd)
        ref.physics_step(*cmd)
        ref.physics_step(*cmd)
        ours.append(car.state)
        theirs.append(ref.state.copy())
        assert not car.info()["contact"]
    diff = np.array(ours) - np.array(theirs)
    diff[:, 4] = np.remainder(diff[:, 4] + math.pi, 2 * math.pi) - math.pi  # the gym wraps yaw
    return np.array(ours), np.array(theirs), diff


def test_default_car_replays_f1tenth_gym_exactly():
    ours, theirs, diff = replay_mixed_commands()  # default settings
    assert len(MIXED_COMMANDS) * 0.02 >= 12.0
    # the sequence exercises what it is meant to: both limits, overshoot, kinematic, reverse
    assert theirs[:, 2].max() > 0.4189 + 0.01 and theirs[:, 2].min() < -0.4189 - 0.01
    assert theirs[:, 3].max() > 2.9 and theirs[:, 3].min() < -0.9
    v = theirs[:, 3]
    assert np.sum((v >= 0) & (v < 0.5)) > 50 and np.sum(v < -0.5) > 50  # kinematic both ways
    assert np.abs(diff).max() < 1e-9


def test_corrected_dynamics_depart_from_f1tenth_gym():
    ours, theirs, diff = replay_mixed_commands(dynamics="corrected")
    assert np.abs(ours[:, 2]).max() <= 0.4189  # clamped at the servo limit
    assert np.hypot(diff[-1, 0], diff[-1, 1]) > 0.1  # metres apart after 12 s
    # identical until the steering first reaches its limit, 1.5 s + 0.1 s into the sequence
    first = np.argmax(np.abs(diff).max(axis=1) > 1e-9)
    assert 75 < first < 90


def test_saturating_tyres_match_linear_at_small_slip_and_bound_the_force():
    s = (0.0, 0.0, 0.001, 2.0, 0.0, 0.0, 0.0)
    lin = derivatives(s, 0.0, 0.0, 0.25, False)
    sat = derivatives(s, 0.0, 0.0, 0.25, True)
    assert sat[5] == pytest.approx(lin[5], rel=1e-4)
    # at a huge slip angle the lateral force saturates at mu * F_z: m v (beta' + r) <= mu m g
    s = (0.0, 0.0, 0.4, 2.0, 0.0, 0.0, -0.5)
    sat = derivatives(s, 0.0, 0.0, 0.25, True)
    lin = derivatives(s, 0.0, 0.0, 0.25, False)
    lateral_sat = 2.0 * (sat[6] + 0.0)  # v (beta' + r) with r = 0
    assert abs(lateral_sat) <= 0.25 * G + 1e-9
    assert abs(2.0 * lin[6]) > abs(lateral_sat)


def test_input_constraints():
    assert constrain(0.4189, 1.0, 1.0, 0.0) == (0.0, 0.0)  # steering limit reached
    assert constrain(0.0, 1.0, 9.0, 20.0) == (3.2, 9.51)
    assert constrain(0.0, 1.0, -9.0, -20.0) == (-3.2, -9.51)
    accel, sv = pid(1.0, 0.1, 2.0, 0.0)  # braking from 2 to 1 m/s, steer toward 0.1
    assert accel == pytest.approx(10 * 9.51 / 5.0 * -1.0) and sv == 3.2


def beam_distance(px, py, angle, radius):
    """Independent ray-circle intersection (the larger root of |p + t u|^2 = R^2)."""
    ux, uy = math.cos(angle), math.sin(angle)
    b = 2 * (px * ux + py * uy)
    c = px * px + py * py - radius * radius
    return (-b + math.sqrt(b * b - 4 * c)) / 2


def test_scan_ranges_match_analytic_ray_circle_distances():
    px, py, yaw = 0.3, -0.2, 0.7
    ranges = ray_ranges(px, py, yaw, 1.5, 0.0)
    assert ranges.shape == (1081,)
    for i in (0, 100, 540, 777, 1080):
        assert ranges[i] == pytest.approx(beam_distance(px, py, yaw + SCAN_ANGLES[i], 1.5))
    # the front beam of a car at the centre facing +x hits the wall at exactly R
    assert ray_ranges(0.0, 0.0, 0.0, 1.5, 0.0)[540] == pytest.approx(1.5)
    assert SCAN_ANGLES[0] == pytest.approx(-3 * math.pi / 4)


def test_scan_sees_the_inner_wall_first():
    # on a ring track, a beam pointing at the inner wall stops at it
    r = ray_ranges(0.0, -1.5, math.pi / 2, 2.5, 0.5)  # looking at the centre from y = -1.5
    assert r[540] == pytest.approx(1.0)
    # a beam pointing away from the centre sees the outer wall only
    r = ray_ranges(0.0, -1.5, -math.pi / 2, 2.5, 0.5)
    assert r[540] == pytest.approx(1.0)


def test_simulated_scan_reading_and_noise():
    car = SimCar(EnvConfig(lidar_noise=0.01))
    reading = car.start(3)
    x, y, _, _, yaw, _, _ = car.state
    exact = ray_ranges(x + 0.1 * math.cos(yaw), y + 0.1 * math.sin(yaw), yaw,
                       car.cfg.wall_radius, 0.0)
    err = reading.scan - exact
    assert 0.007 < err.std() < 0.013 and abs(err.mean()) < 0.002
    assert SimCar(EnvConfig()).start(3).scan == pytest.approx(reading.scan)  # seeded


def test_wall_contact_stops_the_car_and_it_can_drive_away():
    car = SimCar(quiet(wall_radius=1.5))  # a small arena: the wall is near
    car.start(0)
    poses = []
    for _ in range(100):  # full speed straight at the wall
        car.step(3.0, 0.0)
        poses.append(car.state)
        x, y, _, _, yaw, _, _ = car.state
        assert not footprint_hits_wall(x, y, yaw, 1.5, 0.0)  # never inside the wall
    assert car.info()["contact"] or car.state[3] == 0.0
    stuck = car.state
    for _ in range(10):  # pushing on: it stays where it hit
        car.step(3.0, 0.0)
    assert car.state[0] == pytest.approx(stuck[0]) and car.state[1] == pytest.approx(stuck[1])
    assert car.state[3] == 0.0
    # it hit near the wall, not somewhere short of it
    corner_x = stuck[0] + 0.29 * math.cos(stuck[4])
    assert math.hypot(corner_x, stuck[1] + 0.29 * math.sin(stuck[4])) > 1.5 - 0.16
    for _ in range(50):  # reversing drives it away again
        car.step(-1.0, 0.0)
    assert math.hypot(car.state[0], car.state[1]) < math.hypot(stuck[0], stuck[1]) - 0.2
    steps = np.diff(np.array([p[:2] for p in poses]), axis=0)
    assert np.hypot(steps[:, 0], steps[:, 1]).max() < 3.0 * 0.02 + 1e-6  # nothing teleports


def test_a_car_stopped_by_the_wall_holds_the_kinematic_slip_of_its_steering():
    car = SimCar(quiet(wall_radius=1.5))  # a small arena: the wall is near
    car.start(0)
    for _ in range(200):  # turning at 3 m/s, it circles wider than the arena and hits the wall
        car.step(3.0, 0.2)
        if car.info()["contact"]:
            break
    assert car.info()["contact"]
    _, _, delta, v, _, r, beta = car.state
    assert v == 0.0 and r == 0.0 and abs(delta) > 0.1
    assert beta == pytest.approx(math.atan(math.tan(delta) * P.lr / L), rel=1e-12)


def test_imu_and_wheel_speed_readings():
    car = SimCar(quiet(wall_radius=50.0))
    car.start(0)
    for _ in range(5):
        r0 = car.step(3.0, 0.0)
    r1 = car.step(3.0, 0.0)
    assert r1.speed == pytest.approx(car.state[3])
    assert r1.accel_x == pytest.approx((r1.speed - r0.speed) / 0.02, rel=1e-6)
    assert r1.accel_y == pytest.approx(0.0, abs=1e-9)
    for _ in range(300):
        r = car.step(2.0, 0.3)
    # steady turn: lateral acceleration v * r (centripetal), yaw rate from the state
    assert r.yaw_rate == pytest.approx(car.state[5])
    assert r.accel_y == pytest.approx(r.speed * r.yaw_rate, rel=0.05)
    assert r.steering == pytest.approx(car.state[2])


def test_observation_and_action_delays():
    cmds = [(2.0, 0.1 * (k % 5)) for k in range(30)]
    base, late = SimCar(quiet()), SimCar(quiet(obs_delay=2))
    base.start(0), late.start(0)
    b = [base.step(*c) for c in cmds]
    d = [late.step(*c) for c in cmds]
    for k in range(2, 30):
        assert d[k].speed == b[k - 2].speed and np.array_equal(d[k].scan, b[k - 2].scan)
    base, lag = SimCar(quiet()), SimCar(quiet(action_delay=3))
    base.start(0), lag.start(0)
    b = [base.step(*c) for c in [(0.0, 0.0)] * 3 + cmds[:-3]]  # the delay, by hand
    d = [lag.step(*c) for c in cmds]
    assert [x.speed for x in d] == [x.speed for x in b]
    assert d[5].speed > 0 and d[2].speed == 0.0


def test_pause_brake_stops_the_car_during_a_hold():
    car = SimCar(quiet(wall_radius=50.0, pause_brake=True))
    car.start(0)
    for _ in range(50):
        car.step(3.0, 0.0)
    car.hold()
    assert car.resume().speed == 0.0
    keep = SimCar(quiet(wall_radius=50.0))
    keep.start(0)
    for _ in range(50):
        keep.step(3.0, 0.0)
    keep.hold()
    assert keep.resume().speed > 2.0  # default: the state is kept across the pause
