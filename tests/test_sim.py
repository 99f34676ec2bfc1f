"""The simulated car: dynamics against hand-computed values, the scan against analytic
ray-circle distances, wall contact, sensors and the sim-to-real gap settings."""
import cmath
import math
from dataclasses import replace

import numpy as np
import pytest

from envs import EnvConfig
from envs.sim import (P, SCAN_ANGLES, SimCar, constrain, derivatives, footprint_hits_wall,
                      kinematic_slip, pid, ray_ranges, rk4)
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
    assert [x.steering for x in d] == [x.steering for x in b]  # the queue starts with (0, 0)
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


# --- the low-level controller and the input constraints, branch by branch ---------------------

def test_pid_gains_per_regime_and_the_steering_dead_band():
    # moving (v > 0): 10 a_max / v_max speeding up, 10 a_max / -v_min slowing down
    assert pid(3.0, 0.0, 1.0, 0.0)[0] == pytest.approx(10 * 9.51 / 20.0 * 2.0)
    assert pid(0.5, 0.0, 1.0, 0.0)[0] == pytest.approx(10 * 9.51 / 5.0 * -0.5)
    # at rest or reversing (v <= 0): 2 a_max / v_max and 2 a_max / -v_min; a speed error of
    # 0.5 m/s (below 1) is still "speeding up"
    assert pid(0.5, 0.0, 0.0, 0.0)[0] == pytest.approx(2 * 9.51 / 20.0 * 0.5)
    assert pid(-0.5, 0.0, 0.0, 0.0)[0] == pytest.approx(2 * 9.51 / 5.0 * -0.5)
    assert pid(-1.0, 0.0, -2.0, 0.0)[0] == pytest.approx(2 * 9.51 / 20.0 * 1.0)
    assert pid(1.0, 0.0, 1.0, 0.0)[0] == 0.0 and pid(0.0, 0.0, 0.0, 0.0)[0] == 0.0
    # steering: bang-bang at sv_max toward the command, 0 within 1e-4 rad (1e-4 included)
    assert pid(0.0, 1e-4, 0.0, 0.0)[1] == 0.0
    assert pid(0.0, -1e-4, 0.0, 0.0)[1] == 0.0
    assert pid(0.0, 2e-4, 0.0, 0.0)[1] == 3.2 and pid(0.0, -2e-4, 0.0, 0.0)[1] == -3.2
    assert pid(0.0, 0.1, 0.0, 0.3)[1] == -3.2


def test_steering_velocity_constraint_at_the_limits():
    s_min, s_max = -0.4189, 0.4189
    # at a limit, turning further (or not at all) is stopped; turning back is allowed
    assert constrain(s_min, 1.0, -1.0, 0.0)[0] == 0.0
    assert constrain(s_min, 1.0, 0.5, 0.0)[0] == 0.5
    assert constrain(s_min - 0.01, 1.0, 2.0, 0.0)[0] == 2.0
    assert constrain(s_max, 1.0, 1.0, 0.0)[0] == 0.0
    assert constrain(s_max, 1.0, 0.5, 0.0)[0] == 0.0
    assert constrain(s_max, 1.0, -0.5, 0.0)[0] == -0.5
    assert constrain(s_max + 0.01, 1.0, -2.0, 0.0)[0] == -2.0
    # within the limits: clipped to +-sv_max
    assert constrain(0.1, 1.0, 0.7, 0.0)[0] == 0.7
    assert constrain(0.1, 1.0, -7.0, 0.0)[0] == -3.2


def test_acceleration_constraint_around_v_switch_and_the_speed_limits():
    a_max, v_switch = 9.51, 7.319
    # above v_switch the forward limit falls as a_max v_switch / v; at v_switch it is a_max
    assert constrain(0.0, 10.0, 0.0, 20.0)[1] == pytest.approx(a_max * v_switch / 10.0)
    assert constrain(0.0, 14.638, 0.0, 20.0)[1] == pytest.approx(a_max / 2)
    assert constrain(0.0, v_switch, 0.0, 20.0)[1] == pytest.approx(a_max)
    assert constrain(0.0, 10.0, 0.0, -20.0)[1] == -a_max  # braking keeps -a_max
    assert constrain(0.0, 10.0, 0.0, 3.0)[1] == 3.0
    # at v_min nothing more backwards, at v_max nothing more forwards (limits included)
    assert constrain(0.0, -5.0, 0.0, -1.0) == (0.0, 0.0)
    assert constrain(0.0, -5.0, 0.0, 0.5) == (0.0, 0.5)
    assert constrain(0.0, -5.0, 0.0, 2.0) == (0.0, 2.0)
    assert constrain(0.0, 20.0, 0.0, 1.0) == (0.0, 0.0)
    assert constrain(0.0, 20.0, 0.0, 0.5) == (0.0, 0.0)
    assert constrain(0.0, 20.0, 0.0, -1.0) == (0.0, -1.0)
    assert constrain(0.0, -4.9, 0.0, -1.0) == (0.0, -1.0)


# --- the single-track model and its integrator -----------------------------------------------

def test_saturating_tyre_forces_by_hand():
    # s = (x, y, delta, v, yaw, r, beta); accel 2 shifts load to the rear axle
    delta, v, r, beta, mu, accel = 0.1, 2.0, 0.5, 0.05, 0.25, 2.0
    d = derivatives((0.0, 0.0, delta, v, 0.3, r, beta), 0.0, accel, mu, True)
    fzf = 3.74 * (9.81 * 0.17145 - 2.0 * 0.074) / 0.3302
    fzr = 3.74 * (9.81 * 0.15875 + 2.0 * 0.074) / 0.3302
    af = 0.1 - 0.05 - 0.15875 * 0.5 / 2.0
    ar = -0.05 + 0.17145 * 0.5 / 2.0
    fyf = 0.25 * fzf * math.tanh(4.718 * af)
    fyr = 0.25 * fzr * math.tanh(5.4562 * ar)
    assert d[5] == pytest.approx((0.15875 * fyf - 0.17145 * fyr) / 0.04712, rel=1e-12)
    assert d[6] == pytest.approx((fyf + fyr) / (3.74 * 2.0) - 0.5, rel=1e-12)
    assert d[0] == pytest.approx(2.0 * math.cos(0.35)) and d[4] == 0.5


def test_dynamic_branch_from_0_5_m_s_and_the_kinematic_heading_of_the_corrected_model():
    # v = 0.5 exactly is dynamic: yaw' is the yaw-rate state, not v tan(delta) / L
    d = derivatives((0.0, 0.0, 0.2, 0.5, 0.4, 0.7, 0.05), 0.0, 0.0, 0.25, False)
    assert d[4] == 0.7
    assert d[0] == pytest.approx(0.5 * math.cos(0.45))
    assert d[1] == pytest.approx(0.5 * math.sin(0.45))
    # the corrected kinematic branch moves along yaw + beta_k in both coordinates
    beta_k = math.atan(math.tan(0.2) * 0.17145 / 0.3302)
    d = derivatives((0.0, 0.0, 0.2, 0.3, 0.4, 0.7, 0.05), 0.0, 0.0, 0.25, False, corrected=True)
    assert d[1] == pytest.approx(0.3 * math.sin(0.4 + beta_k))


def test_derivatives_apply_the_given_vehicles_limits():
    slow = replace(P, a_max=2.0, sv_max=1.0, sv_min=-1.0)
    d = derivatives((0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), 3.0, 5.0, 0.25, False, p=slow)
    assert d[2] == 1.0 and d[3] == 2.0
    d = derivatives((0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), 3.0, 5.0, 0.25, False)
    assert d[2] == 3.0 and d[3] == 5.0  # the default car's limits


def rk4_by_hand(f, s, dt):
    """The classic Runge-Kutta step of s' = f(s), on numpy arrays."""
    s = np.array(s, dtype=float)
    k1 = np.array(f(s))
    k2 = np.array(f(s + dt / 2 * k1))
    k3 = np.array(f(s + dt / 2 * k2))
    k4 = np.array(f(s + dt * k3))
    return s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.parametrize("case", ["kinematic", "kinematic corrected", "saturating stiff",
                                  "linear stiff corrected"])
def test_rk4_is_the_classic_step_of_the_model_with_every_setting_passed_on(case):
    stiff = replace(P, C_Sf=2.0 * P.C_Sf, C_Sr=0.5 * P.C_Sr)
    s = {"kinematic": (1.0, -2.0, 0.2, 0.3, 0.4, 0.1, 0.02),
         "kinematic corrected": (1.0, -2.0, 0.2, 0.3, 0.4, 0.1, 0.02),
         "saturating stiff": (1.0, -2.0, 0.2, 2.0, 0.4, 0.5, 0.05),
         "linear stiff corrected": (1.0, -2.0, 0.2, 2.0, 0.4, 0.5, 0.05)}[case]
    sv, accel, mu, dt = 1.5, 2.0, 0.25, 0.05
    if case == "kinematic":  # corrected defaults to False
        got = rk4(s, sv, accel, dt, mu, False)
        f = lambda q: derivatives(tuple(q), sv, accel, mu, False, False)  # noqa: E731
    elif case == "kinematic corrected":
        got = rk4(s, sv, accel, dt, mu, False, True)
        f = lambda q: derivatives(tuple(q), sv, accel, mu, False, True)  # noqa: E731
    elif case == "saturating stiff":
        got = rk4(s, sv, accel, dt, mu, True, False, stiff)
        f = lambda q: derivatives(tuple(q), sv, accel, mu, True, False, stiff)  # noqa: E731
    else:
        got = rk4(s, sv, accel, dt, mu, False, True, stiff)
        f = lambda q: derivatives(tuple(q), sv, accel, mu, False, True, stiff)  # noqa: E731
    want = rk4_by_hand(f, s, dt)
    assert np.array(got) == pytest.approx(want, rel=1e-12, abs=1e-15)
    # and the settings matter here: the other choice gives another step
    other = {"kinematic": rk4(s, sv, accel, dt, mu, False, True),
             "kinematic corrected": rk4(s, sv, accel, dt, mu, False, False),
             "saturating stiff": rk4(s, sv, accel, dt, mu, False, False, stiff),
             "linear stiff corrected": rk4(s, sv, accel, dt, mu, False, True)}[case]
    assert np.abs(np.array(other) - want).max() > 1e-6
    if case == "saturating stiff":
        assert np.abs(np.array(rk4(s, sv, accel, dt, mu, True)) - want).max() > 1e-6


# --- the footprint against the walls -----------------------------------------------------------

HL, HW = 0.29, 0.155  # half length and half width of the car
REACH = math.hypot(HL, HW)
CORNERS = [(HL, HW), (HL, -HW), (-HL, HW), (-HL, -HW)]


def centre_for(corner, yaw, target):
    """The car's centre (x, y) that puts its corner (body frame) at the world point target."""
    c = complex(*target) - cmath.exp(1j * yaw) * complex(*corner)
    return c.real, c.imag


def corner_radii(x, y, yaw):
    return [abs(complex(x, y) + cmath.exp(1j * yaw) * complex(*k)) for k in CORNERS]


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("yaw", [0.4, 2.3, -1.9])
def test_each_corner_alone_crossing_the_outer_wall_is_a_contact(k, yaw):
    R = 2.0
    corner = CORNERS[k]
    # the corner's diagonal 0.2 rad off the radial direction, the corner 1 mm beyond the wall
    phi = cmath.phase(cmath.exp(1j * yaw) * complex(*corner)) + 0.2
    x, y = centre_for(corner, yaw, (R + 1e-3) * np.array([math.cos(phi), math.sin(phi)]))
    radii = corner_radii(x, y, yaw)
    assert radii[k] == pytest.approx(R + 1e-3)
    assert sorted(radii)[2] < R - 0.05  # the three other corners well inside
    assert footprint_hits_wall(x, y, yaw, R, 0.0)
    assert footprint_hits_wall(x, y, yaw, R, 0.5)  # an inner wall far away changes nothing
    # 1 mm inside: no contact
    x, y = centre_for(corner, yaw, (R - 1e-3) * np.array([math.cos(phi), math.sin(phi)]))
    assert max(corner_radii(x, y, yaw)) == pytest.approx(R - 1e-3)
    assert not footprint_hits_wall(x, y, yaw, R, 0.0)
    assert not footprint_hits_wall(x, y, yaw, R, 0.5)


@pytest.mark.parametrize("phi", [-1.2, 0.9, 2.8])
@pytest.mark.parametrize("side", ["left", "right", "front", "back"])
def test_a_side_along_the_outer_wall(phi, side):
    # the car with one side parallel to the wall, both of its corners at the same radius
    R = 2.0
    yaw, along, across = {"left": (phi - math.pi / 2, HL, HW),  # driving clockwise
                          "right": (phi + math.pi / 2, HL, HW),
                          "front": (phi, HW, HL), "back": (phi + math.pi, HW, HL)}[side]
    for gap, hit in ((-1e-3, True), (1e-3, False)):
        rho = math.sqrt((R - gap) ** 2 - along ** 2) - across  # centre radius
        x, y = rho * math.cos(phi), rho * math.sin(phi)
        radii = sorted(corner_radii(x, y, yaw))
        assert radii[3] == pytest.approx(R - gap) and radii[2] == pytest.approx(R - gap)
        assert rho + REACH > R  # not decided by the early-out's circle
        assert footprint_hits_wall(x, y, yaw, R, 0.0) is hit


def test_outer_wall_touched_exactly_and_the_early_outs_bound():
    # the front left corner exactly on the wall, at (0.75, 1) on R = 1.25 and (1.5, 2) on
    # R = 2.5 (exact in binary), the other corners inside: |corner| = R is a contact
    for cx, cy, R in ((0.75, 1.0, 1.25), (1.5, 2.0, 2.5)):
        x, y = cx - HL, cy - HW
        assert sorted(corner_radii(x, y, 0.0))[2] < R - 0.2 and math.hypot(x, y) + REACH > R
        assert footprint_hits_wall(x, y, 0.0, R, 0.0)
        assert not footprint_hits_wall(x, y, 0.0, R + 1e-9, 0.0)
    # the diagonal radial, the far corner exactly on the wall: centre radius + reach = R
    # exactly (the early-out's strict bound); a hair more room and no contact
    x, y = 3 * HL, 3 * HW
    R = math.hypot(x, y) + math.hypot(HL, HW)
    assert footprint_hits_wall(x, y, 0.0, R, 0.0)
    assert not footprint_hits_wall(x, y, 0.0, R + 1e-9, 0.0)
    # near the centre of the smallest arena (R = 0.6), no inner wall: never a contact, even
    # with the arena's centre under the car
    assert not footprint_hits_wall(0.28, 0.0, 0.0, 0.6, 0.0)
    assert not footprint_hits_wall(0.0, 0.0, 0.3, 0.6, 0.0)
    assert max(corner_radii(0.28, 0.0, 0.0)) < 0.6 < 0.28 + REACH


@pytest.mark.parametrize("phi", [-2.0, 0.5, 2.2])
@pytest.mark.parametrize("side", ["left", "right", "front", "back"])
def test_a_side_facing_the_inner_wall(phi, side):
    # the car beside the inner wall with one side facing it, the side's middle nearest
    Rin = 0.75
    yaw, gap_to_centre = {"left": (phi + math.pi / 2, HW),  # counter-clockwise: left inside
                          "right": (phi - math.pi / 2, HW),
                          "front": (phi + math.pi, HL), "back": (phi, HL)}[side]
    for gap, hit in ((-1e-3, True), (1e-3, False)):
        rho = Rin + gap_to_centre + gap
        x, y = rho * math.cos(phi), rho * math.sin(phi)
        assert rho - REACH < Rin  # not decided by the early-out's circle
        assert footprint_hits_wall(x, y, yaw, 3.0, Rin) is hit
        assert not footprint_hits_wall(x, y, yaw, 3.0, 0.0)  # no inner wall


@pytest.mark.parametrize("k", range(4))
@pytest.mark.parametrize("yaw", [0.3, -2.4])
def test_a_corner_touching_the_inner_wall(k, yaw):
    Rin = 0.75
    corner = CORNERS[k]
    # the corner 1 mm into / out of the inner wall, the arena centre beyond the corner in a
    # direction 0.3 rad off the corner's diagonal (so the corner is the car's nearest point)
    psi = yaw + cmath.phase(complex(*corner)) + 0.3 + math.pi  # the corner's world direction
    for gap, hit in ((-1e-3, True), (1e-3, False)):
        target = (Rin + gap) * np.array([math.cos(psi), math.sin(psi)])
        x, y = centre_for(corner, yaw, target)
        local = (-complex(x, y)) * cmath.exp(-1j * yaw)  # the arena centre in the car's frame
        assert local.real * corner[0] > HL * HL and local.imag * corner[1] > HW * HW
        assert corner_radii(x, y, yaw)[k] == pytest.approx(Rin + gap)
        assert math.hypot(x, y) - REACH < Rin  # not decided by the early-out's circle
        assert footprint_hits_wall(x, y, yaw, 3.0, Rin) is hit


def test_inner_wall_touched_exactly_and_the_early_outs_bound():
    # the back face exactly on the inner wall (0.5 m), then 1 mm and 0.1 mm away
    assert footprint_hits_wall(0.5 + HL, 0.0, 0.0, 3.0, 0.5)
    assert not footprint_hits_wall(0.501 + HL, 0.0, 0.0, 3.0, 0.5)
    assert footprint_hits_wall(0.0, 0.75 + HW, 0.0, 3.0, 0.75)  # the right side exactly
    # the diagonal radial, the near corner exactly on the wall: centre radius - reach = Rin
    # exactly (the early-out's strict bound)
    x, y = 3 * HL, 3 * HW
    Rin = math.hypot(x, y) - math.hypot(HL, HW)
    assert footprint_hits_wall(x, y, 0.0, 100.0, Rin)
    assert not footprint_hits_wall(x, y, 0.0, 100.0, Rin - 1e-9)
    # an inner wall of 1 m (and above): the car over it is in contact
    assert footprint_hits_wall(1.2, 0.0, 0.0, 3.0, 1.0)
    assert footprint_hits_wall(0.0, 1.2, math.pi / 2, 3.0, 1.0)
    assert not footprint_hits_wall(0.0, 1.2, 0.0, 3.0, 1.0)  # the side 45 mm clear
    assert footprint_hits_wall(0.0, 1.6, 1.0, 3.0, 1.5)
    assert not footprint_hits_wall(0.0, 1.0 + HW + 1e-3, 0.0, 3.0, 1.0)


# --- the scan ---------------------------------------------------------------------------------

def ring_beam_distance(px, py, angle, radius, inner):
    """Independent beam range on a ring track: the outer wall's far root, or the inner wall's
    near root if the beam's line passes within the inner radius ahead of the LiDAR."""
    ux, uy = math.cos(angle), math.sin(angle)
    far = beam_distance(px, py, angle, radius)
    along = -(px * ux + py * uy)  # distance to the foot of the perpendicular from the centre
    off2 = (px * px + py * py) - along * along  # squared distance of the line from the centre
    if inner > 0 and off2 <= inner * inner:
        near = along - math.sqrt(max(inner * inner - off2, 0.0))
        if near > 0:
            return min(far, near)
    return far


@pytest.mark.parametrize("px, py, yaw", [(-1.5, 0.0, 0.0),       # inner wall ahead
                                         (-1.5, 0.0, math.pi),   # behind
                                         (0.3, -1.2, 2.0), (1.0, 1.3, -0.4)])
def test_scan_on_a_ring_track_matches_analytic_distances(px, py, yaw):
    R, Rin = 2.5, 0.5
    ranges = ray_ranges(px, py, yaw, R, Rin)
    want = [ring_beam_distance(px, py, yaw + a, R, Rin) for a in SCAN_ANGLES]
    assert ranges == pytest.approx(np.array(want), rel=1e-9)
    hits_inner = np.array(want) < np.array([beam_distance(px, py, yaw + a, R)
                                            for a in SCAN_ANGLES]) - 1e-9
    assert 0 < hits_inner.sum() < 1081 or yaw == math.pi


def test_scan_edge_cases():
    # a beam grazing the wall from just inside it: the chord, sqrt(R^2 - d^2)
    chord = math.sqrt(1.5 ** 2 - 1.4 ** 2)
    assert ray_ranges(0.0, -1.4, 0.0, 1.5, 0.0)[540] == pytest.approx(chord)
    # no inner wall: a beam through the arena's centre goes on to the far wall
    assert ray_ranges(-1.5, 0.0, 0.0, 2.5, 0.0)[540] == pytest.approx(4.0)
    # a beam tangent to the inner wall stops at the tangent point
    r = ray_ranges(-1.5, 0.5, 0.0, 2.5, 0.5)
    assert r[540] == pytest.approx(1.5)
    assert r[541] == pytest.approx(beam_distance(-1.5, 0.5, SCAN_ANGLES[541], 2.5))  # misses


# --- the car: start, step, readings ------------------------------------------------------------

@pytest.mark.parametrize("R, Rin", [(3.0, 0.0), (3.0, 1.0), (5.0, 2.5)])
def test_start_pose_first_reading_and_info(R, Rin):
    car = SimCar(quiet(wall_radius=R, inner_radius=Rin))
    reading = car.start(0)
    r0 = (R + Rin) / 2  # mid-track, below the centre, heading +x (counter-clockwise)
    assert car.info() == {"pose": (0.0, -r0, 0.0), "contact": False}
    assert car.info()["contact"] is False
    assert car.state == (0.0, -r0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert (reading.speed, reading.steering, reading.yaw_rate) == (0.0, 0.0, 0.0)
    assert reading.accel_x == 0.0 and reading.accel_y == 0.0 and reading.stamp == 0.0
    assert reading.scan == pytest.approx(ray_ranges(0.1, -r0, 0.0, R, Rin))
    for k in range(1, 4):
        reading = car.step(1.0, 0.1)
        assert reading.stamp == pytest.approx(0.02 * k)
        assert car.info()["pose"] == (car.state[0], car.state[1], car.state[4])
    # a fresh start rewinds the clock
    assert car.start(1).stamp == 0.0 and car.step(0.0, 0.0).stamp == pytest.approx(0.02)


def world_velocity(state):
    _, _, _, v, yaw, _, beta = state
    return v * np.array([math.cos(yaw + beta), math.sin(yaw + beta)])


def test_imu_reads_the_change_of_velocity_in_the_body_frame_and_the_scan_turns_with_the_car():
    car = SimCar(quiet(wall_radius=3.0))
    car.start(0)
    for _ in range(25):
        car.step(2.0, 0.3)
    for _ in range(3):
        before = car.state
        reading = car.step(2.5, 0.1)
        after = car.state
        yaw, beta = after[4], after[6]
        assert abs(yaw) > 0.3 and abs(beta) > 0.01 and abs(after[3] - before[3]) > 0.01
        a_world = (world_velocity(after) - world_velocity(before)) / 0.02
        fwd = np.array([math.cos(yaw), math.sin(yaw)])
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        assert reading.accel_x == pytest.approx(a_world @ fwd, rel=1e-9)
        assert reading.accel_y == pytest.approx(a_world @ left, rel=1e-9)
        assert reading.yaw_rate == after[5] and reading.speed == after[3]
        assert reading.steering == after[2]
        # the LiDAR sits 0.1 m ahead of the centre of gravity, its beams turn with the car
        lx, ly = after[0] + 0.1 * math.cos(yaw), after[1] + 0.1 * math.sin(yaw)
        for i in (0, 200, 540, 901, 1080):
            want = beam_distance(lx, ly, yaw + SCAN_ANGLES[i], 3.0)
            assert reading.scan[i] == pytest.approx(want)


def test_sensor_noise_is_drawn_only_where_configured_in_a_fixed_order():
    def run(**noise):
        car = SimCar(EnvConfig(wall_radius=3.0, **noise))
        return [car.start(5)] + [car.step(2.0, 0.2) for _ in range(3)]

    exact = run(lidar_noise=0.0)
    assert exact[0].scan == pytest.approx(ray_ranges(0.1, -1.5, 0.0, 3.0, 0.0))
    # LiDAR noise only: 1081 draws per reading, nothing else
    g = np.random.default_rng(5)
    for e, r in zip(exact, run(lidar_noise=0.01)):
        np.testing.assert_allclose(r.scan, e.scan + g.normal(0.0, 0.01, 1081), rtol=0, atol=1e-12)
        assert (r.yaw_rate, r.accel_x, r.accel_y) == (e.yaw_rate, e.accel_x, e.accel_y)
    # IMU noise only: 3 draws per reading, yaw rate + n0, accelerations + 10 n1, + 10 n2
    g = np.random.default_rng(5)
    for e, r in zip(exact, run(lidar_noise=0.0, imu_noise=0.1)):
        n = g.normal(0.0, 0.1, 3)
        assert r.yaw_rate == pytest.approx(e.yaw_rate + n[0], abs=1e-12)
        assert r.accel_x == pytest.approx(e.accel_x + 10 * n[1], abs=1e-12)
        assert r.accel_y == pytest.approx(e.accel_y + 10 * n[2], abs=1e-12)
        assert np.array_equal(r.scan, e.scan) and r.speed == e.speed
    # both: the scan's draws first
    g = np.random.default_rng(5)
    for e, r in zip(exact, run(lidar_noise=0.01, imu_noise=0.1)):
        np.testing.assert_allclose(r.scan, e.scan + g.normal(0.0, 0.01, 1081), rtol=0, atol=1e-12)
        assert r.yaw_rate == pytest.approx(e.yaw_rate + g.normal(0.0, 0.1, 3)[0], abs=1e-12)


def test_no_return_only_beyond_the_lidars_range():
    exact = SimCar(quiet(wall_radius=3.0)).start(0).scan
    limit = exact[540]  # the range straight ahead
    scan = SimCar(quiet(wall_radius=3.0, lidar_max_range=float(limit))).start(0).scan
    assert scan[540] == limit  # at the range exactly: still a return
    beyond = exact > limit
    assert 0 < beyond.sum() < 1081
    assert np.isnan(scan[beyond]).all() and np.array_equal(scan[~beyond], exact[~beyond])


# --- the car's settings: tyres, cornering stiffness, corrected dynamics ------------------------

def placed(cfg, speed, steering, yaw_rate, servo=None):
    car = SimCar(cfg)
    car.start(0)
    car.place(speed, steering, yaw_rate, pending=(), servo=servo)
    return car


@pytest.mark.parametrize("settings", [{}, {"tyre_model": "saturating"},
                                      {"cornering_stiffness": 2.0},
                                      {"tyre_model": "saturating", "cornering_stiffness": 0.5}])
def test_gym_step_integrates_the_configured_tyres_and_stiffness(settings):
    # steering held at the servo's angle and the speed at the command: zero raw inputs, so one
    # control step is two RK4 steps of the model with (sv, accel) = (0, 0)
    cfg = quiet(wall_radius=1000.0, **settings)
    car = placed(cfg, 3.0, 0.3, 1.0)
    s = car.state
    sat = settings.get("tyre_model") == "saturating"
    k = settings.get("cornering_stiffness", 1.0)
    p = replace(P, C_Sf=k * 4.718, C_Sr=k * 5.4562)
    want = rk4(rk4(s, 0.0, 0.0, 0.01, 0.25, sat, False, p), 0.0, 0.0, 0.01, 0.25, sat, False, p)
    car.step(3.0, 0.3)
    assert car.state == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert car.state[3] == 3.0 and car.state[2] == 0.3
    linear = rk4(rk4(s, 0.0, 0.0, 0.01, 0.25, False), 0.0, 0.0, 0.01, 0.25, False)
    assert (abs(car.state[5] - linear[5]) > 1e-3) is bool(settings)


def test_cornering_stiffness_scales_both_axles_like_friction():
    # linear tyres: F_y = mu (k C) F_z alpha, so stiffness x 2 at mu 0.25 is mu 0.5
    def drive(**kw):
        car = SimCar(quiet(wall_radius=1000.0, **kw))
        car.start(0)
        for _ in range(40):
            car.step(3.0, 0.3)
        return np.array(car.state)

    stiff, grippy, base = drive(cornering_stiffness=2.0), drive(mu=0.5), drive()
    assert stiff == pytest.approx(grippy, rel=1e-9, abs=1e-12)
    assert abs(stiff[4] - base[4]) > 0.05


def corrected_physics(s, servo, speed_cmd, p, sat):
    """One 10 ms step of the 'corrected' dynamics as documented: the low-level controller's
    inputs constrained once with the state, RK4 with the corrected kinematic branch, the angle
    clamped at the servo limit, below 0.5 m/s yaw rate and slip angle reset to the kinematic
    values."""
    accel, sv = pid(speed_cmd, servo, s[3], s[2])
    sv, accel = constrain(s[2], s[3], sv, accel, p)
    new = list(rk4(s, sv, accel, 0.01, 0.25, sat, True, p))
    new[2] = min(max(new[2], -0.4189), 0.4189)
    if new[3] < 0.5:
        new[5] = new[3] * math.tan(new[2]) / 0.3302
        new[6] = math.atan(math.tan(new[2]) * 0.17145 / 0.3302)
    return tuple(new)


@pytest.mark.parametrize("case", ["fast", "kinematic", "slow dynamic", "at the switch",
                                  "overshoot", "saturating"])
def test_corrected_dynamics_step(case):
    # (speed, steering, yaw rate placed; servo; speed command; settings)
    speed, steer, r, servo, cmd, kw = {
        "fast": (10.0, 0.0, 1.0, 0.3, 20.0, {"cornering_stiffness": 2.0}),
        "kinematic": (0.3, 0.2, 0.0, 0.3, 0.3, {}),
        "slow dynamic": (1.0, 0.2, 0.5, 0.3, 1.0, {"cornering_stiffness": 2.0}),
        "at the switch": (0.5, 0.2, 0.0, 0.2, 0.5, {}),
        "overshoot": (2.0, -0.41, 0.0, -0.4189, 2.0, {}),
        "saturating": (2.0, 0.2, 0.5, 0.2, 2.0, {"tyre_model": "saturating"}),
    }[case]
    cfg = quiet(wall_radius=1000.0, dynamics="corrected", **kw)
    car = placed(cfg, speed, steer, r, servo)
    k = kw.get("cornering_stiffness", 1.0)
    p = replace(P, C_Sf=k * 4.718, C_Sr=k * 5.4562)
    sat = kw.get("tyre_model") == "saturating"
    want = car.state
    for _ in range(2):  # both physics steps still steer toward the servo's last command
        want = corrected_physics(want, servo, cmd, p, sat)
    car.step(cmd, 0.0)
    assert car.state == pytest.approx(want, rel=1e-12, abs=1e-15)
    # hand-checked parts
    if case == "fast":  # 3.2 rad/s of steering; acceleration a_max v_switch / v above v_switch
        assert car.state[2] == pytest.approx(0.064)
        v1 = 10.0 + 0.01 * 9.51 * 7.319 / 10.0
        assert car.state[3] == pytest.approx(v1 + 0.01 * 9.51 * 7.319 / v1, rel=1e-12)
    if case == "kinematic":
        _, _, d, v, _, yr, b = car.state
        assert yr == pytest.approx(v * math.tan(d) / 0.3302, rel=1e-12)
        assert b == pytest.approx(math.atan(math.tan(d) * 0.17145 / 0.3302), rel=1e-12)
    if case == "at the switch":  # 0.5 m/s exactly stays dynamic: slip angle and yaw rate kept
        assert car.state[3] == 0.5 and car.state[6] != 0.0
        assert abs(car.state[6] - kinematic_slip(0.2)) > 0.05
    if case == "overshoot":  # the servo stops at its limit
        assert car.state[2] == -0.4189
    if case in ("slow dynamic", "saturating"):
        assert abs(car.state[5] - car.state[3] * math.tan(car.state[2]) / 0.3302) > 1e-3


# --- wall contact: the bisection to the touching pose -----------------------------------------

def test_contact_stops_the_car_at_the_last_free_256th_of_the_step():
    R = 1.5
    car = SimCar(quiet(wall_radius=R))
    car.start(0)
    # heading 1 rad at 3 m/s toward the wall, straight (no steering, no slip, no yaw rate)
    x0, y0 = 1.1673 * math.cos(1.2), 1.1673 * math.sin(1.2)
    car.state = (x0, y0, 0.0, 3.0, 1.0, 0.0, 0.0)
    assert not footprint_hits_wall(x0, y0, 1.0, R, 0.0)
    dx, dy = 0.03 * math.cos(1.0), 0.03 * math.sin(1.0)  # the free step: 3 m/s x 10 ms
    assert footprint_hits_wall(x0 + dx, y0 + dy, 1.0, R, 0.0)
    assert not footprint_hits_wall(x0 + dx, y0 + dy, 0.0, R, 0.0)  # facing +x it would not
    free = [k for k in range(257)
            if not footprint_hits_wall(x0 + k / 256 * dx, y0 + k / 256 * dy, 1.0, R, 0.0)]
    k = max(free)
    assert free == list(range(k + 1)) and k == 129
    car._physics_step(3.0, 0.0)
    assert car.contact and car.info()["contact"]
    assert car.state == pytest.approx((x0 + k / 256 * dx, y0 + k / 256 * dy, 0.0, 0.0, 1.0,
                                       0.0, 0.0), rel=1e-12, abs=1e-12)


def test_contact_with_the_inner_wall():
    car = SimCar(quiet(wall_radius=3.0, inner_radius=1.0))
    car.start(0)  # at (0, -2), heading +x: steer left into the inner wall
    for _ in range(200):
        car.step(2.0, 0.4189)
        x, y, _, _, yaw, _, _ = car.state
        assert not footprint_hits_wall(x, y, yaw, 3.0, 1.0)
        if car.info()["contact"]:
            break
    assert car.info()["contact"] and car.state[3] == 0.0
    assert math.hypot(car.state[0], car.state[1]) < 1.0 + REACH + 0.01  # beside the inner wall


# --- hold, resume, place ----------------------------------------------------------------------

def brake_by_hand(v, steps=500):
    """Straight braking with the pause brake's command 0 m/s: (distance, steps), hand-integrated
    (the controller's acceleration is held over each 10 ms step, so x is exact)."""
    x, n = 0.0, 0
    while abs(v) >= 0.01 and n < steps:
        if v > 0:
            a = max(-10 * 9.51 / 5.0 * v, -9.51)
        else:
            a = 2 * 9.51 / 20.0 * -v
        x += v * 0.01 + 0.5 * a * 0.01 ** 2
        v += a * 0.01
        n += 1
    return x, n


@pytest.mark.parametrize("speed", [3.0, 0.01, 0.0101, -2.0])
def test_pause_brake_brakes_straight_to_a_stop_within_5_s(speed):
    car = placed(quiet(wall_radius=50.0, pause_brake=True, lidar_max_range=100.0), speed, 0.0,
                 0.0)
    x0, y0 = car.state[0], car.state[1]
    car.hold()
    dist, n = brake_by_hand(speed)
    assert car.state == pytest.approx((x0 + dist, y0, 0.0, 0.0, 0.0, 0.0, 0.0), abs=1e-12)
    assert {3.0: 45, 0.01: 1, 0.0101: 1, -2.0: 500}[speed] == n  # -2 m/s: stopped by the 5 s cap
    if speed == -2.0:
        assert brake_by_hand(speed, 600)[1] > 500
    reading = car.resume()
    assert (reading.speed, reading.yaw_rate, reading.accel_x, reading.accel_y) == (0, 0, 0, 0)
    assert reading.stamp == 0.0 and reading.scan == pytest.approx(
        ray_ranges(x0 + dist + 0.1, y0, 0.0, 50.0, 0.0))


def test_pause_brake_holds_the_steering_and_its_slip_angle():
    car = placed(quiet(wall_radius=50.0, pause_brake=True), 2.0, 0.3, 0.8, servo=0.3)
    car.hold()
    _, _, delta, v, yaw, r, beta = car.state
    assert delta == pytest.approx(0.3, abs=1e-9) and v == 0.0 and r == 0.0
    assert beta == kinematic_slip(delta) and yaw > 0.05  # it turned while braking
    reading = car.resume()
    assert reading.yaw_rate == 0.0 and reading.speed == 0.0


def test_after_a_pause_brake_the_readings_move_on_with_their_delay():
    for delay in (0, 2):
        car = SimCar(quiet(wall_radius=50.0, pause_brake=True, obs_delay=delay))
        car.start(0)
        for _ in range(20):
            car.step(2.0, 0.0)
        car.hold()
        held = car.resume()
        got = [car.step(1.0, 0.0) for _ in range(4)]
        for k, reading in enumerate(got):
            if k < delay:
                assert reading is held
            else:
                assert reading.stamp == pytest.approx(0.02 * (21 + k - delay))
        assert got[-1].speed > 0.0


def test_place_sets_the_motion_of_a_reading():
    car = SimCar(quiet(wall_radius=3.0))
    car.start(0)
    for speed, beta in ((0.3, kinematic_slip(0.2)), (0.5, 0.0), (1.0, 0.0), (2.0, 0.0)):
        reading = car.place(speed, 0.2, 0.4)
        assert car.state == (0.0, -1.5, 0.2, speed, 0.0, 0.4, beta)
        assert (reading.speed, reading.steering, reading.yaw_rate) == (speed, 0.2, 0.4)
        assert (reading.accel_x, reading.accel_y, reading.stamp) == (0.0, 0.0, 0.0)
        assert reading.scan == pytest.approx(ray_ranges(0.1, -1.5, 0.0, 3.0, 0.0))
    assert kinematic_slip(0.2) == pytest.approx(math.atan(math.tan(0.2) * 0.17145 / 0.3302))


def test_place_checks_and_replays_the_pending_commands_oldest_first():
    lag = SimCar(quiet(wall_radius=50.0, action_delay=2))
    lag.start(0)
    with pytest.raises(ValueError, match="place: 1 pending commands for an action delay of 2"):
        lag.place(1.0, 0.0, 0.0, pending=[(1.0, 0.1)])
    with pytest.raises(ValueError):
        lag.place(1.0, 0.0, 0.0)
    pending = [(1.5, 0.1), (2.0, -0.2)]
    lag.place(1.0, 0.05, 0.2, pending=pending)
    ref = placed(quiet(wall_radius=50.0), 1.0, 0.05, 0.2)
    later = [(2.5, 0.3), (0.5, 0.0), (1.0, -0.1)]
    for mine, cmd in zip(later, pending + later):
        assert lag.step(*mine).speed == ref.step(*cmd).speed
        assert lag.state == ref.state


def test_place_sets_the_servos_last_command():
    # the steering delay: the two physics steps after place steer toward servo (default: the
    # steering placed), then the new command; 3.2 rad/s = 0.032 rad per 10 ms step
    car = placed(quiet(wall_radius=50.0), 2.0, 0.0, 0.0, servo=0.1)
    car.step(2.0, -0.3)
    assert car.state[2] == pytest.approx(0.064, abs=1e-12)
    car.step(2.0, -0.3)
    assert car.state[2] == pytest.approx(0.0, abs=1e-12)
    car.step(2.0, -0.3)
    assert car.state[2] == pytest.approx(-0.064, abs=1e-12)
    car = placed(quiet(wall_radius=50.0), 2.0, 0.0, 0.0)
    car.step(2.0, -0.3)
    assert car.state[2] == 0.0
    car.step(2.0, -0.3)
    assert car.state[2] == pytest.approx(-0.064, abs=1e-12)


def test_place_refills_the_observation_delay_with_its_reading():
    car = SimCar(quiet(wall_radius=50.0, obs_delay=1))
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    reading = car.place(2.0, 0.1, 0.3, servo=0.1)
    assert car.step(2.0, 0.1) is reading  # one step late: the placed reading
    nxt = car.step(2.0, 0.1)
    assert nxt is not reading and nxt.stamp == pytest.approx(0.12)
    assert car.step(2.0, 0.1).stamp == pytest.approx(0.14)


def _wedged_car():
    """The car of the capped resets at 4.0 m (docs/calibration.md): at rest against the wall
    with both right-hand corners on it (1 mm off), the nose along the wall."""
    cfg = EnvConfig(wall_radius=4.0, tyre_model="saturating")
    x, y, yaw = -3.3271, 1.9056, math.radians(240.25)
    r = math.hypot(x, y)
    x, y = x * (r - 0.001) / r, y * (r - 0.001) / r
    hl, hw = P.length / 2, P.width / 2
    c, s = math.cos(yaw), math.sin(yaw)
    gaps = [4.0 - math.hypot(x + c * dx - s * dy, y + s * dx + c * dy)
            for dx, dy in ((hl, -hw), (-hl, -hw))]  # the right-hand corners
    assert all(0 < g < 0.002 for g in gaps)
    return cfg, (x, y, yaw)


@pytest.mark.parametrize("speed, steer, free", [
    (1.0, 0.15, True), (1.0, 0.25, True),       # forward, moderately left: out
    (1.0, 0.4189, False), (1.0, 0.0, False),    # full lock: the rear swings in; straight: nose in
    (-1.0, 0.0, False), (-1.0, 0.2, False), (-1.0, -0.2, False)])  # reverse: the tail in
def test_a_wedged_car_drives_out_only_forward_at_moderate_steering(speed, steer, free):
    # why the reset policy can run to its cap at 4.0 m: it commands full lock or reverse here
    cfg, (x, y, yaw) = _wedged_car()
    car = SimCar(cfg)
    car.start(1)
    car.state = (x, y, steer, 0.0, yaw, 0.0, 0.0)
    car.steer_buffer.extend([steer, steer])
    for _ in range(50):  # 1 s
        car.step(speed, steer)
    px, py, _ = car.info()["pose"]
    moved = math.hypot(px - x, py - y)
    assert (moved > 0.5 and not car.contact) if free else (moved < 0.05 and car.contact)
