"""Settings of the reset-free racing environment, as one dataclass that tyro nests in every
script's Args (``--env.mu 0.3``). Defaults are the paper's (Sec. IV-A/B) unless noted."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass
class EnvConfig:
    # --- the MDP (shared by the simulated and the real car) ---
    history: int = 3
    """L: control steps of history in the state (Eq. 1)"""
    num_beams: int = 18
    """LiDAR ranges kept in the state, picked uniformly from the full scan"""
    range_max: float = 6.0
    """LiDAR ranges in the state are normalised over [0, range_max] m and clipped; no return
    counts as range_max (the default arena's diameter, the farthest wall the car can see)"""
    max_episode_steps: int = 500
    """an episode is truncated after this many control steps (10 s at 20 ms)"""
    w_v: float = 1.0
    """speed weight of the reward (Eq. 2)"""
    w_c: float = 1.0
    """collision weight of the reward (Eq. 2)"""
    residual_scale: float = 1.0
    """residual mode: the learner's action spans +-residual_scale * half the command range"""
    speed_min: float = -1.0
    """lowest commanded speed, m/s (negative: the reset policy reverses out of walls)"""
    speed_max: float = 3.0
    """highest commanded speed, m/s (the paper's 3.0 m/s limit)"""
    steer_max: float = 0.4189
    """steering command bound, rad (F1TENTH s_max)"""
    collision_margin: float = 0.05
    """m added around the car's footprint for the collision indicator I(d)"""
    restart_clear_steps: int = 10
    """reset-free reset: the state is restartable once it has been clear (below) for this many
    consecutive control steps"""
    restart_free_distance: float = 0.45
    """clear means I(d) = 0 and no return closer than this (m) within restart_free_angle of
    straight ahead, so an episode never starts nose to the wall"""
    restart_free_angle: float = 0.35
    """half-width (rad) of the sector ahead that must be free to restart (20 degrees)"""
    max_reset_steps: int = 1000
    """give up a reset after this many control steps (20 s); it is reported in info"""
    base_temperature: float = 0.001
    """MPPI temperature of the base / reset policy (small, so that restarts vary)"""
    base_samples: int = 1024
    """MPPI samples of the base / reset policy"""
    # --- the simulated car and arena (ignored by the real car) ---
    mu: float = 0.25
    """tyre-road friction coefficient (the paper's slippery floor)"""
    wall_radius: float = 3.0
    """radius of the circular wall, m (calibrated from the MPPI baseline alone:
    tools/calibrate.py and the README's criterion)"""
    inner_radius: float = 0.0
    """radius of an inner wall for a ring track, m (0 = none)"""
    lidar_noise: float = 0.01
    """std of the Gaussian range noise, m (F1TENTH-Gym's value)"""
    lidar_max_range: float = 20.0
    """beyond this the LiDAR reports no return, m (UST-20LX)"""
    imu_noise: float = 0.0
    """sim-to-real gap: std of yaw-rate noise (rad/s); acceleration noise is 10x (m/s^2)"""
    obs_delay: int = 0
    """sim-to-real gap: readings arrive this many control steps late"""
    action_delay: int = 0
    """sim-to-real gap: commands take effect this many control steps late"""
    cornering_stiffness: float = 1.0
    """sim-to-real gap: scale of both axles' cornering stiffness (C_Sf, C_Sr); with the linear
    tyres only mu x this scale matters (tools/replay_fit.py fits them to a run log)"""
    tyre_model: str = "linear"
    """'linear' (F1TENTH-Gym) or 'saturating' (lateral force limited by mu * normal load)"""
    dynamics: str = "gym"
    """'gym': F1TENTH-Gym's (gymnasium branch) single-track model as it is: input constraints at
    every RK4 stage, the steering angle never clamped (it overshoots the 0.4189 rad limit by up to
    about 0.013 rad), and below 0.5 m/s its centre-of-gravity kinematic model with yaw rate and
    slip angle integrated. 'corrected': the constraints once per 10 ms step, the angle clamped at
    the servo limit after it, and below 0.5 m/s yaw' = v tan(delta) / L with yaw rate and slip
    angle reset to the kinematic values after each step (this project's sim before issue 12)"""
    pause_brake: bool = False
    """brake the simulated car to a stop while the learner updates (as the real car does)"""

    def validate(self) -> "EnvConfig":
        """Refuse settings that make no sense, naming the flag (--env.NAME) as the user types it."""
        positive = ["history", "num_beams", "max_episode_steps", "speed_max", "steer_max",
                    "restart_clear_steps", "max_reset_steps", "base_temperature",
                    "base_samples", "mu", "cornering_stiffness", "wall_radius",
                    "lidar_max_range", "residual_scale", "range_max"]
        non_negative = ["w_v", "w_c", "collision_margin", "inner_radius", "lidar_noise",
                        "restart_free_distance", "restart_free_angle",
                        "imu_noise", "obs_delay", "action_delay"]
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"--env.{_flag(f.name)} must be finite, got {v}")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"--env.{_flag(name)} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"--env.{_flag(name)} must be >= 0, got {getattr(self, name)}")
        if self.num_beams > 1081:
            raise ValueError(f"--env.num-beams must be <= 1081, got {self.num_beams}")
        if self.speed_min >= self.speed_max:
            raise ValueError(f"--env.speed-min ({self.speed_min}) must be below --env.speed-max "
                             f"({self.speed_max})")
        if self.steer_max > 0.4189 + 1e-9:
            raise ValueError(f"--env.steer-max must be <= 0.4189 rad (the steering limit), "
                             f"got {self.steer_max}")
        if self.inner_radius > 0 and self.wall_radius - self.inner_radius < 0.8:
            raise ValueError(f"--env.inner-radius ({self.inner_radius}) leaves a ring narrower "
                             f"than 0.8 m inside --env.wall-radius ({self.wall_radius})")
        if self.wall_radius < 0.6:
            raise ValueError(f"--env.wall-radius must be >= 0.6 m (the car is 0.58 m long), "
                             f"got {self.wall_radius}")
        if self.tyre_model not in ("linear", "saturating"):
            raise ValueError(f"--env.tyre-model must be 'linear' or 'saturating', "
                             f"got {self.tyre_model!r}")
        if self.dynamics not in ("gym", "corrected"):
            raise ValueError(f"--env.dynamics must be 'gym' or 'corrected', "
                             f"got {self.dynamics!r}")
        return self


def _flag(name: str) -> str:
    """A field's command-line spelling under --env (tyro writes underscores as dashes)."""
    return name.replace("_", "-")


def parse_overrides(cls, items: list[str], flag: str) -> dict:
    """``FIELD=VALUE`` strings (tools/calibrate.py --mppi / --env, benchmarks/bench_tdmpc2.py
    --set) -> keyword arguments of the dataclass ``cls``, each value parsed as the type of the
    field's default (a bool from 1 / true / yes). A bad item raises ValueError naming ``flag``."""
    known = {f.name for f in fields(cls)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in known:
            raise ValueError(f"{flag} {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{cls.__name__}'s fields")
        kind = type(getattr(cls(), name))
        try:
            out[name] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
        except ValueError:
            raise ValueError(f"{flag} {item!r}: {value!r} is not a {kind.__name__}") from None
    return out
