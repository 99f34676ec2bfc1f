"""The real car behind the same Car interface as the simulator (envs.mdp.Car).

``RealCarConfig`` holds the device settings that every script nests as ``--real-car.*``;
``make_real_car`` validates them and connects (``hardware.car.RealCar``). Device trouble
raises ``RealCarUnavailable`` (or its subclasses ``hardware.CarFault`` mid-run), which the
scripts turn into one clear line. Defaults are the F1TENTH stack's.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, fields

from hardware import CarFault, DeviceLost, RealCarUnavailable, SensorFault

__all__ = ["RealCarConfig", "RealCarUnavailable", "CarFault", "DeviceLost", "SensorFault",
           "make_real_car", "resume_settings"]


@dataclass
class RealCarConfig:
    # --- devices ---
    port: str = "/dev/ttyACM0"
    """VESC serial port (USB CDC, VID 0483 PID 5740)"""
    baud: int = 115200
    """VESC serial baud rate (nominal for USB CDC)"""
    lidar_host: str = "192.168.0.10"
    """Hokuyo UST-20LX address"""
    lidar_port: int = 10940
    """Hokuyo UST-20LX TCP port"""
    # --- the operator's gamepad (the F1TENTH mapping: RB autonomy deadman, LB manual) ---
    deadman: bool = True
    """the learner and MPPI drive only while the deadman button is held; releasing it brakes
    and ends the episode. --real-car.no-deadman: no gamepad, for a bench run (said at start)"""
    gamepad: str = "/dev/input/js0"
    """the gamepad's Linux joystick device"""
    deadman_button: int = 5
    """button to hold for the learner / MPPI to drive (F1TENTH: 5, RB)"""
    takeover_button: int = 4
    """button to hold to drive by hand with the sticks (F1TENTH: 4, LB); it takes the car from
    the learner (a logged intervention, the episode ends truncated)"""
    speed_axis: int = 1
    """stick axis of the manual speed (F1TENTH: 1, left stick; pushed up reads negative)"""
    steering_axis: int = 3
    """stick axis of the manual steering (F1TENTH: 3, right stick; left reads negative)"""
    manual_speed: float = 2.0
    """manual speed at full stick, m/s (then clamped like every command)"""
    manual_steering: float = 0.34
    """manual steering at full stick, rad (then clamped like every command)"""
    # --- conversions (F1TENTH defaults) ---
    speed_to_erpm_gain: float = 4614.0
    """ERPM = gain * speed (m/s) + offset; a negative gain reverses the motor direction"""
    speed_to_erpm_offset: float = 0.0
    """ERPM at zero speed"""
    odometry_sign: float = 1.0
    """+1 or -1: speed = sign * (ERPM - offset) / gain (depends on the motor wiring; the stock
    F1TENTH node uses -1)"""
    steering_to_servo_gain: float = -1.2135
    """servo = gain * steering (rad) + offset"""
    steering_to_servo_offset: float = 0.5304
    """servo position at zero steering"""
    servo_min: float = 0.15
    """lowest servo position sent"""
    servo_max: float = 0.85
    """highest servo position sent"""
    # --- safety limits ---
    speed_limit: float = 3.0
    """commands are clamped to this forward speed, m/s (the paper's 3.0 m/s)"""
    reverse_speed_limit: float = 1.0
    """commands are clamped to this reverse speed, m/s"""
    steering_limit: float = 0.4189
    """commands are clamped to +-this steering angle, rad"""
    erpm_limit: float = 23250.0
    """commands are clamped to +-this ERPM"""
    brake_current: float = 20.0
    """brake current, A, sent by every stop, the watchdog and while holding"""
    watchdog_periods: float = 1.5
    """the watchdog brakes once no fresh command came for this many 20 ms control periods"""
    pause_periods: float = 5.0
    """a gap of more than this many control periods in the loop's clock (a frozen or stalled
    process) brakes the car, drops the command computed before it and ends the episode"""
    scan_timeout: float = 0.1
    """s: an older newest LiDAR scan stops the car (the UST-20LX scans every 25 ms)"""
    sensor_timeout: float = 0.1
    """s: older VESC values / IMU data stop the car"""
    max_crc_errors: int = 5
    """this many VESC frames in a row with a bad CRC stop the car"""
    imu_frozen_ticks: int = 50
    """IMU data identical bit for bit for this many ticks means a dead IMU (0 = no check)"""
    # --- sensors ---
    imu: bool = True
    """yaw rate and accelerations from the VESC's IMU (firmware 6+); --real-car.no-imu:
    yaw rate v tan(steering) / wheelbase, accelerations from the speed"""
    wheelbase: float = 0.33
    """m, for the yaw rate without the IMU"""
    yaw_rate_sign: float = 1.0
    """+1 or -1: how the IMU's z axis is mounted (counter-clockwise must read positive)"""
    accel_x_sign: float = 1.0
    """+1 or -1: IMU x axis (forward must read positive)"""
    accel_y_sign: float = 1.0
    """+1 or -1: IMU y axis (left must read positive)"""
    lidar_upside_down: bool = False
    """the LiDAR is mounted upside down (its scan runs clockwise)"""
    connect_timeout: float = 2.0
    """s to wait for each device to answer when connecting"""
    write_timeout: float = 0.05
    """s: a VESC port that accepts no bytes for this long counts as lost (the car stops)"""
    stop_timeout: float = 1.5
    """s: on close, brake until the wheels stop, at most this long"""

    def validate(self) -> "RealCarConfig":
        """Refuse settings that make no sense, naming the flag."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"--real-car.{_flag(f.name)} must be finite, got {v}")
        for name in ("baud", "speed_limit", "erpm_limit", "steering_limit", "brake_current",
                     "watchdog_periods", "scan_timeout", "sensor_timeout", "max_crc_errors",
                     "connect_timeout", "write_timeout", "wheelbase"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--real-car.{_flag(name)} must be > 0, got "
                                 f"{getattr(self, name)}")
        for name in ("reverse_speed_limit", "imu_frozen_ticks", "stop_timeout"):
            if getattr(self, name) < 0:
                raise ValueError(f"--real-car.{_flag(name)} must be >= 0, got "
                                 f"{getattr(self, name)}")
        for name in ("odometry_sign", "yaw_rate_sign", "accel_x_sign", "accel_y_sign"):
            if getattr(self, name) not in (1.0, -1.0):
                raise ValueError(f"--real-car.{_flag(name)} must be 1 or -1, got "
                                 f"{getattr(self, name)}")
        for name in ("speed_to_erpm_gain", "steering_to_servo_gain"):
            if getattr(self, name) == 0:
                raise ValueError(f"--real-car.{_flag(name)} must not be 0")
        if not 0.0 <= self.servo_min < self.servo_max <= 1.0:
            raise ValueError(f"--real-car.servo-min ({self.servo_min}) and --real-car.servo-max "
                             f"({self.servo_max}) must satisfy 0 <= min < max <= 1")
        if self.watchdog_periods > 1.75:
            raise ValueError(f"--real-car.watchdog-periods must be <= 1.75 (so that the brake "
                             f"lands within 2 control periods), got {self.watchdog_periods}")
        if not self.pause_periods >= 2:
            raise ValueError(f"--real-car.pause-periods must be >= 2 (a tick may be skipped "
                             f"on a busy machine), got {self.pause_periods}")
        if not 0 < self.lidar_port < 65536:
            raise ValueError(f"--real-car.lidar-port must be 1..65535, got {self.lidar_port}")
        for name in ("deadman_button", "takeover_button", "speed_axis", "steering_axis"):
            if not 0 <= getattr(self, name) <= 255:
                raise ValueError(f"--real-car.{_flag(name)} must be 0..255 (a joystick event "
                                 f"number), got {getattr(self, name)}")
        if self.deadman_button == self.takeover_button:
            raise ValueError(f"--real-car.deadman-button and --real-car.takeover-button must "
                             f"differ, both are {self.deadman_button}")
        for name in ("manual_speed", "manual_steering"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"--real-car.{_flag(name)} must be >= 0, got "
                                 f"{getattr(self, name)}")
        if self.deadman and not self.gamepad:
            raise ValueError("--real-car.gamepad must not be empty (or --real-car.no-deadman)")
        if not self.port or not self.lidar_host:
            raise ValueError("--real-car.port and --real-car.lidar-host must not be empty")
        return self


def _flag(name: str) -> str:
    return name.replace("_", "-")


def make_real_car(cfg: RealCarConfig | None, env_cfg=None):
    """Validate the settings and connect to the car (braked; nothing moves before a step).
    ValueError for a bad setting, RealCarUnavailable when a device does not answer."""
    cfg = (cfg or RealCarConfig()).validate()
    if env_cfg is not None:  # the MDP's command box must lie inside the car's clamps
        for name, value, limit, flag in (
                ("speed_max", env_cfg.speed_max, cfg.speed_limit, "speed-limit"),
                ("speed_min", -env_cfg.speed_min, cfg.reverse_speed_limit, "reverse-speed-limit"),
                ("steer_max", env_cfg.steer_max, cfg.steering_limit, "steering-limit")):
            if value > limit + 1e-9:
                raise ValueError(f"EnvConfig.{name} ({getattr(env_cfg, name)}) lies beyond "
                                 f"--real-car.{flag} ({limit}): the car would clamp commands "
                                 f"the learner believes it sent")
    from hardware.car import RealCar
    car = RealCar(cfg)
    car.connect()
    return car


def resume_settings(saved, cli, keep, argv: list[str] | None = None):
    """The settings of a resumed run (a script's ``Args``): the checkpoint's (``saved``), except
    the fields named in ``keep`` and every ``--real-car.*`` flag given on the command line,
    which come from the command line (``cli``): the devices are today's (a VESC that came back
    as /dev/ttyACM1, a restarted emulator on another port). Any other flag given whose value
    the checkpoint overrides gets a one-line note naming it."""
    given = _given_flags(sys.argv[1:] if argv is None else argv)
    devices = {f.name: getattr(cli.real_car, f.name) for f in fields(cli.real_car)
               if f"real-car.{_flag(f.name)}" in given}
    out = dataclasses.replace(saved, **{k: getattr(cli, k) for k in keep},
                              real_car=dataclasses.replace(saved.real_car, **devices))
    for name, value in _flat(cli):  # (a --real-car.* flag given is today's: never a note)
        if _flag(name) not in given or name in keep:
            continue
        kept = _flat_get(out, name)
        if kept != value:
            print(f"note: --{_flag(name)} {value} is ignored on --resume: the run keeps "
                  f"{kept} from its checkpoint", flush=True)
    return out


def _given_flags(argv: list[str]) -> set[str]:
    """The flags on a command line, as tyro spells them (--env.max-episode-steps), without
    values; a --no-X boolean counts as X given."""
    out = set()
    for token in argv:
        if token.startswith("--") and len(token) > 2:
            name = token[2:].split("=", 1)[0].replace("_", "-")
            head, _, last = name.rpartition(".")
            out.add(name)
            if last.startswith("no-"):
                out.add(f"{head}.{last[3:]}" if head else last[3:])
    return out


def _flat(obj, prefix: str = ""):
    """(dotted field name, value) of a dataclass, nested dataclasses flattened."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _flat(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", v


def _flat_get(obj, name: str):
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj
