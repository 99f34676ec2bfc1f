"""MPPI: the paper's model-based controller (Sec. III-C, Eq. 4).

Inside the environment it is the base policy (its action is part of the state and the base of
the residual, Eq. 3) and the reset policy after a collision, at temperature 0.001. Run alone,
``python mppi.py`` is the non-learning baseline at temperature 0.1.

What it gets is what the real car has: the LiDAR scan, the wheel speed and the steering angle.
No localisation: the cost map is built from the current scan in the car's (LiDAR) frame and the
predicted states live in that frame too.

Pieces, top to bottom: the LiDAR geometry, the collision indicator, the compiled loops (numba)
that the cost map, the kinematic bicycle model and the sampler run on, the cost map, the model,
the sampler and update, and the baseline script.

The paper's: the kinematic bicycle model, T = 10 steps of 10 ms, the reward of Eq. (2), the
update of Eq. (4) at temperature 0.001 (base / reset) or 0.1 (baseline). Added, each a field of
MPPIConfig, each kept because switching it off on the calibrated arena measurably hurt (the
README's MPPI section and docs/calibration.md give the figures):
  cost terms   w_clear (near walls), w_stuck (per step in collision), w_terminal at lookahead
  reset mode   reset_dt (longer steps), reset_dt_far (longer still when no plan gets out or
               none ends facing open space), reset_face, reset_hold,
               reset_until_restartable, reset_lateral_accel (friction limit),
               stall_solves / stall_steer (a reset wedged against the wall steers less)
"""

import math
import time
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import NamedTuple

import numba
import numpy as np

# Hokuyo UST-20LX: 1081 steps over 270 deg, front step 540, 0.25 deg per step, min range 20 mm
SCAN_BEAMS = 1081
SCAN_ANGLES = (np.arange(SCAN_BEAMS) - 540) * (2 * math.pi / 1440)
SCAN_COS, SCAN_SIN = np.cos(SCAN_ANGLES), np.sin(SCAN_ANGLES)
LIDAR_MIN_RANGE = 0.02


@dataclass
class MPPIConfig:
    num_samples: int = 1024
    """sampled action sequences per solve"""
    horizon: int = 10
    """T, prediction steps (the paper's 10)"""
    dt: float = 0.01
    """s per prediction step (the paper's 10 ms)"""
    temperature: float = 0.001
    """lambda of Eq. (4): 0.001 for the base / reset policy, 0.1 for the baseline"""
    noise_speed: float = 1.0
    """std of the speed perturbations, m/s"""
    noise_steer: float = 0.2
    """std of the steering perturbations, rad"""
    speed_min: float = -1.0
    """lowest speed command, m/s (reverse, to back out of walls)"""
    speed_max: float = 3.0
    """highest speed command, m/s"""
    steer_max: float = 0.4189
    """steering bound, rad"""
    w_v: float = 1.0
    """speed weight of the reward model (Eq. 2)"""
    w_c: float = 1.0
    """collision weight of the reward model (Eq. 2)"""
    w_clear: float = 1.0
    """weight of the clearance cost near obstacles (beyond Eq. 2, see rollout_reward)"""
    w_stuck: float = 2.0
    """cost per predicted step in collision (beyond Eq. 2): staying in a wall must cost more
    than reversing out of it (|speed_min| * w_v per step)"""
    w_terminal: float = 10.0
    """weight of the terminal cost (beyond Eq. 2): the clearance level where the last
    predicted state would be after another ``lookahead`` seconds straight on at its speed.
    A 0.1 s horizon sees 0.3 m at 3 m/s, less than the braking distance;
    this term lets the planner turn or brake for a wall it would otherwise see too late"""
    lookahead: float = 0.2
    """s of straight travel at the last predicted speed for the terminal cost"""
    reset_dt: float = 0.05
    """s per prediction step in reset mode (in collision now, or within reset_hold solves of
    it): the reset policy must see itself out of the contact, which 10 x 10 ms cannot"""
    reset_dt_far: float = 0.1
    """s per prediction step in reset mode when no plan at reset_dt ever leaves the collision,
    or none ends facing open space (reset_face) (0 = never re-plan).
    From rest beside the wall, reverse speed builds up with a 0.26 s time constant and the
    curved wall follows a car backing along it: within 10 x 50 ms no sample got clear, every
    plan then only paid the in-collision cost, the standing-still warm start won every solve
    and the car parked in the margin for good (the 1000-step resets of the sim-to-real gap
    runs). Only then, not for every reset-mode solve: with the longer step always, plans
    that start in contact pushed on through the wall and stalled resets on the emulated car
    (before the face re-plan, and with a rule since removed that kept such plans in the
    contact: measured no help at commit eba4663). Stopped nose to the wall, clear of it but
    closer than reset_face, no plan of 10 x 50 ms could back far enough to face open space:
    all paid the same terminal cost, the mean command dithered at +-0.2 m/s and the reset
    ran to its cap (4 of 1800 resets after random crashes at 3.0 m, commit 48a4347)"""
    reset_lateral_accel: float = 2.45
    """m/s^2, the most lateral acceleration the reset-mode model allows (mu g on the paper's
    floor, mu = 0.25): yaw rate at most this / |v|. With tyres that saturate, the car cannot
    turn tighter at speed, and a reset policy that plans full-speed turns away from the wall
    slides along it in the margin for good (0 = no limit)"""
    reset_face: float = 0.6
    """m ahead of the final pose that the terminal cost checks in reset mode: the recovery
    ends facing open space instead of reversing blind into the wall behind (0 = off)"""
    reset_hold: int = 10
    """solves that reset mode lasts after the last collision (hysteresis)"""
    reset_until_restartable: bool = True
    """reset mode also while the env's reset-free reset has not reached a restartable state
    (``MPPI.recovering``, set by envs.mdp), not only in and just after a contact: a car
    stopped nose to the wall, clear of it but closer than the restart distance, otherwise
    creeps to and fro in normal mode until the reset's cap"""
    stall_solves: int = 400
    """a reset wedged against the wall: once the car has been at rest (|v| < 0.05 m/s) for this
    many solves of one env reset, the steering samples are limited to +-stall_steer for the
    rest of that reset (0 = never). In contact every plan costs about the same and full lock
    wins, which at 4.0 m swings the rear overhang into the wall for good (5 capped resets of
    1800, docs/calibration.md). A reset shorter than this drives exactly as without the rule"""
    stall_steer: float = 0.21
    """rad, the steering bound of a stalled reset (half lock: 0.10-0.30 rad drives the wedged
    car out, tests/test_sim.py)"""
    collision_margin: float = 0.05
    """m around the footprint that counts as a collision"""
    # the car as the planner models it (F1TENTH geometry and actuator limits)
    wheelbase: float = 0.3302
    lr: float = 0.17145
    length: float = 0.58
    width: float = 0.31
    lidar_x: float = 0.10
    """LiDAR ahead of the centre of gravity, m"""
    a_max: float = 9.51
    sv_max: float = 3.2
    # cost map
    resolution: float = 0.025
    """m per cost-map cell"""
    clearance: float = 0.25
    """m beyond the lethal distance over which the clearance cost falls from 1 to 0"""
    extent: float = 0.9
    """returns within +-extent m of the LiDAR enter the cost map (the planner reaches about
    0.6 m at 3 m/s over 0.1 s, plus the footprint)"""

    def validate(self) -> "MPPIConfig":
        for name in ("num_samples", "horizon"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MPPIConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.stall_solves) < 0:
            raise ValueError(f"MPPIConfig.stall_solves must be >= 0, got {self.stall_solves}")
        for name in ("temperature", "dt", "reset_dt", "resolution", "extent",
                     "steer_max", "speed_max", "stall_steer"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MPPIConfig.{name} must be > 0, got {v}")
        for name in ("noise_speed", "noise_steer", "w_v", "w_c", "w_clear", "w_stuck", "clearance",
                     "reset_face", "reset_lateral_accel", "reset_dt_far",
                     "w_terminal", "lookahead",
                     "collision_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"MPPIConfig.{name} must be >= 0, got {v}")
        if self.speed_min >= self.speed_max:
            raise ValueError(f"MPPIConfig.speed_min ({self.speed_min}) must be below "
                             f"speed_max ({self.speed_max})")
        return self


def scan_points(scan: np.ndarray) -> np.ndarray:
    """(N, 2) obstacle points in the LiDAR frame. NaN, infinite, zero and below-minimum ranges
    are the LiDAR's error codes, i.e. no return: such beams contribute no obstacle."""
    scan = np.asarray(scan, dtype=np.float64)
    if scan.shape != (SCAN_BEAMS,):
        raise ValueError(f"scan must have {SCAN_BEAMS} ranges, got shape {scan.shape}")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(scan) & (scan >= LIDAR_MIN_RANGE)
    r = scan[ok]
    return np.stack((r * SCAN_COS[ok], r * SCAN_SIN[ok]), axis=1)


def footprint_circles(length: float = 0.58, width: float = 0.31, margin: float = 0.05):
    """The car's footprint as a capsule of three circles on its axis: (offsets from the centre
    of gravity, radius). Radius width/2 + margin; the end circles sit width/4 inside the
    bumpers, so the capsule covers the whole rectangle with at least 1.5 cm to spare (1.7 cm
    at the sides between the circles, 3 cm at the corners, 13 cm ahead and behind)."""
    end = length / 2 - width / 4
    return np.array([-end, 0.0, end]), width / 2 + margin


def capsule_returns(scan: np.ndarray, margin: float = 0.05, length: float = 0.58,
                    width: float = 0.31, lidar_x: float = 0.10) -> np.ndarray:
    """x (m, ahead of the centre of gravity) of every scan return inside the footprint
    capsule (see footprint_circles)."""
    scan = np.asarray(scan, dtype=np.float64)
    if scan.shape != (SCAN_BEAMS,):
        raise ValueError(f"scan must have {SCAN_BEAMS} ranges, got shape {scan.shape}")
    offsets, radius = footprint_circles(length, width, margin)
    reach = lidar_x + offsets[-1] + radius  # no return beyond this can touch the capsule
    with np.errstate(invalid="ignore"):
        near = np.flatnonzero((scan < reach) & (scan >= LIDAR_MIN_RANGE))
    r = scan[near]
    px, py = r * SCAN_COS[near] + lidar_x, r * SCAN_SIN[near]
    dx = px[:, None] - offsets[None, :]
    return px[(dx * dx + py[:, None] ** 2 <= radius * radius).any(axis=1)]


def collision_indicator(scan: np.ndarray, margin: float = 0.05, length: float = 0.58,
                        width: float = 0.31, lidar_x: float = 0.10) -> bool:
    """I(d) of Eq. (2): a scan return inside the footprint capsule (see footprint_circles).
    Only the scan is used, so the real car runs the same function; MPPI's cost map tests
    predicted states against the same capsule."""
    return capsule_returns(scan, margin, length, width, lidar_x).size > 0


# ---------------------------------------------------------------------------------------------
# Compiled loops (numba): the cost map's per-cell passes, the sampler's arithmetic, the kinematic
# model's recursions and the reward per sample. In numpy a solve was some 150 small calls whose
# fixed cost, not the arithmetic, set its time (1.2-1.3 ms near a wall against the 1 ms
# target; 0.8 ms now, README Benchmarks). Each loop does exactly the float32 (float64 in the
# cost map) operations the vectorised numpy code did, in its order (numba without fastmath
# contracts no multiply-add), so every plan is bit for bit the numpy planner's, which the
# calibration and the study ran (tests/test_mppi_compiled.py). The FFT, sin, cos and log stay
# numpy's (its SIMD sin is several times faster than a scalar libm call). Compiled when a process
# builds its first planner (about 3 s, _compile_loops) and cached beside the source
# (cache=True), so later processes load them in about 0.4 s.
# ---------------------------------------------------------------------------------------------
_jit = numba.njit(cache=True, nogil=True)
F32 = np.float32


@_jit
def _actuators(cmd, speed, steering, gains, dv_max, dd_max, v, delta):
    """The car's low-level controller per step, into v and delta (T, K): speed follows the
    command with the F1TENTH gains (gains: accelerate, brake, reverse, brake while reversing),
    at most dv_max per step; steering slews toward the command at most dd_max per step."""
    T, _, K = cmd.shape
    for t in range(T):
        for k in range(K):
            v0 = v[t - 1, k] if t > 0 else F32(speed)
            d0 = delta[t - 1, k] if t > 0 else F32(steering)
            e = cmd[t, 0, k] - v0
            if v0 <= 0:
                g = gains[3] if e <= 0 else gains[2]
            else:
                g = gains[1] if e <= 0 else gains[0]
            e = e * g
            e = dv_max if e > dv_max else e
            e = -dv_max if e < -dv_max else e
            v[t, k] = e + v0
            e = cmd[t, 1, k] - d0
            e = dd_max if e > dd_max else e
            e = -dd_max if e < -dd_max else e
            delta[t, k] = e + d0


@_jit
def _yaw(v, tan_delta, dt_over_l, lat_dt, yaw):
    """Yaw after each step, the running sum of v tan(delta) dt / L; with lat_dt > 0 each step's
    change is at most lat_dt / max(|v|, 0.1) (the friction limit of reset mode)."""
    T, K = v.shape
    for t in range(T):
        for k in range(K):
            turn = (v[t, k] * tan_delta[t, k]) * dt_over_l
            if lat_dt > 0:
                a = abs(v[t, k])
                a = F32(0.1) if a < F32(0.1) else a
                limit = lat_dt / a
                turn = limit if turn > limit else turn
                turn = -limit if turn < -limit else turn
            yaw[t, k] = turn if t == 0 else yaw[t - 1, k] + turn


@_jit
def _positions(v, tan_delta, cos_yaw, sin_yaw, lr_over_l, dt, lidar_x, x, y, cos_h, sin_h):
    """The CG after each step in the LiDAR frame. A step moves along the heading: the yaw
    before it plus the slip angle beta, tan(beta) = lr / L tan(delta), by the angle sum."""
    T, K = v.shape
    for t in range(T):
        for k in range(K):
            tb = tan_delta[t, k] * lr_over_l
            cb = np.sqrt(tb * tb + F32(1.0))
            sb = tb / cb
            cb = F32(1.0) / cb
            if t == 0:  # yaw 0 before the first step
                ch, sh = cb, sb
            else:
                ch = cos_yaw[t - 1, k] * cb - sin_yaw[t - 1, k] * sb
                sh = sin_yaw[t - 1, k] * cb + cos_yaw[t - 1, k] * sb
            cos_h[t, k], sin_h[t, k] = ch, sh
            dx, dy = (ch * v[t, k]) * dt, (sh * v[t, k]) * dt
            x[t, k] = dx if t == 0 else x[t - 1, k] + dx
            y[t, k] = dy if t == 0 else y[t - 1, k] + dy
    for t in range(T):  # the sums ran at the CG; the map is in the LiDAR frame
        for k in range(K):
            x[t, k] -= lidar_x


@numba.njit(cache=True, nogil=True, inline="always")
def _footprint_level(level, n, scale, shift, offsets, x, y, cos, sin):
    """Highest cost level under the capsule's circles of one pose (CostMap.footprint)."""
    cx, cy = x * scale + shift, y * scale + shift  # the centre in cell units
    top = F32(n - 0.5)
    best = F32(-np.inf)
    for j in range(offsets.shape[0]):
        gx, gy = offsets[j] * cos + cx, offsets[j] * sin + cy
        gx = min(max(gx, F32(0.0)), top)  # beyond the map: the nearest border cell
        gy = min(max(gy, F32(0.0)), top)
        q = level[int(gx) * n + int(gy)]  # int() floors: every entry is >= 0
        best = q if q > best else best
    return best


@_jit
def _footprints(level, n, scale, shift, offsets, x, y, cos, sin, out):
    for i in range(x.shape[0]):
        out[i] = _footprint_level(level, n, scale, shift, offsets, x[i], y[i], cos[i], sin[i])


@_jit
def _rewards(x, y, v, cos_yaw, sin_yaw, cos_h, sin_h, level, n, scale, shift, offsets,
             w_v, w_c, w_stuck, w_clear, w_terminal, lookahead, face, hit, out):
    """Predicted reward of each sample (see MPPI.rollout_reward), summed in float64 into out;
    hit (T, K) gets the collision state of every step after the crash rule. Returns whether
    every sample's final pose carried on to its reach is blocked (for reset_face)."""
    T, K = v.shape
    blocked = True
    for k in range(K):
        total, clear, crashed = 0.0, False, False
        for t in range(T):
            lv = _footprint_level(level, n, scale, shift, offsets, x[t, k], y[t, k],
                                  cos_yaw[t, k], sin_yaw[t, k])
            h = lv >= 1.0
            if t == 0:
                clear = not h
            else:  # once clear, a new hit is a crash that lasts for the rest of the horizon
                if crashed or (h and clear):
                    crashed = h = True
                clear = clear or not h
            hit[t, k] = h
            if h:  # in collision: -(w_c |v| + w_stuck), at the full clearance level
                r = abs(v[t, k]) * -w_c - w_stuck
                lv = F32(1.0)
            else:
                r = v[t, k] * w_v
            r = r - lv * w_clear
            if t == T - 1:  # the terminal cost, on the footprint carried on straight
                reach = v[t, k] * lookahead
                reach = face if face > 0 and face > reach else reach
                term = _footprint_level(level, n, scale, shift, offsets,
                                        x[t, k] + reach * cos_h[t, k],
                                        y[t, k] + reach * sin_h[t, k],
                                        cos_yaw[t, k], sin_yaw[t, k])
                term = F32(1.0) if h else term
                blocked = blocked and term >= 1.0
                r = r - w_terminal * term
            total += r
        out[k] = total
    return blocked


@_jit
def _occupancy(scan, cos, sin, origin, inv_res, lo, hi, occ, ranges):
    """The cost map's occupancy grid (1 in each cell with a return inside the extent) and each
    beam's range for the unknown-space rule, a beam without a return (see scan_points) 1 km
    long. Returns whether any return lies inside the extent."""
    n = occ.shape[1]
    flat = occ.reshape(-1)
    flat[:] = 0.0
    any_inside = False
    for b in range(scan.shape[0]):
        r = scan[b]
        r = r if np.isfinite(r) and r >= LIDAR_MIN_RANGE else 1e3  # far beyond the map
        ranges[b] = r
        i, j = (r * cos[b] - origin) * inv_res, (r * sin[b] - origin) * inv_res
        if i >= lo and i < hi and j >= lo and j < hi:
            flat[np.int64(i) * n + np.int64(j)] = 1.0
            any_inside = True
    return any_inside


@_jit
def _levels(conv, lethal_half, level):
    """Cost levels from the convolution: the cone sum capped below 1, FFT round-off far from
    any return zeroed, 1 where a return lies within the lethal disk (see CostMap)."""
    for c in range(conv.shape[0]):
        q = F32(min(conv[c], 0.999))
        q = F32(0.0) if q < F32(1e-4) else q
        level[c] = F32(1.0) if conv[c] > lethal_half else q


@_jit
def _unknown(level, ranges, cell_beam, cell_range):
    """Cells behind a return (farther along their beam than what it hit) are lethal."""
    for c in range(level.shape[0]):
        if cell_range[c] > ranges[cell_beam[c]]:
            level[c] = F32(1.0)


@_jit
def _polar(u):
    """Box-Muller's polar coordinates in place: u[0] holds log(1 - u0) and becomes the radius
    sqrt(-2 log(1 - u0)), u[1] becomes the angle 2 pi u1."""
    T, K = u.shape[1], u.shape[2]
    for t in range(T):
        for k in range(K):
            u[0, t, k] = np.sqrt(u[0, t, k] * F32(-2.0))
            u[1, t, k] = u[1, t, k] * F32(2 * math.pi)


@_jit
def _perturb(actions, rad, sigma, mean, low, high):
    """actions (T, 2, K) holds cos and sin of the angles: the samples mean + sigma * radius *
    (cos, sin), sample 0 the mean itself, each clipped to [low, high]."""
    T, _, K = actions.shape
    for t in range(T):
        for i in range(2):
            for k in range(K):
                a = (actions[t, i, k] * rad[t, k]) * sigma[i] if k > 0 else F32(0.0)
                a = a + mean[t, i]
                a = low[i] if a < low[i] else a
                actions[t, i, k] = high[i] if a > high[i] else a


class CostMap:
    """Grid around the LiDAR, built from one scan, holding a cost level in [0, 1] per cell:
    1 where a footprint circle centred on the cell would touch a return (lethal), falling
    linearly to 0 over the next ``clearance`` metres (a cone kernel convolved with the
    occupancy, capped at 1). Cells behind a return (farther along a beam than what the beam
    hit) are unknown and lethal, so a predicted state can never tunnel through a wall; the
    90 degrees behind the car, which the LiDAR cannot see, count as free.

    Both convolutions are one FFT pair: the kernel is the cone plus LETHAL times the disk, so
    a cell reaches LETHAL exactly when a return lies within the disk (the cone sum alone
    stays below the beam count)."""

    LETHAL = 2.0 ** 12  # > SCAN_BEAMS, so no sum of cone values reaches it

    def __init__(self, cfg: MPPIConfig):
        self.cfg = cfg
        self.res = cfg.resolution
        self.r_lethal = footprint_circles(cfg.length, cfg.width, cfg.collision_margin)[1]
        r_out = self.r_lethal + cfg.clearance
        pad = int(math.ceil(r_out / self.res)) + 1  # returns this far inside never wrap around
        self.n = int(math.ceil(2 * cfg.extent / self.res)) + 2 * pad  # padded grid side
        self.pad = pad
        # the kernel centred at cell (0, 0) of the circular FFT grid
        k = np.arange(self.n)
        k = np.where(k > self.n // 2, k - self.n, k) * self.res
        dist = np.hypot(k[:, None], k[None, :])
        cone = np.clip((r_out - dist) / max(cfg.clearance, 1e-9), 0.0, 1.0)
        self.kernel_f = np.fft.rfft2(cone + self.LETHAL * (dist <= self.r_lethal))
        self.origin = -cfg.extent - pad * self.res  # coordinate of the lower edge of cell 0
        self.inv_res = 1.0 / self.res
        self.level = np.zeros(self.n * self.n, dtype=np.float32)
        # polar coordinates of every cell centre, for the unknown-space rule; cells the LiDAR
        # cannot see point at an extra "no return" entry after the last beam
        c = self.origin + (np.arange(self.n) + 0.5) * self.res
        cx, cy = np.meshgrid(c, c, indexing="ij")
        beam = np.rint(np.arctan2(cy, cx) / (2 * math.pi / 1440)).astype(np.int64) + 540
        self.cell_beam = np.where((beam >= 0) & (beam < SCAN_BEAMS), beam,
                                  SCAN_BEAMS).reshape(-1)
        self.cell_range = np.hypot(cx, cy).reshape(-1).astype(np.float32)
        # scratch, reused by every build (see MPPI._scratch)
        self.ranges = np.full(SCAN_BEAMS + 1, np.inf, dtype=np.float32)
        self.occ = np.zeros((self.n, self.n))
        self.half, self.spectrum = np.empty_like(self.kernel_f), np.empty_like(self.kernel_f)
        self.conv = np.empty((self.n, self.n))
        # the footprint capsule in cell units, for footprint()
        offsets = footprint_circles(cfg.length, cfg.width, cfg.collision_margin)[0]
        self.scale = np.float32(self.inv_res)
        self.shift = np.float32(-self.origin * self.inv_res)
        self.offsets = (offsets * self.inv_res).astype(np.float32)
        self.by_shape: dict = {}

    def build(self, scan: np.ndarray) -> "CostMap":
        scan = np.asarray(scan, dtype=np.float64)
        if scan.shape != (SCAN_BEAMS,):
            raise ValueError(f"scan must have {SCAN_BEAMS} ranges, got shape {scan.shape}")
        level = self.level
        if not _occupancy(scan, SCAN_COS, SCAN_SIN, self.origin, self.inv_res, self.pad,
                          self.n - self.pad, self.occ, self.ranges):
            level.fill(0.0)  # nothing within the extent: the convolution is zero (no FFT)
        else:
            # rfft2 and irfftn as their per-axis transforms (what numpy does inside them, so
            # the same numbers), without the wrappers' overhead; out= everywhere: numpy 2.4's
            # irfft2 would allocate a fresh 100 KB array a build
            np.fft.rfft(self.occ, axis=1, out=self.half)
            np.fft.fft(self.half, axis=0, out=self.spectrum)
            self.spectrum *= self.kernel_f
            np.fft.ifft(self.spectrum, axis=0, out=self.half)
            np.fft.irfft(self.half, n=self.n, axis=1, out=self.conv)
            _levels(self.conv.reshape(-1), 0.5 * self.LETHAL, level)
        _unknown(level, self.ranges, self.cell_beam, self.cell_range)
        return self

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Cost level at points in the LiDAR frame (1 = lethal); beyond the map the nearest
        border cell answers (the map is sized so that the planner's reach stays inside)."""
        i = np.clip(np.floor((np.asarray(x) - self.origin) * self.inv_res), 0, self.n - 1)
        j = np.clip(np.floor((np.asarray(y) - self.origin) * self.inv_res), 0, self.n - 1)
        return self.level[i.astype(np.int64) * self.n + j.astype(np.int64)]

    def footprint(self, x: np.ndarray, y: np.ndarray, cos: np.ndarray,
                  sin: np.ndarray) -> np.ndarray:
        """Highest cost level under the footprint capsule (footprint_circles) of car poses
        given as the CG (x, y) in the LiDAR frame and the heading (cos, sin), all of one shape
        S. Returns an (S) float32 array, valid until the next call with that shape. Beyond
        the map the nearest border cell answers, as in lookup()."""
        out = self.by_shape.get(x.shape)
        if out is None:
            out = self.by_shape[x.shape] = np.empty(x.shape, np.float32)
        pose = [np.ascontiguousarray(a, np.float32).reshape(-1) for a in (x, y, cos, sin)]
        _footprints(self.level, self.n, self.scale, self.shift, self.offsets, *pose,
                    out.reshape(-1))
        return out


class Rollout(NamedTuple):
    """Predicted states of MPPI.predict, each (T, K): after each step."""
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    cos_yaw: np.ndarray
    sin_yaw: np.ndarray
    cos_heading: np.ndarray
    """heading of the step: the yaw before it plus the slip angle beta"""
    sin_heading: np.ndarray
    tan_delta: np.ndarray


class MPPI:
    """Sampling-based MPC (Eq. 4) over the kinematic bicycle model. ``solve`` returns the first
    action [speed, steering] of the updated mean sequence and keeps the rest as the warm start.

    Model (state at the centre of gravity, in the LiDAR frame of the current scan):
        beta = atan(lr / L * tan(delta)), x' = v cos(yaw + beta), y' = v sin(yaw + beta),
        yaw' = v tan(delta) / L,
    with the actuators as the car's low-level controller has them: steering slews toward the
    command at sv_max, speed follows the command proportionally, bounded by a_max."""

    def __init__(self, cfg: MPPIConfig | None = None, seed: int | None = None):
        self.cfg = (cfg or MPPIConfig()).validate()
        self.cfg.num_samples, self.cfg.horizon = int(self.cfg.num_samples), int(self.cfg.horizon)
        self.costmap = CostMap(self.cfg)
        self.low = np.array([self.cfg.speed_min, -self.cfg.steer_max])
        self.high = np.array([self.cfg.speed_max, self.cfg.steer_max])
        self.sigma = np.array([self.cfg.noise_speed, self.cfg.noise_steer])
        # the same in float32, for the sampler
        self.low32, self.high32, self.sigma32 = (a.astype(np.float32)
                                                 for a in (self.low, self.high, self.sigma))
        self.by_shape: dict = {}
        self.seed(seed)
        if not MPPI.compiled:  # once per process, before any real-time loop could wait on it
            MPPI.compiled = True
            _compile_loops()

    compiled = False
    """whether this process has compiled (or loaded from the cache) the numba loops"""

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.mean = np.zeros((self.cfg.horizon, 2))
        self.since_collision = self.cfg.reset_hold  # solves since the last collision
        self.recovering = False  # set by the env while its reset-free reset drives
        self.stalled = 0  # solves of that reset with the car at rest

    def snapshot(self) -> dict:
        """What carries from one solve to the next (the warm start, the reset-mode counters and
        the sampler's RNG), as plain values: an exact resume restores it."""
        return {"rng": self.rng.bit_generator.state, "mean": self.mean.tolist(),
                "since_collision": int(self.since_collision), "recovering": bool(self.recovering),
                "stalled": int(self.stalled)}

    def restore(self, state: dict) -> None:
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        self.mean = np.asarray(state["mean"], dtype=np.float64).reshape(self.cfg.horizon, 2)
        self.since_collision, self.recovering = state["since_collision"], state["recovering"]
        self.stalled = state["stalled"]

    def __call__(self, reading) -> np.ndarray:
        """Base-policy interface of envs.mdp: a Reading in, an action out."""
        return self.solve(reading.scan, reading.speed, reading.steering)

    def _scratch(self, T: int, K: int) -> SimpleNamespace:
        """Arrays kept between solves, per (T, K). A solve allocates no large temporaries:
        freshly allocated ones come back from the OS as new pages on every solve, and those
        page faults cost about 0.3 ms per solve (measured with benchmarks/bench_mppi.py)."""
        b = self.by_shape.get((T, K))
        if b is None:
            f32 = np.float32
            b = self.by_shape[(T, K)] = SimpleNamespace(
                uniform=np.empty((2, T, K), f32), actions=np.empty((T, 2, K), f32),
                weighted=np.empty((T, 2, K), f32), hit=np.empty((T, K), bool),
                face_blocked=False,  # set by rollout_reward, read by solve's re-plan check
                **{name: np.empty((T, K), f32) for name in (
                    "v", "delta", "tan", "tmp", "yaw", "cos", "sin", "x", "y", "cos_h",
                    "sin_h")})
        return b

    def predict(self, actions: np.ndarray, speed: float, steering: float, dt: float,
                lateral_accel: float = 0.0):
        """Kinematic bicycle rollout of K action sequences given as (T, 2, K). Returns a
        Rollout of (T, K) arrays: the CG in the LiDAR frame after each step, its yaw and speed,
        and the heading of the step (yaw before the step + slip angle beta) as cos and sin.
        The arrays are the planner's scratch: valid until the next call."""
        c = self.cfg
        T, _, K = actions.shape
        f32, b = np.float32, self._scratch(T, K)
        cmd = np.ascontiguousarray(actions, f32)
        # actuators, step by step: steering slews at sv_max, speed follows the command with
        # the F1TENTH low-level gains (accelerate, brake, reverse, brake while reversing)
        gains = np.array([10 * c.a_max / 20.0, 10 * c.a_max / 5.0,
                          2 * c.a_max / 20.0, 2 * c.a_max / 5.0], dtype=f32) * f32(dt)
        _actuators(cmd, f32(speed), f32(steering), gains, f32(c.a_max * dt), f32(c.sv_max * dt),
                   b.v, b.delta)
        # tan(delta) as sin / cos: numpy's float32 tan costs four times a sin or cos
        tan_d = np.sin(b.delta, out=b.tan)
        tan_d /= np.cos(b.delta, out=b.tmp)
        lat_dt = f32(lateral_accel * dt) if lateral_accel > 0 else f32(0.0)
        _yaw(b.v, tan_d, f32(dt / c.wheelbase), lat_dt, b.yaw)
        cos_y, sin_y = np.cos(b.yaw, out=b.cos), np.sin(b.yaw, out=b.sin)
        _positions(b.v, tan_d, cos_y, sin_y, f32(c.lr / c.wheelbase), f32(dt), f32(c.lidar_x),
                   b.x, b.y, b.cos_h, b.sin_h)
        return Rollout(b.x, b.y, b.yaw, b.v, cos_y, sin_y, b.cos_h, b.sin_h, tan_d)

    def rollout_reward(self, actions: np.ndarray, speed: float, steering: float,
                       dt: float | None = None, reset_mode: bool = False) -> np.ndarray:
        """Predicted cumulative reward of each of the K action sequences, given as (T, 2, K)
        (step, [speed, steering], sample), on the current cost map. Per predicted step, with
        I the footprint capsule touching a lethal cell:
            Eq. (2)                      w_v v (1 - I) - w_c |v| I
            beyond Eq. (2)               - w_stuck I - w_clear * clearance level
        plus the terminal cost (see w_terminal): w_terminal times the level under the final
        footprint carried on straight along the last heading by v lookahead (reset_face m at
        least in reset mode; 1 for a final pose in collision). Straight, not on the model's
        arc: on this floor the car turns far wider than the kinematic model believes, and a
        planner trusting the arc runs into the wall.
        A state in collision earns no speed reward (the wall stops the car) and costs w_stuck,
        and the clearance level rises to 1 over the last ``clearance`` metres before a
        collision: together they make reversing out of a contact the best plan, where Eq. (2)
        alone is flat. A rollout that has been clear and hits again stays in collision (it
        cannot drive through the wall). The scratch's hit array keeps every step's collision
        state (solve's re-plan check reads it)."""
        c = self.cfg
        dt = c.dt if dt is None else dt
        T, _, K = actions.shape
        f32, b = np.float32, self._scratch(T, K)
        roll = self.predict(actions, speed, steering, dt,
                            c.reset_lateral_accel if reset_mode else 0.0)
        face = reset_mode and c.reset_face > 0  # recovering: end the plan facing open space
        cm = self.costmap
        blocked = _rewards(roll.x, roll.y, roll.v, roll.cos_yaw, roll.sin_yaw, roll.cos_heading,
                           roll.sin_heading, cm.level, cm.n, cm.scale, cm.shift, cm.offsets,
                           f32(c.w_v), f32(c.w_c), f32(c.w_stuck), f32(c.w_clear),
                           f32(c.w_terminal), f32(c.lookahead),
                           f32(c.reset_face) if face else f32(0.0), b.hit, reward := np.empty(K))
        b.face_blocked = bool(face and blocked)
        return reward

    def solve(self, scan: np.ndarray, speed: float, steering: float) -> np.ndarray:
        c = self.cfg
        if not (math.isfinite(speed) and math.isfinite(steering)):
            raise ValueError(f"MPPI needs a finite speed and steering, got {speed}, {steering}")
        self.costmap.build(scan)
        # in collision now: the reset policy plans over a longer step to see its way out
        inside = capsule_returns(scan, c.collision_margin, c.length, c.width, c.lidar_x)
        self.since_collision = 0 if inside.size else self.since_collision + 1
        reset_mode = (self.since_collision < c.reset_hold
                      or (self.recovering and c.reset_until_restartable))
        # solves of this reset at rest, in a row or not (a wedged car jiggles and its contact
        # flickers at the margin): past stall_solves the reset steers less until it ends
        self.stalled = (self.stalled + (abs(speed) < 0.05)) if self.recovering else 0
        # Gaussian perturbations by Box-Muller (exact, and 2.5x faster than numpy's normal),
        # laid out (T, 2, K) as the rollout wants them
        K, T, f32 = c.num_samples, c.horizon, np.float32
        b = self._scratch(T, K)
        u = self.rng.random((2, T, K), dtype=f32, out=b.uniform)
        rad = np.subtract(f32(1.0), u[0], out=u[0])  # 1 - u in (0, 1], exact in float32
        np.log(rad, out=rad)  # (log1p is seven times slower in float32)
        _polar(u)  # radius sqrt(-2 log(1 - u0)), angle 2 pi u1
        actions = b.actions
        np.cos(u[1], out=actions[:, 0])
        np.sin(u[1], out=actions[:, 1])
        # scaled by the radius and the noise, about the warm start, clipped to the limits; the
        # previous solution itself (sample 0) is always a candidate
        _perturb(actions, u[0], self.sigma32, self.mean.astype(f32), self.low32, self.high32)
        if c.stall_solves and self.stalled >= c.stall_solves:  # wedged: steer less (stall_steer)
            np.clip(actions[:, 1], -c.stall_steer, c.stall_steer, out=actions[:, 1])
        reward = self.rollout_reward(actions, speed, steering,
                                     c.reset_dt if reset_mode else c.dt, reset_mode)
        # no plan gets out, or none ends facing open space: look further
        if reset_mode and c.reset_dt_far > 0 and (b.hit.all() or b.face_blocked):
            reward = self.rollout_reward(actions, speed, steering, c.reset_dt_far, reset_mode)
        # Eq. (4) solved by importance weighting: w ~ exp(R / lambda)
        # (exponents below -60 clamped: their weights stay ~1e-26, and exp is slow on the
        # way to underflow)
        weight = np.exp(np.maximum((reward - reward.max()) / c.temperature, -60.0))
        weight /= weight.sum()
        mean = np.multiply(actions, weight.astype(f32), out=b.weighted).sum(axis=2)
        first = mean[0].astype(np.float64)
        self.mean = np.concatenate((mean[1:], mean[-1:])).astype(np.float64)  # warm start
        return first


def _compile_loops() -> None:
    """Run every compiled loop once with the argument types of a solve, so that numba compiles
    them (about 3 s on a fresh install) or loads them from its cache (0.1 s) now: a first solve
    inside the real car's 20 ms loop would otherwise stall it for seconds."""
    planner = MPPI(MPPIConfig(num_samples=2), seed=0)
    planner.solve(np.full(SCAN_BEAMS, 0.3), 0.0, 0.0)  # returns within the map: the FFT path
    planner.solve(np.full(SCAN_BEAMS, np.nan), 0.0, 0.0)  # none: the path without it
    pose = np.zeros(2, np.float32)
    planner.costmap.footprint(pose, pose, pose + 1, pose)


# ---------------------------------------------------------------------------------------------
# `python mppi.py`: the non-learning baseline, logged like the learners
# ---------------------------------------------------------------------------------------------
def _baseline_args():
    import tyro

    from envs import EnvConfig, RealCarConfig  # imported here: envs imports this module

    @dataclass
    class BaselineEnvConfig(EnvConfig):
        # the baseline drives the full command itself: it has no residual to scale
        residual_scale: tyro.conf.Suppress[float] = 1.0

    @dataclass
    class Args:
        exp_name: str = "mppi"
        """the name of this experiment"""
        seed: int = 1
        """seed of the experiment"""
        total_episodes: int = 200
        """episodes to run (the paper's budget)"""
        temperature: float = 0.1
        """MPPI temperature of the baseline (the paper's 0.1)"""
        num_samples: int = 1024
        """MPPI samples of the baseline"""
        real: bool = False
        """drive the physical car instead of the simulator"""
        log_ticks: bool = False
        """record every control tick to runs/{run_name}/ticks-NNN.mcap (MCAP, ROS 2 types);
        always on with --real"""
        capture_video: bool = False
        """record every --video-every-th episode of the simulated car (runs/{run_name}/videos)"""
        video_every: int = 25
        """with --capture-video: record episodes 1, 1 + N, 1 + 2N, ..."""
        env: EnvConfig = field(default_factory=BaselineEnvConfig)
        """the environment (the base / reset policy keeps its own temperature)"""
        real_car: RealCarConfig = field(default_factory=RealCarConfig)
        """the real car's devices (with --real)"""

    return Args


def baseline_planner(env_cfg, temperature: float = 0.1, num_samples: int = 1024,
                     seed: int | None = None, **overrides) -> MPPI:
    """The non-learning baseline: the base policy's MPPI at the baseline's temperature (the
    paper's 0.1), with the env's command bounds and collision margin. ``overrides`` are
    MPPIConfig fields (tools/calibrate.py switches additions off with them)."""
    return MPPI(MPPIConfig(temperature=temperature, num_samples=num_samples,
                           speed_min=env_cfg.speed_min, speed_max=env_cfg.speed_max,
                           steer_max=env_cfg.steer_max,
                           collision_margin=env_cfg.collision_margin, **overrides), seed=seed)


def drive_episode(env, policy) -> dict:
    """One episode driven by ``policy(reading) -> command`` (the baseline: an MPPI, which solves
    on the reading) from the env's current reading until the episode ends. Returns its return,
    length, mean speed, whether it ended in a collision and the last step's info."""
    ep_return, ep_len = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(env.unwrapped.reading))
        ep_return += reward
        ep_len += 1
        if terminated or truncated:
            return {"return": ep_return, "length": ep_len,
                    "mean_speed": info["episode_stats"]["mean_speed"],
                    "collision": bool(terminated), "info": info}


def main() -> None:
    import os
    import random
    import sys

    import tyro
    from torch.utils.tensorboard import SummaryWriter

    import envs

    args = tyro.cli(_baseline_args())
    for name in ("total_episodes", "num_samples", "video_every"):  # named as the user typed them
        if getattr(args, name) < 1:
            sys.exit(f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not (math.isfinite(args.temperature) and args.temperature > 0):
        sys.exit(f"error: --temperature must be > 0, got {args.temperature}")
    try:
        planner = baseline_planner(args.env, args.temperature, args.num_samples, args.seed)
        env = envs.make(args.env, residual=False, real=args.real, real_car=args.real_car,
                        render_mode="rgb_array" if args.capture_video else None)
    except (ValueError, envs.RealCarUnavailable) as e:
        sys.exit(f"error: {e}")
    random.seed(args.seed)
    np.random.seed(args.seed)
    run_name = f"{envs.env_id(args.real)}__{args.exp_name}__{args.seed}__{int(time.time())}"
    if args.capture_video:
        env = envs.record_video(env, f"runs/{run_name}/videos", args.video_every)
    if args.log_ticks or args.real:  # every tick of the run
        envs.log_ticks(env, f"runs/{run_name}", script="mppi")
    writer = SummaryWriter(f"runs/{run_name}")
    writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table())
    os.makedirs(f"runs/{run_name}/paths", exist_ok=True)
    global_step, collisions, start, episode, lost = 0, 0, time.time(), 0, None
    reset_driven = 0  # SPS counts episode steps (CleanRL's); driven_SPS adds the reset driving
    ep_seconds, last_print = deque(maxlen=20), start  # the ETA: mean of the last 20 episodes
    try:
        obs, info = env.reset(seed=args.seed)
        for episode in range(1, args.total_episodes + 1):
            ep = drive_episode(env, planner)
            ep_return, ep_len, info = ep["return"], ep["length"], ep["info"]
            global_step += ep_len
            collisions += int(ep["collision"])
            if "episode_path" in info:
                np.save(f"runs/{run_name}/paths/episode_{episode:04d}.npy", info["episode_path"])
            now = time.time()
            sps = global_step / max(now - start, 1e-9)
            writer.add_scalar("charts/episodic_return", ep_return, global_step)
            writer.add_scalar("charts/episodic_length", ep_len, global_step)
            writer.add_scalar("charts/collisions", collisions, global_step)
            drive = env.unwrapped.episode_stats()  # Sec. IV-D: slow, back and forth
            writer.add_scalar("charts/mean_speed", drive["mean_speed"], global_step)
            writer.add_scalar("charts/slow_share", drive["slow_share"], global_step)
            writer.add_scalar("charts/speed_sign_changes", drive["speed_sign_changes"], global_step)
            writer.add_scalar("charts/episode", episode, global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            held = info.get("held")  # the car stopped itself (the episode ended truncated)
            if "interventions" in info:  # the real car: operator takeovers, steps driven by hand
                writer.add_scalar("charts/interventions", info["interventions"], global_step)
                writer.add_scalar("charts/manual_steps", info["manual_steps"], global_step)
            obs, info = env.reset()
            reset_driven += info["reset_steps"]
            writer.add_scalar("charts/reset_steps", info["reset_steps"], global_step)
            now = time.time()  # the reset's driving counts in driven_SPS and in the ETA
            driven_sps = (global_step + reset_driven) / max(now - start, 1e-9)
            writer.add_scalar("charts/driven_SPS", driven_sps, global_step)
            ep_seconds.append(now - last_print)
            last_print = now
            left = (args.total_episodes - episode) * np.mean(ep_seconds)
            print(f"episode {episode}/{args.total_episodes} return {ep_return:.2f} "
                  f"length {ep_len} collisions {collisions} SPS {sps:.0f} "
                  f"driven_SPS {driven_sps:.0f} ETA {left / 60:.1f} min"
                  + (f" (held: {held})" if held else ""), flush=True)
    except KeyboardInterrupt:
        print("interrupted: stopping the car", file=sys.stderr)
    except envs.RealCarUnavailable as e:  # a lost device (the car has braked)
        lost = e
    finally:
        try:
            env.close()
        except envs.RealCarUnavailable as e:
            lost = lost or e
        writer.close()
    if lost is not None:
        sys.exit(f"error: lost the car ({lost}) at episode {episode}: car stopped")
    print(f"done: {episode} episodes, {global_step} steps, {collisions} collisions in "
          f"{(time.time() - start) / 60:.1f} min", flush=True)
    print(envs.output_line(f"runs/{run_name}", videos=args.capture_video), flush=True)


if __name__ == "__main__":
    main()
