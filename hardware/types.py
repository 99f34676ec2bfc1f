"""Types shared by the cars and the env. They live here, below ``envs``, so that the drivers
(hardware/) never import the env layer; ``envs.mdp`` and ``envs`` re-export ``Reading``."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Reading:
    """What the car senses at one control tick, in the real car's units."""
    speed: float      # wheel speed, m/s (negative when reversing)
    steering: float   # steering angle, rad (left positive)
    yaw_rate: float   # IMU, rad/s (counter-clockwise positive)
    accel_x: float    # IMU longitudinal acceleration, m/s^2
    accel_y: float    # IMU lateral acceleration, m/s^2 (left positive)
    scan: np.ndarray  # (1081,) ranges, m, beam i at (i - 540) * 0.25 deg; NaN = no return
    stamp: float      # s
    held: str = ""    # non-empty: the car layer stopped the car before this reading (a paused
                      # process, the deadman released, a takeover, a broken LiDAR stream):
                      # why. The episode ends
                      # there, truncated, and the command of that step never reached the motor
