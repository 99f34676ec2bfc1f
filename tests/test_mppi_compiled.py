"""mppi.py's compiled rollout (numba loops) against the vectorised numpy formulation it replaced
(commit af7493a, which the calibration and the study ran): the same float32 operations in the
same order, so every predicted state, hit, flag and reward must agree bit for bit, in both
modes, near walls and in contact. Written here as plain numpy, without the planner's scratch."""
import math

import numpy as np
import pytest

import mppi
from mppi import MPPI, MPPIConfig, SCAN_BEAMS

f32 = np.float32


def numpy_predict(p, actions, speed, steering, dt, lateral_accel=0.0):
    c = p.cfg
    T, _, K = actions.shape
    gains = np.array([10 * c.a_max / 20.0, 10 * c.a_max / 5.0,
                      2 * c.a_max / 20.0, 2 * c.a_max / 5.0], dtype=f32) * f32(dt)
    bound = np.array([[c.a_max * dt], [c.sv_max * dt]], dtype=f32)
    state = np.empty((T, 2, K), f32)
    prev = np.empty((2, K), f32)
    prev[0], prev[1] = speed, steering
    for t in range(T):
        s = actions[t] - prev
        s[0] *= gains[((prev[0] <= 0) << 1) | (s[0] <= 0)]
        s = np.maximum(np.minimum(s, bound), -bound) + prev
        state[t] = prev = s
    v, delta = state[:, 0], state[:, 1]
    tan_d = np.sin(delta) / np.cos(delta)
    turn = v * tan_d * f32(dt / c.wheelbase)
    if lateral_accel > 0:
        limit = f32(lateral_accel * dt) / np.maximum(np.abs(v), f32(0.1))
        turn = np.maximum(np.minimum(turn, limit), -limit)
    yaw = turn.copy()
    for t in range(1, T):
        yaw[t] += yaw[t - 1]
    cos_y, sin_y = np.cos(yaw), np.sin(yaw)
    tan_b = tan_d * f32(c.lr / c.wheelbase)
    sq = np.sqrt(tan_b * tan_b + f32(1.0))
    sin_b, cos_b = tan_b / sq, f32(1.0) / sq
    cos_h, sin_h = cos_b.copy(), sin_b.copy()
    cos_h[1:] = cos_y[:-1] * cos_b[1:] - sin_y[:-1] * sin_b[1:]
    sin_h[1:] = sin_y[:-1] * cos_b[1:] + cos_y[:-1] * sin_b[1:]
    x, y = cos_h * v * f32(dt), sin_h * v * f32(dt)
    for t in range(1, T):
        x[t] += x[t - 1]
        y[t] += y[t - 1]
    return dict(x=x - f32(c.lidar_x), y=y, yaw=yaw, v=v, cos_yaw=cos_y, sin_yaw=sin_y,
                cos_heading=cos_h, sin_heading=sin_h, tan_delta=tan_d)


def numpy_footprint(cm, x, y, cos, sin):
    c = x * cm.scale + cm.shift, y * cm.scale + cm.shift
    off = cm.offsets.reshape((-1,) + (1,) * x.ndim)
    g = [np.clip(off * trig + centre, 0, cm.n - 0.5).astype(np.intp)
         for trig, centre in ((cos, c[0]), (sin, c[1]))]
    return cm.level[g[0] * cm.n + g[1]].max(axis=0)


def numpy_rollout_reward(p, actions, speed, steering, dt, reset_mode):
    c = p.cfg
    roll = numpy_predict(p, actions, speed, steering, dt,
                         c.reset_lateral_accel if reset_mode else 0.0)
    x, y, v = roll["x"], roll["y"], roll["v"]
    level = numpy_footprint(p.costmap, x, y, roll["cos_yaw"], roll["sin_yaw"])
    hit = level >= 1.0
    clear = ~hit[0]
    for t in range(1, len(hit)):
        crash = hit[t] & clear
        clear |= ~hit[t]
        hit[t:] |= crash
    level = np.where(hit, f32(1.0), level)
    r = np.where(hit, np.abs(v) * f32(-c.w_c) - f32(c.w_stuck), v * f32(c.w_v))
    r = r - level * f32(c.w_clear)
    reach = v[-1] * f32(c.lookahead)
    face = reset_mode and c.reset_face > 0
    if face:
        reach = np.maximum(reach, f32(c.reset_face))
    term = numpy_footprint(p.costmap, x[-1] + reach * roll["cos_heading"][-1],
                           y[-1] + reach * roll["sin_heading"][-1], roll["cos_yaw"][-1],
                           roll["sin_yaw"][-1])
    term[hit[-1]] = 1.0
    r[-1] -= f32(c.w_terminal) * term
    return r.sum(axis=0, dtype=np.float64), hit, bool(face and (term >= 1.0).all())


def corridor_scan(rng):
    """A scan of two walls at random distances and angles, with a few dropped beams."""
    a = (np.arange(SCAN_BEAMS) - 540) * (2 * math.pi / 1440)
    r = np.full(SCAN_BEAMS, np.inf)
    for side in (1.0, -1.0):
        d, tilt = rng.uniform(0.15, 1.0), rng.uniform(-0.6, 0.6)
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = d / (side * np.sin(a) * np.cos(tilt) + np.cos(a) * np.sin(tilt))
        r = np.where((hit > 0) & (hit < r), hit, r)
    r[rng.random(SCAN_BEAMS) < 0.05] = np.nan
    return np.where(r < 20.0, r, np.nan)


CASES = [(0.01, False), (0.05, True), (0.1, True)]


@pytest.mark.parametrize("dt,reset_mode", CASES)
def test_compiled_rollout_is_the_numpy_formulation_bit_for_bit(dt, reset_mode):
    rng = np.random.default_rng(7)
    p = MPPI(MPPIConfig(num_samples=256), seed=0)
    hits = blocked = 0
    for _ in range(30):
        p.costmap.build(corridor_scan(rng))
        speed, steering = rng.uniform(-1.0, 3.0), rng.uniform(-0.4189, 0.4189)
        act = rng.normal(size=(10, 2, 256)) * [[1.5], [0.3]] + [[1.0], [0.0]]
        act = np.clip(act, p.low[:, None], p.high[:, None]).astype(f32)
        act[:, :, :8] = [[speed], [steering]]  # some plans hold the state exactly
        act[:, 0, 8:16] = 0.0  # some stop, through v <= 0 and back
        lat = p.cfg.reset_lateral_accel if reset_mode else 0.0
        want = numpy_predict(p, act, speed, steering, dt, lat)
        got = p.predict(act, speed, steering, dt, lat)
        for name, value in want.items():
            np.testing.assert_array_equal(getattr(got, name), value, err_msg=name)
        reward, hit, face = numpy_rollout_reward(p, act, speed, steering, dt, reset_mode)
        np.testing.assert_array_equal(p.rollout_reward(act, speed, steering, dt, reset_mode),
                                      reward)
        b = p._scratch(10, 256)
        np.testing.assert_array_equal(b.hit, hit)
        assert b.face_blocked is face
        hits += hit.any()
        blocked += face
    assert hits >= 10  # the walls are close enough that many rollouts hit them


def test_compiled_footprint_is_the_numpy_lookup_bit_for_bit():
    rng = np.random.default_rng(3)
    p = MPPI(MPPIConfig(), seed=0)
    p.costmap.build(corridor_scan(rng))
    x, y = (rng.uniform(-2.0, 2.0, (10, 64)).astype(f32) for _ in range(2))  # beyond the map too
    yaw = rng.uniform(-math.pi, math.pi, (10, 64))
    c, s = np.cos(yaw).astype(f32), np.sin(yaw).astype(f32)
    want = numpy_footprint(p.costmap, x, y, c, s)
    assert 0.0 < want.mean() < 1.0  # free, graded and lethal cells among them
    np.testing.assert_array_equal(p.costmap.footprint(x, y, c, s), want)



def numpy_cost_map(cm, scan):
    """The cost levels of one scan as the numpy build computed them."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(scan) & (scan >= mppi.LIDAR_MIN_RANGE)
    r = np.where(valid, scan, 1e3)
    ranges = np.append(r, np.inf).astype(f32)
    i = (r * mppi.SCAN_COS - cm.origin) * cm.inv_res
    j = (r * mppi.SCAN_SIN - cm.origin) * cm.inv_res
    lo, hi = cm.pad, cm.n - cm.pad
    ok = (i >= lo) & (i < hi) & (j >= lo) & (j < hi)
    if ok.any():
        occ = np.zeros((cm.n, cm.n))
        occ.reshape(-1)[i[ok].astype(np.int64) * cm.n + j[ok].astype(np.int64)] = 1.0
        conv = np.fft.irfftn(np.fft.rfft2(occ) * cm.kernel_f, s=(cm.n, cm.n),
                             axes=(0, 1)).reshape(-1)
        level = np.minimum(conv, 0.999).astype(f32)
        level[level < f32(1e-4)] = 0.0
        level[conv > 0.5 * cm.LETHAL] = 1.0
    else:
        level = np.zeros(cm.n * cm.n, f32)
    level[cm.cell_range > ranges[cm.cell_beam]] = 1.0
    return level


def test_compiled_cost_map_build_is_the_numpy_build_bit_for_bit():
    rng = np.random.default_rng(5)
    p = MPPI(MPPIConfig(), seed=0)
    scans = [corridor_scan(rng) for _ in range(20)]
    scans += [np.full(SCAN_BEAMS, np.nan), np.full(SCAN_BEAMS, 10.0),  # nothing in the map
              np.full(SCAN_BEAMS, 0.01), np.full(SCAN_BEAMS, 0.3)]  # below the minimum; boxed in
    lethal = 0
    for scan in scans:
        want = numpy_cost_map(p.costmap, scan)
        np.testing.assert_array_equal(p.costmap.build(scan).level, want)
        lethal += (want == 1.0).any()
    assert lethal >= 20


def test_compiled_sampler_is_the_numpy_box_muller_bit_for_bit():
    # solve's samples: mean + sigma * sqrt(-2 log(1 - u0)) * (cos, sin)(2 pi u1), sample 0 the
    # mean itself, clipped; the same generator stream as the numpy planner
    T, K = 10, 64
    p = MPPI(MPPIConfig(num_samples=K), seed=3)
    rng = np.random.default_rng(3)
    scan = np.full(SCAN_BEAMS, 5.0)  # open space
    for _ in range(3):
        mean = p.mean.astype(f32)
        p.solve(scan, 1.0, 0.1)
        u = rng.random((2, T, K), dtype=f32)
        rad = np.sqrt(np.log(f32(1.0) - u[0]) * f32(-2.0))
        angle = u[1] * f32(2 * math.pi)
        noise = np.stack((np.cos(angle), np.sin(angle)), axis=1) * rad[:, None]
        noise = noise * p.sigma32[None, :, None]
        noise[:, :, 0] = 0.0
        want = np.minimum(np.maximum(noise + mean[:, :, None], p.low32[None, :, None]),
                          p.high32[None, :, None])
        np.testing.assert_array_equal(p._scratch(T, K).actions, want)


STUDY_COMMIT = "af7493a"  # the last numpy planner: the calibration and the study ran its plans


def test_plans_like_the_numpy_planner_of_the_study_in_lockstep_envs():
    # tools/same_planner.py drives two envs in lockstep, one on this mppi.py and one on the
    # study's: baseline, base and reset policy, plain sim and gap setting, with and without
    # residual; every action, observation and reward must agree
    import os
    import subprocess
    import sys
    root = os.path.join(os.path.dirname(__file__), "..")
    if subprocess.run(["git", "cat-file", "-e", f"{STUDY_COMMIT}^{{commit}}"], cwd=root,
                      capture_output=True).returncode:
        pytest.skip(f"commit {STUDY_COMMIT} is not in this clone's history")
    out = subprocess.run([sys.executable, "tools/same_planner.py", "--against", STUDY_COMMIT,
                          "--steps", "120", "--seeds", "1"], cwd=root, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"identical to {STUDY_COMMIT}: 480 env steps" in out.stdout
