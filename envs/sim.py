"""The simulated car: F1TENTH-Gym's single-track dynamics in a circular walled arena, with a
simulated UST-20LX scan, wheel speed, steering and IMU, behind the same interface as the real
car (``start``/``step``/``hold``/``resume``/``close``/``info``, see ``envs.mdp.Car``).

Everything here is plain Python floats for the dynamics (a 7-state ODE is far cheaper in
``math`` than in numpy) and one vectorised ray-circle intersection for the scan.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from .config import EnvConfig
from .mdp import Reading, reading_from_state, reading_state

CONTROL_DT = 0.02  # s, the paper's control period
PHYSICS_DT = 0.01  # s, F1TENTH-Gym's integration step (two per control period)
G = 9.81

# the UST-20LX's beam geometry is defined once, beside the cost map that reads the scan
from mppi import SCAN_ANGLES, SCAN_BEAMS, SCAN_COS, SCAN_SIN  # noqa: E402,F401


@dataclass(frozen=True)
class VehicleParams:
    """F1TENTH-Gym defaults (mu is taken from EnvConfig)."""
    C_Sf: float = 4.718
    C_Sr: float = 5.4562
    lf: float = 0.15875
    lr: float = 0.17145
    h: float = 0.074
    m: float = 3.74
    I: float = 0.04712
    s_min: float = -0.4189
    s_max: float = 0.4189
    sv_min: float = -3.2
    sv_max: float = 3.2
    v_switch: float = 7.319
    a_max: float = 9.51
    v_min: float = -5.0
    v_max: float = 20.0
    width: float = 0.31
    length: float = 0.58
    lidar_x: float = 0.10  # LiDAR ahead of the centre of gravity, m (body centred on the CG)


P = VehicleParams()


def pid(speed_cmd: float, steer_cmd: float, v: float, delta: float, p: VehicleParams = P):
    """F1TENTH-Gym's low-level controller: commanded speed/steering -> (accel, steering vel).
    Steering is bang-bang at sv_max; speed is proportional with different gains per regime."""
    diff = steer_cmd - delta
    sv = math.copysign(p.sv_max, diff) if abs(diff) > 1e-4 else 0.0
    dv = speed_cmd - v
    if v > 0.0:
        kp = 10.0 * p.a_max / p.v_max if dv > 0 else 10.0 * p.a_max / (-p.v_min)
    else:
        kp = 2.0 * p.a_max / p.v_max if dv > 0 else 2.0 * p.a_max / (-p.v_min)
    return kp * dv, sv


def constrain(delta: float, v: float, sv: float, accel: float, p: VehicleParams = P):
    """F1TENTH-Gym's input constraints (steering and acceleration limits)."""
    if (delta <= p.s_min and sv <= 0) or (delta >= p.s_max and sv >= 0):
        sv = 0.0
    else:
        sv = min(max(sv, p.sv_min), p.sv_max)
    pos_limit = p.a_max * p.v_switch / v if v > p.v_switch else p.a_max
    if (v <= p.v_min and accel <= 0) or (v >= p.v_max and accel >= 0):
        accel = 0.0
    else:
        accel = min(max(accel, -p.a_max), pos_limit)
    return sv, accel


def derivatives(s, sv: float, accel: float, mu: float, saturating: bool,
                corrected: bool = False, p: VehicleParams = P):
    """Single-track model, state s = (x, y, delta, v, yaw, yaw_rate, beta). As F1TENTH-Gym's
    dynamics function, it applies the input constraints with this state first (``corrected``:
    the caller has constrained the inputs once per step). Linear tyres
    F_y = mu * C * F_z * alpha (F1TENTH-Gym, algebraically the same as its closed form) or
    saturating F_y = mu * F_z * tanh(C * alpha). Kinematic whenever
    v < 0.5 (signed switch, as the gym's gymnasium branch: reversing stays kinematic, where the
    dynamic form is unstable). The kinematic branch is the gym's centre-of-gravity model, whose
    yaw rate and slip angle states are integrated (yaw' = v cos(beta_k) tan(delta) / L with
    beta_k = atan(lr tan(delta) / L), beta' = d beta_k / dt, yaw rate' from the state's beta);
    ``corrected``: yaw' = v tan(delta) / L, beta' = 0 (the caller resets yaw rate and beta)."""
    x, y, delta, v, yaw, r, beta = s
    if not corrected:
        sv, accel = constrain(delta, v, sv, accel, p)
    lwb = p.lf + p.lr
    if v < 0.5:
        tan_d = math.tan(delta)
        k = tan_d * p.lr / lwb
        beta_k = math.atan(k)
        cd2 = math.cos(delta) ** 2
        if corrected:
            return (v * math.cos(yaw + beta_k), v * math.sin(yaw + beta_k), sv, accel,
                    v * tan_d / lwb, accel * tan_d / lwb + v * sv / (lwb * cd2), 0.0)
        beta_dot = p.lr * sv / (lwb * cd2 * (1.0 + k * k))
        cb, sb = math.cos(beta), math.sin(beta)
        return (v * math.cos(yaw + beta_k), v * math.sin(yaw + beta_k), sv, accel,
                v * math.cos(beta_k) * tan_d / lwb,
                (accel * cb * tan_d - v * sb * tan_d * beta_dot + v * cb * sv / cd2) / lwb,
                beta_dot)
    fzf = p.m * (G * p.lr - accel * p.h) / lwb  # normal loads with load transfer
    fzr = p.m * (G * p.lf + accel * p.h) / lwb
    af = delta - beta - p.lf * r / v  # slip angles
    ar = -beta + p.lr * r / v
    if saturating:
        fyf = mu * fzf * math.tanh(p.C_Sf * af)
        fyr = mu * fzr * math.tanh(p.C_Sr * ar)
    else:
        fyf = mu * p.C_Sf * fzf * af
        fyr = mu * p.C_Sr * fzr * ar
    return (v * math.cos(yaw + beta), v * math.sin(yaw + beta), sv, accel, r,
            (p.lf * fyf - p.lr * fyr) / p.I, (fyf + fyr) / (p.m * v) - r)


def kinematic_slip(delta: float, p: VehicleParams = P) -> float:
    """The kinematic model's slip angle at the centre of gravity, atan(lr / L tan(delta))."""
    return math.atan(math.tan(delta) * p.lr / (p.lf + p.lr))


def rk4(s, sv, accel, dt, mu, saturating, corrected=False, p: VehicleParams = P):
    """One classic Runge-Kutta step with the inputs held (written out: this is the hot path).
    As in F1TENTH-Gym, sv and accel are the low-level controller's raw outputs and every stage
    constrains them with its own state, so delta may pass the steering limit within a step
    (``corrected``: constrained once by the caller, and the corrected kinematic branch)."""
    f = derivatives
    h = 0.5 * dt
    x0, x1, x2, x3, x4, x5, x6 = s
    a = f(s, sv, accel, mu, saturating, corrected, p)
    b = f((x0 + h * a[0], x1 + h * a[1], x2 + h * a[2], x3 + h * a[3], x4 + h * a[4],
           x5 + h * a[5], x6 + h * a[6]), sv, accel, mu, saturating, corrected, p)
    c = f((x0 + h * b[0], x1 + h * b[1], x2 + h * b[2], x3 + h * b[3], x4 + h * b[4],
           x5 + h * b[5], x6 + h * b[6]), sv, accel, mu, saturating, corrected, p)
    d = f((x0 + dt * c[0], x1 + dt * c[1], x2 + dt * c[2], x3 + dt * c[3], x4 + dt * c[4],
           x5 + dt * c[5], x6 + dt * c[6]), sv, accel, mu, saturating, corrected, p)
    w = dt / 6.0
    return (x0 + w * (a[0] + 2 * b[0] + 2 * c[0] + d[0]), x1 + w * (a[1] + 2 * b[1] + 2 * c[1] + d[1]),
            x2 + w * (a[2] + 2 * b[2] + 2 * c[2] + d[2]), x3 + w * (a[3] + 2 * b[3] + 2 * c[3] + d[3]),
            x4 + w * (a[4] + 2 * b[4] + 2 * c[4] + d[4]), x5 + w * (a[5] + 2 * b[5] + 2 * c[5] + d[5]),
            x6 + w * (a[6] + 2 * b[6] + 2 * c[6] + d[6]))


def footprint_hits_wall(x: float, y: float, yaw: float, wall_radius: float,
                        inner_radius: float, p: VehicleParams = P) -> bool:
    """True if the car's rectangle (centred on the CG) touches the outer or the inner wall."""
    hl, hw = p.length / 2, p.width / 2
    rc = math.hypot(x, y)
    reach = math.hypot(hl, hw)
    if rc + reach < wall_radius and (inner_radius <= 0 or rc - reach > inner_radius):
        return False  # the whole car is within a circle that touches neither wall
    c, s_ = math.cos(yaw), math.sin(yaw)
    r2 = wall_radius * wall_radius
    for dx, dy in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)):
        cx, cy = x + c * dx - s_ * dy, y + s_ * dx + c * dy
        if cx * cx + cy * cy >= r2:  # a rectangle lies inside a disk iff its corners do
            return True
    if inner_radius > 0:
        # closest point of the rectangle to the arena centre, in the car frame
        lx, ly = -(c * x + s_ * y), -(-s_ * x + c * y)
        qx, qy = min(max(lx, -hl), hl), min(max(ly, -hw), hw)
        if (lx - qx) ** 2 + (ly - qy) ** 2 <= inner_radius * inner_radius:
            return True
    return False


def ray_ranges(px: float, py: float, yaw: float, wall_radius: float,
               inner_radius: float) -> np.ndarray:
    """Exact distance from (px, py) along each beam to the first wall (ray-circle)."""
    cth, sth = SCAN_COS, SCAN_SIN
    cy, sy = math.cos(yaw), math.sin(yaw)
    ux, uy = cy * cth - sy * sth, sy * cth + cy * sth
    b = px * ux + py * uy
    c_out = px * px + py * py - wall_radius * wall_radius  # < 0: inside the wall
    ranges = -b + np.sqrt(np.maximum(b * b - c_out, 0.0))
    if inner_radius > 0:
        disc = b * b - (px * px + py * py - inner_radius * inner_radius)
        hit = disc >= 0
        t_in = -b - np.sqrt(np.where(hit, disc, 0.0))
        hit &= t_in > 0
        ranges = np.where(hit, np.minimum(ranges, t_in), ranges)
    return ranges


class SimCar:
    """The simulated car. Nothing ever teleports it except ``start`` (a seeded reset)."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg.validate()
        self.saturating = cfg.tyre_model == "saturating"
        self.corrected = cfg.dynamics == "corrected"
        k = cfg.cornering_stiffness
        self.p = P if k == 1.0 else replace(P, C_Sf=k * P.C_Sf, C_Sr=k * P.C_Sr)
        self.rng = np.random.default_rng()
        self.state = (0.0,) * 7
        self.t = 0.0

    # --- the Car interface ---
    def start(self, seed: int | None) -> Reading:
        """Place the car at the initial pose (mid-track, heading counter-clockwise) and reseed."""
        self.rng = np.random.default_rng(seed)
        r0 = 0.5 * (self.cfg.wall_radius + self.cfg.inner_radius)
        self.state = (0.0, -r0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.t = 0.0
        self.contact = False
        self.steer_buffer = deque([0.0, 0.0], maxlen=2)  # F1TENTH-Gym's 2-step steering delay
        self.cmd_queue = deque([(0.0, 0.0)] * self.cfg.action_delay)
        self._prev_vel = (0.0, 0.0)
        reading = self._sense(0.0, 0.0)
        self.readings = deque([reading] * (self.cfg.obs_delay + 1), maxlen=self.cfg.obs_delay + 1)
        return self.readings[0]

    def step(self, speed: float, steering: float) -> Reading:
        """Apply a command for one 20 ms control period and return the next reading."""
        self.cmd_queue.append((float(speed), float(steering)))
        speed, steering = self.cmd_queue.popleft()
        vel0 = self._world_velocity()
        for _ in range(round(CONTROL_DT / PHYSICS_DT)):
            self._physics_step(speed, steering)
        vel1 = self._world_velocity()
        # IMU acceleration: change of the CG velocity over the period, in the body frame
        ax_w, ay_w = (vel1[0] - vel0[0]) / CONTROL_DT, (vel1[1] - vel0[1]) / CONTROL_DT
        yaw = self.state[4]
        ax = math.cos(yaw) * ax_w + math.sin(yaw) * ay_w
        ay = -math.sin(yaw) * ax_w + math.cos(yaw) * ay_w
        self.t += CONTROL_DT
        self.readings.append(self._sense(ax, ay))
        return self.readings[0]

    def hold(self) -> None:
        """Episode over, the learner updates: the state is kept as it is, or with
        ``pause_brake`` the car brakes to a stop like the real car (at most 5 s)."""
        if not self.cfg.pause_brake:
            return
        for _ in range(int(5.0 / PHYSICS_DT)):
            if abs(self.state[3]) < 0.01:
                break
            self._physics_step(0.0, self.state[2])
        x, y, delta, v, yaw, r, beta = self.state
        self.state = (x, y, delta, 0.0, yaw, 0.0, kinematic_slip(delta))

    def resume(self) -> Reading:
        """A fresh reading after a pause (no time passes in the sim)."""
        if self.cfg.pause_brake:
            reading = self._sense(0.0, 0.0)
            self.readings = deque([reading] * len(self.readings), maxlen=self.readings.maxlen)
        return self.readings[0]

    def close(self) -> None:
        pass

    def snapshot(self) -> dict:
        """Everything that carries over from one control period to the next, as plain values
        (for an exact resume: envs.mdp.ResetFreeEnv.snapshot)."""
        return {"state": [float(v) for v in self.state], "t": self.t,
                "contact": bool(self.contact), "steer_buffer": list(self.steer_buffer),
                "cmd_queue": [tuple(c) for c in self.cmd_queue],
                "prev_vel": tuple(self._prev_vel),
                "readings": [reading_state(r) for r in self.readings],
                "rng": self.rng.bit_generator.state}

    def restore(self, state: dict) -> None:
        self.state = tuple(state["state"])
        self.t, self.contact = state["t"], state["contact"]
        self.steer_buffer = deque(state["steer_buffer"], maxlen=2)
        self.cmd_queue = deque(tuple(c) for c in state["cmd_queue"])
        self._prev_vel = tuple(state["prev_vel"])
        self.readings = deque((reading_from_state(r) for r in state["readings"]),
                              maxlen=self.cfg.obs_delay + 1)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]

    def place(self, speed: float, steering: float, yaw_rate: float, pending=(),
              servo: float | None = None) -> Reading:
        """Replay (tools/replay_fit.py): after ``start``, set the motion of a recorded reading
        (the slip angle of the kinematic regime below 0.5 m/s, else 0: a reading has none).
        ``pending``: the commands, oldest first, still in
        the action-delay queue (action_delay of them); ``servo``: the steering command the
        servo last got (default ``steering``)."""
        if len(pending) != self.cfg.action_delay:
            raise ValueError(f"place: {len(pending)} pending commands for an action delay of "
                             f"{self.cfg.action_delay}")
        x, y, _, _, yaw, _, _ = self.state
        beta = kinematic_slip(steering) if speed < 0.5 else 0.0
        self.state = (x, y, float(steering), float(speed), yaw, float(yaw_rate), beta)
        self.steer_buffer = deque([float(steering if servo is None else servo)] * 2, maxlen=2)
        self.cmd_queue = deque((float(v), float(d)) for v, d in pending)
        reading = self._sense(0.0, 0.0)
        self.readings = deque([reading] * self.readings.maxlen, maxlen=self.readings.maxlen)
        return reading

    def info(self) -> dict:
        x, y, _, _, yaw, _, _ = self.state
        return {"pose": (x, y, yaw), "contact": self.contact}

    # --- internals ---
    def _world_velocity(self):
        _, _, _, v, yaw, _, beta = self.state
        return v * math.cos(yaw + beta), v * math.sin(yaw + beta)

    def _physics_step(self, speed: float, steering: float) -> None:
        s = self.state
        steering = min(max(steering, P.s_min), P.s_max)
        delayed = self.steer_buffer[0]
        self.steer_buffer.append(steering)
        accel, sv = pid(speed, delayed, s[3], s[2])
        if not self.corrected:  # F1TENTH-Gym: constrained inside the dynamics, never clamped
            new = rk4(s, sv, accel, PHYSICS_DT, self.cfg.mu, self.saturating, False,
                      self.p)
        else:
            sv, accel = constrain(s[2], s[3], sv, accel, self.p)
            new = rk4(s, sv, accel, PHYSICS_DT, self.cfg.mu, self.saturating, True, self.p)
            if not P.s_min <= new[2] <= P.s_max:  # the servo stops at its limit
                new = new[:2] + (min(max(new[2], P.s_min), P.s_max),) + new[3:]
            if new[3] < 0.5:  # kinematic regime: keep beta and yaw rate consistent with it
                new = new[:5] + (new[3] * math.tan(new[2]) / (P.lf + P.lr), kinematic_slip(new[2]))
        R, Rin = self.cfg.wall_radius, self.cfg.inner_radius
        self.contact = footprint_hits_wall(new[0], new[1], new[4], R, Rin)
        if self.contact:
            # bumper contact: move only as far as the wall allows (bisection), then stop dead
            lo, hi = 0.0, 1.0
            for _ in range(8):
                mid = 0.5 * (lo + hi)
                pose = [a + mid * (b - a) for a, b in zip(s[:5], new[:5])]
                if footprint_hits_wall(pose[0], pose[1], pose[4], R, Rin):
                    hi = mid
                else:
                    lo = mid
            x, y, _, _, yaw = [a + lo * (b - a) for a, b in zip(s[:5], new[:5])]
            # at rest in the kinematic model's own state: with the slip angle left at 0 the
            # gym's integrated beta would lag atan(lr/L tan(delta)) by its value at the contact
            # and the car would leave the kinematic regime with a slip angle it never had
            new = (x, y, new[2], 0.0, yaw, 0.0, kinematic_slip(new[2]))
        self.state = new

    def _sense(self, ax: float, ay: float) -> Reading:
        x, y, delta, v, yaw, r, _ = self.state
        cfg = self.cfg
        lx, ly = x + P.lidar_x * math.cos(yaw), y + P.lidar_x * math.sin(yaw)
        ranges = ray_ranges(lx, ly, yaw, cfg.wall_radius, cfg.inner_radius)
        if cfg.lidar_noise > 0:
            ranges = ranges + self.rng.normal(0.0, cfg.lidar_noise, SCAN_BEAMS)
        ranges[ranges > cfg.lidar_max_range] = np.nan  # no return
        if cfg.imu_noise > 0:
            n = self.rng.normal(0.0, cfg.imu_noise, 3)
            r, ax, ay = r + n[0], ax + 10 * n[1], ay + 10 * n[2]
        return Reading(speed=v, steering=delta, yaw_rate=r, accel_x=ax, accel_y=ay,
                       scan=ranges, stamp=self.t)
