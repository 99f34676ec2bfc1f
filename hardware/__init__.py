"""Drivers for the physical car, in layers (shared/design.md, "Hardware is layered"):

    vesc.py    VESC byte codec (pure functions) + serial transport (pyserial, timeouts)
    hokuyo.py  SCIP 2.0 byte codec (pure functions) + TCP client for the UST-20LX
    car.py     the real car: 20 ms control loop, watchdog thread, clamps, stop on every exit
    types.py   ``Reading``, the sensor reading both the real and the simulated car return
    emulate.py emulated VESC (pty) and UST-20LX (TCP) driven by the simulator's physics

The drivers sit below ``envs`` and never import it (a test checks). ``emulate.py`` is the one
exception: a test rig beside the drivers that borrows the simulator (``envs.sim``) for its
physics; no driver imports it. Only the exceptions live here, so that ``envs`` can name them
without importing pyserial.
"""
from __future__ import annotations


class RealCarUnavailable(RuntimeError):
    """The real car cannot be driven: no device, a device that does not answer, bad settings
    of a device. Scripts turn it into one ``error: ...`` line."""


class CarFault(RealCarUnavailable):
    """The car was stopped during a run: a device was lost or its data went bad (stale scan,
    CRC failures, a dead IMU). The brake has been sent before this is raised."""


class DeviceLost(CarFault):
    """A device stopped answering or its connection closed (serial unplugged, LiDAR gone)."""


class SensorFault(CarFault):
    """A device answers but its data cannot be trusted (stale, corrupted, frozen)."""


__all__ = ["RealCarUnavailable", "CarFault", "DeviceLost", "SensorFault"]
