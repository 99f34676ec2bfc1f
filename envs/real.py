"""The real car behind the same Car interface as the simulator (envs.mdp.Car).

Placeholder until the hardware drivers land (issue: the real car): ``RealCarConfig`` holds the
device settings that every script nests as ``--real-car.*``; building the car raises
``RealCarUnavailable`` with a clear message.
"""
from __future__ import annotations

from dataclasses import dataclass


class RealCarUnavailable(RuntimeError):
    """The real car cannot be driven (no driver, no device)."""


@dataclass
class RealCarConfig:
    port: str = "/dev/ttyACM0"
    """VESC serial port"""
    lidar_host: str = "192.168.0.10"
    """Hokuyo UST-20LX address"""
    lidar_port: int = 10940
    """Hokuyo UST-20LX TCP port"""


def make_real_car(cfg, env_cfg):
    raise RealCarUnavailable("--real is not available yet: the hardware drivers (hardware/) "
                             "have not landed; run in the simulator (drop --real)")
