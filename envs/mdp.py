"""The reset-free MDP of the paper (Sec. III-A), written once for any car.

A *car* is anything that returns a sensor ``Reading`` and takes a (speed, steering) command once
per 20 ms control period: ``envs.sim.SimCar`` or ``envs.real.RealCar``. Everything else, the
observation history (Eq. 1), the reward (Eq. 2), the collision indicator, the residual sum and
the base-policy override (Eq. 3), episode ends and the reset-free reset, lives here.

One control step, as ``step(a)`` runs it:
    I_t = indicator(scan_t)                                  (from the previous step)
    applied = a_base_t if I_t else clip(a + w_b * a_base_t)  (Eq. 3)
    reading_{t+1} = car.step(applied)
    I_{t+1} = indicator(scan_{t+1}); a_base_{t+1} = base_policy(reading_{t+1})
    r = w_v v_{t+1} - w_c |v_{t+1}| I_{t+1}                  (Eq. 2, on the state reached)
    terminated = I_{t+1}; truncated = 500 steps reached
A reading marked ``held`` (the real car stopped itself: a paused process, the deadman released,
a takeover) ends the episode as truncated, never as a collision: the action was not applied.
"""
from __future__ import annotations

import time
import warnings
from collections import deque
from typing import Callable, Protocol

import gymnasium as gym
import numpy as np

from hardware.types import Reading  # re-exported: envs.mdp.Reading, envs.Reading
from mppi import SCAN_ANGLES

from .config import EnvConfig


class Car(Protocol):
    def start(self, seed: int | None) -> Reading:
        """Seeded start: the sim places the car at its initial pose; the real car connects."""

    def step(self, speed: float, steering: float) -> Reading:
        """Apply the command for one control period; return the reading at the next tick."""

    def hold(self) -> None:
        """The episode is over: stop and hold while the learner updates."""

    def resume(self) -> Reading:
        """After a hold: a fresh reading."""

    def close(self) -> None: ...

    def info(self) -> dict:
        """Extra per-step information (the sim's pose)."""


class BasePolicy(Protocol):
    def __call__(self, reading: Reading) -> np.ndarray:
        """Base action [speed, steering] for this reading."""

    def seed(self, seed: int | None) -> None: ...


# Normalisation bounds of each per-step entry (value -> (value - lo) / (hi - lo), clipped).
SPEED_BOUNDS = (-3.0, 4.0)       # m/s
YAW_RATE_BOUNDS = (-8.0, 8.0)    # rad/s (3 m/s on a 0.4 m radius)
ACCEL_BOUNDS = (-20.0, 20.0)     # m/s^2 (~2 g; wall impacts saturate)
# episode_stats: "barely moving" is below SLOW_SPEED; a speed command within SIGN_DEADBAND of
# zero has no direction (so a stop is not counted as back and forth)
SLOW_SPEED = 0.3                 # m/s
SIGN_DEADBAND = 0.05             # m/s


def plain(x):
    """A numpy scalar as the Python number it holds (exact); anything else as it is."""
    return x.item() if isinstance(x, np.generic) else x


def reading_state(r: Reading) -> dict:
    """A Reading as plain values (for a checkpoint); reading_from_state inverts it exactly."""
    scan = np.asarray(r.scan)
    return {"speed": plain(r.speed), "steering": plain(r.steering),
            "yaw_rate": plain(r.yaw_rate), "accel_x": plain(r.accel_x),
            "accel_y": plain(r.accel_y), "scan": scan.tolist(), "scan_dtype": str(scan.dtype),
            "stamp": plain(r.stamp), "held": r.held}


def reading_from_state(d: dict) -> Reading:
    return Reading(speed=d["speed"], steering=d["steering"], yaw_rate=d["yaw_rate"],
                   accel_x=d["accel_x"], accel_y=d["accel_y"],
                   scan=np.asarray(d["scan"], dtype=d["scan_dtype"]), stamp=d["stamp"],
                   held=d["held"])


def downsample_indices(num_beams: int, scan_beams: int = 1081) -> np.ndarray:
    """Uniform downsample of the scan: beams linspace(0, 1080, n) rounded down."""
    return np.linspace(0, scan_beams - 1, num_beams).astype(np.int64)


class ResetFreeEnv(gym.Env):
    """Gymnasium env of the reset-free MDP over ``car``. ``residual`` sets w_b = 1 (Eq. 3)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, car: Car, cfg: EnvConfig, base_policy: BasePolicy,
                 indicator: Callable[[np.ndarray], bool], residual: bool = False,
                 render_mode: str | None = None, arena: tuple[float, float] | None = None):
        self.cfg = cfg.validate()
        self.car, self.base_policy, self.indicator = car, base_policy, indicator
        self.residual, self.w_b = residual, 1.0 if residual else 0.0
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode, self.arena = render_mode, arena
        self.cmd_low = np.array([cfg.speed_min, -cfg.steer_max])
        self.cmd_high = np.array([cfg.speed_max, cfg.steer_max])
        if residual:  # the learner outputs corrections around the base action
            half = cfg.residual_scale * (self.cmd_high - self.cmd_low) / 2
            self.action_space = gym.spaces.Box(-half.astype(np.float32), half.astype(np.float32))
        else:
            self.action_space = gym.spaces.Box(self.cmd_low.astype(np.float32),
                                               self.cmd_high.astype(np.float32))
        self.beams = downsample_indices(cfg.num_beams)
        self.front = np.flatnonzero(np.abs(SCAN_ANGLES) <= cfg.restart_free_angle)
        self.step_dim = 5 + cfg.num_beams + 2  # v, omega, a_x, a_y, delta, d (n), a_base (2)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (cfg.history * self.step_dim,),
                                                np.float32)
        lo = [SPEED_BOUNDS[0], YAW_RATE_BOUNDS[0], ACCEL_BOUNDS[0], ACCEL_BOUNDS[0],
              -cfg.steer_max] + [0.0] * cfg.num_beams + list(self.cmd_low)
        hi = [SPEED_BOUNDS[1], YAW_RATE_BOUNDS[1], ACCEL_BOUNDS[1], ACCEL_BOUNDS[1],
              cfg.steer_max] + [cfg.range_max] * cfg.num_beams + list(self.cmd_high)
        self._lo, self._scale = np.array(lo), 1.0 / (np.array(hi) - np.array(lo))
        self._started = False
        self._resetting = False
        self.nonfinite_actions = 0
        self.path: deque = deque(maxlen=250)
        # the one logging hook: an envs.ticklog.TickLog (envs.log_ticks) records every tick
        self.tick_log = None
        self._sent = self._arrived = 0.0

    # --- the pieces of one tick ---
    def _observe(self, reading: Reading) -> None:
        """Push one reading into the history: its features, I(d) and the base action."""
        self.reading = reading
        self.collision = bool(self.indicator(reading.scan))
        if self._resetting and hasattr(self.base_policy, "recovering"):
            # the reset policy plans as one until the state is restartable, not only while in
            # contact: a car stopped nose to the wall, clear of it but too close to restart,
            # otherwise creeps to and fro for good (mppi.MPPI.recovering)
            self.base_policy.recovering = not self.restartable()
        self.base_action = np.clip(np.asarray(self.base_policy(reading), dtype=np.float64),
                                   self.cmd_low, self.cmd_high)
        d = reading.scan[self.beams]
        d = np.where(np.isfinite(d), d, self.cfg.range_max)  # no return: far away
        raw = np.concatenate(([reading.speed, reading.yaw_rate, reading.accel_x,
                               reading.accel_y, reading.steering], d, self.base_action))
        self.history.append(np.clip((raw - self._lo) * self._scale, 0.0, 1.0))
        if self.render_mode is not None:
            pose = self.car.info().get("pose")
            if pose is not None:
                self.path.append(pose[:2])

    def restartable(self) -> bool:
        """No collision and nothing close straight ahead (see EnvConfig.restart_*)."""
        ahead = self.reading.scan[self.front]
        with np.errstate(invalid="ignore"):
            blocked = np.any(ahead < self.cfg.restart_free_distance)  # NaN: no return, free
        return not self.collision and not blocked

    def _obs(self) -> np.ndarray:
        return np.concatenate(self.history).astype(np.float32)

    # --- exact resume: what carries from one step to the next, for a checkpoint ---
    def snapshot(self) -> dict | None:
        """The env's state as plain Python values (a checkpoint loads it with weights_only):
        the car, the base policy, the observation history, the episode's counters and the
        RNGs. None where the car has no state to save (the real car is where it is)."""
        car = getattr(self.car, "snapshot", None)
        if not self._started or car is None:
            return None
        base = getattr(self.base_policy, "snapshot", None)  # a stateless stand-in has none
        return {"car": car(), "base": base() if base else None,
                "history": [h.tolist() for h in self.history],
                "reading": reading_state(self.reading), "collision": bool(self.collision),
                "base_action": self.base_action.tolist(),
                "nonfinite_actions": self.nonfinite_actions,
                "episode_steps": self.episode_steps, "episode_over": self.episode_over,
                "episode_path": [tuple(map(plain, p)) for p in self.episode_path],
                "drive_stats": [plain(x) for x in self._drive_stats],
                "path": [tuple(map(plain, p)) for p in self.path],
                "np_random": self.np_random.bit_generator.state}

    def restore(self, state: dict, continue_episode: bool = False) -> np.ndarray:
        """Continue exactly where ``snapshot`` left off (in place of the seeded ``reset`` that
        would put the car back at its initial pose); returns the observation. A state saved
        part-way through an episode (Ctrl-C) has the car held, as at an episode's end: call
        ``reset()`` next whenever ``episode_steps > 0``, which drives the reset-free reset.
        With ``continue_episode`` such an episode goes on instead, step for step as if never
        saved (PPO's other cars, saved while one car's episode ended)."""
        self.car.restore(state["car"])
        if state["base"] is not None:
            self.base_policy.restore(state["base"])
        self.history = deque((np.asarray(h, dtype=np.float64) for h in state["history"]),
                             maxlen=self.cfg.history)
        self.reading = reading_from_state(state["reading"])
        self.collision = bool(state["collision"])
        self.base_action = np.asarray(state["base_action"], dtype=np.float64)
        self.nonfinite_actions = int(state["nonfinite_actions"])
        self.episode_steps, self.episode_over = int(state["episode_steps"]), state["episode_over"]
        self.episode_path = [tuple(p) for p in state["episode_path"]]
        self._drive_stats = list(state["drive_stats"])
        self.path = deque((tuple(p) for p in state["path"]), maxlen=self.path.maxlen)
        self.np_random.bit_generator.state = state["np_random"]
        self._started, self._resetting = True, False
        if self.tick_log is not None:  # this part's log starts where the saved run stood
            self.tick_log.event("restored", {"episode_steps": self.episode_steps,
                                             "pose": self.car.info().get("pose")})
        if self.episode_steps and not self.episode_over and not continue_episode:
            self.car.hold()  # saved mid-episode: stop as the episode's end would have
            self.episode_over = True
        return self._obs()

    def _drive(self, command: np.ndarray) -> None:
        self._sent = time.monotonic()
        reading = self.car.step(float(command[0]), float(command[1]))
        self._arrived = time.monotonic()
        self._observe(reading)

    def _record(self, phase: str, **tick) -> None:
        """Hand the reading just observed (and what led to it) to the tick log, if any."""
        if self.tick_log is not None:
            self.tick_log.record(phase, self.reading, self.collision, self._sent, self._arrived,
                                 car=self.car, **tick)

    # --- gymnasium API ---
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        reset_steps, timeout = 0, False
        if seed is not None or not self._started:
            # the only time the car is placed by hand: a new run from the initial pose
            if seed is None:
                seed = int(self.np_random.integers(2**31))
            self.base_policy.seed(seed)
            reading = self.car.start(seed)
            self._sent = self._arrived = time.monotonic()
            self.history = deque(maxlen=self.cfg.history)
            for _ in range(self.cfg.history):
                self._observe(reading)
            self._record("start")
            self._started = True
            self.path.clear()
        else:
            # reset-free: the base policy drives until the state is restartable
            self.history.pop()  # replaced by a fresh reading taken after the pause
            self._resetting = True
            reading = self.car.resume()
            self._sent = self._arrived = time.monotonic()
            self._observe(reading)
            self._record("resume")
            if not self.restartable():  # a truncated episode in open space goes straight on
                clear = 0
                while clear < self.cfg.restart_clear_steps:
                    if reset_steps >= self.cfg.max_reset_steps:
                        timeout = True
                        warnings.warn(f"the reset policy did not restore a restartable state "
                                      f"within {self.cfg.max_reset_steps} steps; starting the "
                                      f"episode anyway")
                        break
                    base = self.base_action
                    self._drive(base)
                    self._record("reset", applied=base, base=base)
                    reset_steps += 1
                    if self.reading.held:  # the car stopped itself: wait to drive, go on
                        self._observe(self.car.resume())
                    clear = clear + 1 if self.restartable() else 0
        if self._resetting:
            self._resetting = False
            if hasattr(self.base_policy, "recovering"):
                self.base_policy.recovering = False
        self.episode_steps, self.episode_over = 0, False
        self.episode_path = []
        self._drive_stats = [0.0, 0, 0, 0.0]  # speed sum, slow steps, sign changes, last sign
        if self.tick_log is not None:
            self.tick_log.event("episode_start", {"reset_steps": reset_steps,
                                                  "reset_timeout": timeout, "seed": seed})
        info = {"reset_steps": reset_steps, "reset_timeout": timeout,
                "collision": self.collision, "base_action": self.base_action.copy(),
                "speed": self.reading.speed, **self.car.info()}
        return self._obs(), info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must have 2 entries [speed, steering], got shape "
                             f"{np.shape(action)}")
        base = self.base_action
        override = self.collision
        if not np.all(np.isfinite(a)):
            self.nonfinite_actions += 1  # a learner's NaN/inf never reaches the car
            applied = base
        elif override:  # Eq. (3), I(d_t) = 1: the base policy acts as the reset controller
            applied = base
        else:  # Eq. (3), I(d_t) = 0: a + w_b * a_base, clipped to the command bounds
            applied = np.clip(a + self.w_b * base, self.cmd_low, self.cmd_high)
        self._drive(applied)
        v = self.reading.speed
        # Eq. (2) on the state reached: speed reward minus the collision penalty
        reward = self.cfg.w_v * v - self.cfg.w_c * abs(v) * float(self.collision)
        self.episode_steps += 1
        held = self.reading.held
        terminated = self.collision and not held
        truncated = bool(held) or (not terminated
                                   and self.episode_steps >= self.cfg.max_episode_steps)
        info = {"collision": self.collision, "speed": v, "base_action": base.copy(),
                "applied_action": np.asarray(applied, dtype=np.float64).copy(),
                "override": override, "nonfinite_actions": self.nonfinite_actions,
                "next_base_action": self.base_action.copy(), "held": held, **self.car.info()}
        self._record("learner", applied=applied, base=base, learner=a, override=override,
                     nonfinite=not np.all(np.isfinite(a)), reward=reward, terminated=terminated,
                     truncated=truncated, episode_step=self.episode_steps, info=info)
        if "pose" in info:
            self.episode_path.append(info["pose"])
        self._count_drive(v, float(applied[0]))
        if terminated or truncated:
            self.episode_over = True
            self.car.hold()
            info["episode_stats"] = self.episode_stats()
            if self.episode_path:  # the driven path (x, y, yaw) of the episode, for figures
                info["episode_path"] = np.asarray(self.episode_path, dtype=np.float32)
        return self._obs(), float(reward), terminated, truncated, info

    def _count_drive(self, speed: float, command: float) -> None:
        st = self._drive_stats
        st[0] += speed
        st[1] += abs(speed) < SLOW_SPEED
        sign = float(np.sign(command)) if abs(command) >= SIGN_DEADBAND else 0.0
        if sign:  # a command near zero keeps the previous direction
            st[2] += st[3] != 0.0 and sign != st[3]
            st[3] = sign

    def episode_stats(self) -> dict:
        """The episode's driving so far, for the paper's real-world failure modes (Sec. IV-D:
        SAC "conservative, barely moving or oscillating"): mean measured speed, the share of
        steps below SLOW_SPEED (|v|, m/s) and the sign changes of the applied speed command
        (back and forth; commands within SIGN_DEADBAND of zero carry no sign)."""
        n = max(self.episode_steps, 1)
        return {"mean_speed": self._drive_stats[0] / n, "slow_share": self._drive_stats[1] / n,
                "speed_sign_changes": int(self._drive_stats[2])}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import draw_frame
        return draw_frame(self.arena, self.car.info().get("pose"), self.reading.scan,
                          list(self.path), self.collision)

    def close(self):
        try:
            self.car.close()  # the car stops first
        finally:
            if self.tick_log is not None:
                self.tick_log.close()
