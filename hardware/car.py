"""The real car: the 20 ms control loop, the watchdog thread, the command clamps and a stop on
every exit path, over the VESC (serial) and the UST-20LX (TCP). Same interface as the
simulated car (envs.mdp.Car): start / step / hold / resume / close / info.

One tick: ``step`` clamps and sends the command at once, sleeps until 3 ms before the tick,
asks the VESC for values and IMU data, and returns the reading at the tick (the newest scan,
the wheel speed, the IMU). Safety does not depend on the learner:
- a watchdog thread brakes once no fresh command came for ``watchdog_periods`` (1.5) control
  periods, and keeps braking every period (the firmware's own timeout only coasts, after 1 s);
  while the learner updates between episodes (``hold``) that is what holds the car still;
- a stale scan, stale or frozen IMU / VESC data, CRC failures or a lost device brake at once
  and raise a ``CarFault`` (a ``RealCarUnavailable``) at the next step; a broken LiDAR
  stream brakes at once and ends the episode (``held``) while the client reconnects, and the
  next episode starts on a live scan (a reconnect that fails is a lost device);
- a pause of the loop's monotonic clock longer than ``pause_periods`` (5) control periods (the
  whole process stopped: SIGSTOP, swap, a debugger; its watchdog thread stopped with it) brakes,
  drops the command computed before it (checked again right before and after the write), drains
  the LiDAR stream to a live scan (scans are aged by the sensor's own timestamp, so the ones
  queued meanwhile look old) and returns a reading marked ``held``: the episode ends there;
- the deadman (F1TENTH habit): the learner drives only while the gamepad's deadman button is
  held. Releasing it brakes at once (from the gamepad's reader thread) and ends the episode
  (``held``); ``start`` and ``resume`` wait until it is held again. Holding the takeover
  button hands the car to the sticks: the watchdog thread drives the clamped manual command
  every period while it is held, the learner's commands are dropped, the episode ends
  (``held``), and interventions and manual steps are counted. A gamepad that goes away is a
  lost device (``DeviceLost``);
- ``close`` brakes until the wheels stop; it runs on a normal end, on an exception (the
  scripts close the env in ``finally``), at interpreter exit (atexit) and on SIGTERM, whose
  handler raises ``Terminated`` (a KeyboardInterrupt, so the scripts' Ctrl-C path saves and
  closes). A lost VESC cannot be told anything: its firmware timeout coasts it after 1 s.
"""
from __future__ import annotations

import atexit
import math
import signal
import threading
import time

import numpy as np

from . import CarFault, RealCarUnavailable, SensorFault, gamepad, hokuyo, vesc
from .types import Reading

CONTROL_PERIOD = 0.02   # s, the paper's control period
REQUEST_LEAD = 0.003    # s before the tick: request VESC values and IMU data
REPLY_GRACE = 0.004     # s after the tick: wait at most this long for late replies
LIVE_SCAN_AGE = 0.05    # s: a scan this young is live (the UST-20LX scans every 25 ms)
G = 9.81
SENSORS = (vesc.GET_VALUES, vesc.GET_IMU_DATA)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or a SIGINT the process would have ignored) arrived: handled like Ctrl-C
    (save, stop the car, exit)."""


class RealCar:
    """The physical car. ``cfg`` is an ``envs.RealCarConfig`` (validated)."""

    def __init__(self, cfg, period: float = CONTROL_PERIOD):
        self.cfg, self.period = cfg, period
        self.vesc: vesc.VescSerial | None = None
        self.lidar: hokuyo.HokuyoClient | None = None
        self.gamepad: gamepad.Gamepad | None = None
        self.connected = self._closed = False
        self._error: CarFault | None = None
        self._cmd_lock = threading.RLock()
        self._last_cmd = -math.inf     # time.monotonic() of the last drive command
        self._holding = True
        self._hold_reason = ""         # why the next step must end the episode ("" = drive on)
        self._pause_limit = cfg.pause_periods * period
        self._wake = threading.Event()
        self._stop_watchdog = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._old_sigterm = self._old_sigint = None
        self._t0 = time.monotonic()
        self._tick = self._t0
        self._steering = 0.0
        self._imu_seq, self._imu_same, self._imu_prev = -1, 0, None
        self._prev_speed = 0.0
        # loop statistics
        self.ticks = self.overruns = self.watchdog_trips = self.nonfinite_commands = 0
        self.pauses = self.interventions = self.manual_steps = 0
        self._manual = False           # the takeover button is held: the sticks drive
        self._jitter_sum = self._jitter_max = 0.0
        self._scan_age = math.nan

    # --- connection ---
    def connect(self) -> None:
        if self.connected:
            return
        if self._closed:
            raise RealCarUnavailable("the real car was closed; build a new env")
        cfg = self.cfg
        try:
            self.vesc = vesc.VescSerial(cfg.port, cfg.baud, write_timeout=cfg.write_timeout,
                                        on_error=self._device_error)
            self.fw = self.vesc.request(vesc.fw_version(), vesc.FW_VERSION, cfg.connect_timeout)
            if self.fw is None:
                raise RealCarUnavailable(f"no VESC answers on {cfg.port} (no FW_VERSION reply "
                                         f"within {cfg.connect_timeout} s): is it powered and "
                                         f"is this its port?")
            self._stop_watchdog.clear()
            self._watchdog = threading.Thread(target=self._watchdog_loop, name="car-watchdog",
                                              daemon=True)
            self._watchdog.start()  # from now on the VESC is fed brake commands
            if cfg.deadman:
                try:
                    self.gamepad = gamepad.Gamepad(cfg.gamepad, on_change=self._on_gamepad,
                                                   on_error=self._device_error).connect()
                except RealCarUnavailable as e:
                    raise RealCarUnavailable(f"{e}: the deadman needs it; set "
                                             f"--real-car.gamepad, or --real-car.no-deadman "
                                             f"for a bench run") from None
            else:
                print("note: --real-car.no-deadman: no deadman gamepad, the car drives "
                      "whenever the script runs (a bench run, wheels off the ground)",
                      flush=True)
            try:
                self.lidar = hokuyo.HokuyoClient(cfg.lidar_host, cfg.lidar_port,
                                                 timeout=cfg.connect_timeout,
                                                 on_error=self._device_error,
                                                 on_drop=self._lidar_drop).connect()
            except RealCarUnavailable as e:
                raise RealCarUnavailable(f"{e}; set --real-car.lidar-host and "
                                         f"--real-car.lidar-port") from None
            if not self.lidar.wait_scan(0, cfg.connect_timeout):
                raise RealCarUnavailable(f"the LiDAR at {cfg.lidar_host}:{cfg.lidar_port} "
                                         f"accepted MD but sent no scan within "
                                         f"{cfg.connect_timeout} s")
            seq = self.vesc.seq
            self._request_sensors()
            if not self.vesc.wait(SENSORS if cfg.imu else SENSORS[:1], seq,
                                  cfg.connect_timeout):
                what = "GET_IMU_DATA (firmware 6+ with an IMU; else --real-car.no-imu)" \
                    if self.vesc.latest(vesc.GET_VALUES) else "GET_VALUES"
                raise RealCarUnavailable(f"the VESC on {cfg.port} does not answer {what}")
        except RealCarUnavailable:
            self._shutdown()
            raise
        self.connected = True
        atexit.register(self.close)
        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
                self._old_sigterm = signal.signal(signal.SIGTERM, self._on_sigterm)
            if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # started with & by a
                # script, which ignores SIGINT (and Python keeps it so): kill -INT still stops
                self._old_sigint = signal.signal(signal.SIGINT, self._on_sigterm)

    def _on_sigterm(self, signum, frame):
        # no I/O and no locks in a signal handler (the main thread may hold them): mark the
        # command stale so that the watchdog thread brakes at its next check, then unwind
        self._holding = True
        self._last_cmd = -math.inf
        name = "SIGTERM" if signum == signal.SIGTERM else "SIGINT"
        raise Terminated(f"{name} received: stopping the car")

    # --- the Car interface ---
    def start(self, seed: int | None = None) -> Reading:
        """Connect (if not yet) and return a fresh reading; the car stays braked."""
        self.connect()
        self._raise_fault()
        self._hold_now()
        self._wait_to_drive()
        return self._fresh_reading()

    def step(self, speed: float, steering: float) -> Reading:
        """Send the (clamped) command now, return the reading at the next 20 ms tick. After a
        pause of the loop, with the deadman released or during a takeover, the command is
        dropped instead and the (fresh) reading is marked ``held``: the episode ends."""
        self._raise_fault()
        gap = time.monotonic() - self._tick
        if gap > self._pause_limit:  # stopped between steps: the command is stale
            self._pause(gap)
        if not self._hold_reason:
            cmd = self._clamp(speed, steering)
            if cmd is None:  # NaN/inf never reaches the motor: brake for this period
                self.nonfinite_commands += 1
                self._hold_now()
            else:
                self._drive(*cmd)
        if not self._hold_reason:
            reading = self._next_tick()
            if reading is not None:
                return reading
        return self._held_reading()

    def hold(self) -> None:
        """Episode over: brake and keep braking (the watchdog) while the learner updates."""
        self._hold_now()

    def resume(self) -> Reading:
        self._raise_fault()
        self._wait_to_drive()
        return self._fresh_reading()

    def close(self) -> None:
        """Brake until the wheels stop (at most stop_timeout), then disconnect. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.connected and self.vesc is not None and self.vesc.error is None:
                self._hold_now()
                deadline = time.monotonic() + self.cfg.stop_timeout
                while time.monotonic() < deadline:
                    got = self.vesc.request(vesc.get_values(), vesc.GET_VALUES, self.period)
                    if got is not None and abs(self._speed(got.rpm)) < 0.05:
                        break
                    if self.vesc.error is not None:
                        break
                    time.sleep(self.period)
        except (CarFault, RealCarUnavailable):
            pass
        finally:
            self._shutdown()

    def info(self) -> dict:
        n = max(self.ticks, 1)
        return {"loop_jitter_ms": 1e3 * self._jitter_sum / n,
                "loop_jitter_max_ms": 1e3 * self._jitter_max, "loop_overruns": self.overruns,
                "watchdog_trips": self.watchdog_trips, "scan_age_ms": 1e3 * self._scan_age,
                "pauses": self.pauses, "interventions": self.interventions,
                "manual_steps": self.manual_steps,
                "vesc_crc_errors": self.vesc.decoder.crc_errors if self.vesc else 0,
                "lidar_errors": self.lidar.errors if self.lidar else 0}

    # --- commands ---
    def _clamp(self, speed: float, steering: float):
        """(ERPM, servo, steering applied) within the configured limits, or None."""
        if not (math.isfinite(speed) and math.isfinite(steering)):
            return None
        c = self.cfg
        v = min(max(speed, -c.reverse_speed_limit), c.speed_limit)
        erpm = vesc.speed_to_erpm(v, c.speed_to_erpm_gain, c.speed_to_erpm_offset)
        erpm = min(max(erpm, -c.erpm_limit), c.erpm_limit)
        d = min(max(steering, -c.steering_limit), c.steering_limit)
        servo = vesc.steering_to_servo(d, c.steering_to_servo_gain, c.steering_to_servo_offset)
        servo = min(max(servo, c.servo_min), c.servo_max)
        return erpm, servo, vesc.servo_to_steering(servo, c.steering_to_servo_gain,
                                                   c.steering_to_servo_offset)

    def _drive(self, erpm: float, servo: float, steering: float) -> None:
        try:
            with self._cmd_lock:
                if self._hold_reason or not self._may_drive():  # a hold came in meanwhile
                    return
                gap = time.monotonic() - self._tick
                if gap > self._pause_limit:  # stopped after the command was computed
                    self._pause(gap)
                    return
                self.vesc.send(vesc.set_servo_pos(servo) + vesc.set_rpm(erpm))
                gap = time.monotonic() - self._tick
                if gap > self._pause_limit:  # stopped between the check and the write
                    self._pause(gap)
                    return
                self._last_cmd = time.monotonic()
                self._holding = False
                self._steering = steering
        except CarFault as e:
            self._fault(e)

    # --- the deadman and the takeover ---
    def _allowed(self) -> bool:
        """The learner may drive: the deadman is held and the sticks do not drive."""
        if not self.cfg.deadman:
            return True
        pad = self.gamepad
        return (pad.error is None and pad.button(self.cfg.deadman_button)
                and not pad.button(self.cfg.takeover_button))

    def _may_drive(self) -> bool:
        if self._allowed():
            return True
        self._hold(f"the deadman (button {self.cfg.deadman_button}) is not held")
        return False

    def _hold(self, reason: str) -> None:
        """Brake now; the next step ends the episode with ``reason`` (the first one stays)."""
        with self._cmd_lock:
            self._hold_now()
            if not self._hold_reason:
                self._hold_reason = reason

    def _on_gamepad(self, kind: int, number: int, value: int) -> None:
        """From the gamepad's reader thread, at once on every event."""
        c = self.cfg
        if kind != gamepad.BUTTON:
            return
        if number == c.takeover_button:
            with self._cmd_lock:
                if value and not self._manual:
                    self.interventions += 1
                    self._manual = True
                    self._hold(f"takeover: the operator drives (button {number})")
                elif not value and self._manual:
                    self._manual = False
                    self._hold_now()
        elif number == c.deadman_button and not value:
            self._hold(f"the deadman (button {number}) was released")

    def _manual_drive(self) -> bool:
        """The watchdog's turn while the takeover button is held: the sticks' command, clamped
        like the learner's. False when the sticks do not drive."""
        pad, c = self.gamepad, self.cfg
        if not self._manual or self._closed or pad is None or pad.error is not None:
            return False  # closing: brake, whatever the sticks say
        cmd = self._clamp(-c.manual_speed * pad.axis(c.speed_axis),
                          -c.manual_steering * pad.axis(c.steering_axis))
        erpm, servo, steering = cmd
        try:
            self.vesc.send(vesc.set_servo_pos(servo) + vesc.set_rpm(erpm))
        except CarFault:
            return False
        self._steering = steering
        self.manual_steps += 1
        return True

    def _wait_to_drive(self) -> None:
        """Until the deadman is held (and the sticks let go); the car stays braked meanwhile."""
        if not self._allowed():
            print(f"waiting for the deadman: hold button {self.cfg.deadman_button} to drive "
                  f"(button {self.cfg.takeover_button} drives by hand)", flush=True)
            while not self._allowed():
                self._raise_fault()
                time.sleep(0.01)
        self._hold_reason = ""  # whatever ended the last episode is over

    def _pause(self, gap: float) -> None:
        """The loop's clock jumped by ``gap``: brake now, end the episode at this step."""
        self._hold_now()
        self.pauses += 1
        if not self._hold_reason:
            self._hold_reason = (f"the control loop paused for {gap:.2f} s (limit "
                                 f"{self._pause_limit:.2f} s; the process was stopped or "
                                 f"stalled)")

    def _held_reading(self) -> Reading:
        """The step that ends an episode on a hold: braked, a fresh reading saying why."""
        reason, self._hold_reason = self._hold_reason, ""
        self._hold_now()
        print(f"car braked, episode ended: {reason}", flush=True)
        # VESC replies to requests sent before a pause may still be queued: one round of
        # requests first, so that the reading below answers requests sent after it
        seq = self.vesc.seq
        self._request_sensors()
        self.vesc.wait(SENSORS if self.cfg.imu else SENSORS[:1], seq, self.cfg.sensor_timeout)
        reading = self._fresh_reading()
        reading.held = reason
        return reading

    def _brake(self) -> None:
        """Best effort: a lost VESC is recorded once (``_device_error``) and told nothing more
        (its firmware coasts it after 1 s)."""
        if self.vesc is None or self.vesc.error is not None:
            return
        try:
            self.vesc.send(vesc.set_current_brake(self.cfg.brake_current))
        except CarFault:  # the loss is recorded by the on_error callback
            pass

    def _hold_now(self) -> None:
        with self._cmd_lock:
            self._holding = True
            self._last_cmd = -math.inf
            self._brake()
        self._wake.set()

    def _watchdog_loop(self) -> None:
        timeout = self.cfg.watchdog_periods * self.period
        while not self._stop_watchdog.is_set():
            with self._cmd_lock:
                age = time.monotonic() - self._last_cmd
                if age >= timeout and not self._manual_drive():
                    if not self._holding:  # the learner stalled mid-episode
                        self.watchdog_trips += 1
                        self._holding = True
                    self._brake()
            wait = self.period if age >= timeout else timeout - age
            self._wake.wait(wait)
            self._wake.clear()

    # --- readings ---
    def _request_sensors(self) -> None:
        frames = vesc.get_values() + (vesc.get_imu_data(0x01FF) if self.cfg.imu else b"")
        try:
            self.vesc.send(frames)
        except CarFault as e:
            self._fault(e)

    def _next_tick(self) -> Reading | None:
        """The reading at the next tick; None after a pause inside this step."""
        now = time.monotonic()
        if now - self._tick > self._pause_limit:
            self._pause(now - self._tick)
            return None
        deadline, missed = next_deadline(self._tick, now, self.period)
        if missed:
            self.overruns += 1
        _sleep_until(deadline - REQUEST_LEAD)
        seq = self.vesc.seq
        self._request_sensors()
        self.vesc.wait(SENSORS if self.cfg.imu else SENSORS[:1], seq,
                       deadline + REPLY_GRACE - time.monotonic())
        _sleep_until(deadline)
        t = time.monotonic()
        jitter = t - deadline
        if jitter > self._pause_limit:  # stopped while waiting for the tick
            self._pause(jitter)
            return None
        self.ticks += 1
        self._jitter_sum += jitter
        self._jitter_max = max(self._jitter_max, jitter)
        self._tick = deadline
        return self._read(t)

    def _fresh_reading(self) -> Reading:
        """After a connect or a hold: wait for new VESC data and a live scan (after a pause,
        the LiDAR reader drains the scans queued meanwhile first)."""
        c = self.cfg
        seq = self.vesc.seq
        self._request_sensors()
        self.vesc.wait(SENSORS if c.imu else SENSORS[:1], seq, c.sensor_timeout)
        latest = self.lidar.latest()
        self.lidar.wait_scan(latest[2] if latest else 0, c.scan_timeout)
        self.lidar.wait_fresh(min(c.scan_timeout, LIVE_SCAN_AGE), c.connect_timeout)
        t = time.monotonic()
        self._tick = t
        self._imu_same = 0
        return self._read(t)

    def _speed(self, erpm: float) -> float:
        c = self.cfg
        return vesc.erpm_to_speed(erpm, c.speed_to_erpm_gain, c.speed_to_erpm_offset,
                                  c.odometry_sign)

    def _read(self, t: float) -> Reading:
        c = self.cfg
        self._raise_fault()
        got = self.lidar.latest()
        self._scan_age = t - got[1] if got else math.inf
        if self._scan_age > c.scan_timeout:
            self._fault(SensorFault(f"stale LiDAR scan: the newest is "
                                    f"{1e3 * self._scan_age:.0f} ms old (limit "
                                    f"{1e3 * c.scan_timeout:.0f} ms)"))
        if self.vesc.decoder.consecutive_crc_errors >= c.max_crc_errors:
            self._fault(SensorFault(f"{self.vesc.decoder.consecutive_crc_errors} VESC frames "
                                    f"in a row failed their CRC on {c.port}"))
        values = self._fresh(vesc.GET_VALUES, t, "VESC values (GET_VALUES)")
        speed = self._speed(values.rpm)
        if c.imu:
            imu, seq = self._fresh(vesc.GET_IMU_DATA, t, "IMU data (dead IMU?)", True)
            sample = (imu.acc_x, imu.acc_y, imu.acc_z, imu.gyro_x, imu.gyro_y, imu.gyro_z)
            if not all(math.isfinite(x) for x in sample):
                self._fault(SensorFault(f"dead IMU: non-finite IMU data {sample}"))
            if seq != self._imu_seq:
                self._imu_same = self._imu_same + 1 if sample == self._imu_prev else 0
                self._imu_seq, self._imu_prev = seq, sample
            if c.imu_frozen_ticks and self._imu_same >= c.imu_frozen_ticks:
                self._fault(SensorFault(f"dead IMU: identical IMU data for {self._imu_same} "
                                        f"readings"))
            yaw_rate = c.yaw_rate_sign * math.radians(imu.gyro_z)
            ax, ay = c.accel_x_sign * imu.acc_x * G, c.accel_y_sign * imu.acc_y * G
        else:  # the stock odometry's rule, and the accelerations it implies
            yaw_rate = speed * math.tan(self._steering) / c.wheelbase
            ax, ay = (speed - self._prev_speed) / self.period, speed * yaw_rate
        self._prev_speed = speed
        scan = np.array(got[0][::-1] if c.lidar_upside_down else got[0], dtype=np.float64)
        return Reading(speed=speed, steering=self._steering, yaw_rate=yaw_rate, accel_x=ax,
                       accel_y=ay, scan=scan, stamp=t - self._t0)

    def _fresh(self, reply_id: int, t: float, what: str, with_seq: bool = False):
        got = self.vesc.latest(reply_id)
        age = t - got[1] if got else math.inf
        if age > self.cfg.sensor_timeout:
            self._fault(SensorFault(f"no fresh {what} from the VESC on {self.cfg.port} for "
                                    f"{'ever' if got is None else f'{1e3 * age:.0f} ms'}"))
        return (got[0], got[2]) if with_seq else got[0]

    # --- faults and shutdown ---
    def _device_error(self, err: CarFault) -> None:
        """Called from a reader thread: a device is lost. Brake now, raise at the next step."""
        if self._error is None:
            self._error = err
        self._hold_now()

    def _lidar_drop(self, why: str) -> None:
        """The scan stream broke (the client reconnects): no driving blind meanwhile. Brake
        now and end the episode; the next one starts on a live scan (``_fresh_reading``)."""
        self._hold(f"the LiDAR stream broke ({why}); reconnecting")

    def _fault(self, err: CarFault):
        if self._error is None:
            self._error = err
        self._hold_now()
        self._raise_fault()

    def _raise_fault(self) -> None:
        if self._error is not None:
            self._hold_now()
            # the first fault, raised afresh: no traceback grown by earlier raises, no chain
            raise type(self._error)(*self._error.args) from None

    def _shutdown(self) -> None:
        """Stop the watchdog, send a last brake, QT the LiDAR, close the ports."""
        self._stop_watchdog.set()
        self._wake.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
        if self.vesc is not None:
            self._brake()
            self.vesc.close()
        if self.lidar is not None:
            self.lidar.close()
        if self.gamepad is not None:
            self.gamepad.close()
        atexit.unregister(self.close)
        for signum, old in ((signal.SIGTERM, self._old_sigterm), (signal.SIGINT, self._old_sigint)):
            if old is None:
                continue
            try:
                if signal.getsignal(signum) == self._on_sigterm:  # still ours
                    signal.signal(signum, old)
            except ValueError:  # not in the main thread
                pass
        self._old_sigterm = self._old_sigint = None
        self.connected = False
        self._closed = True


def next_deadline(tick: float, now: float, period: float,
                  lead: float = REQUEST_LEAD) -> tuple[float, bool]:
    """The tick that a step at ``now`` reads (the last one was ``tick``), and whether it missed
    the next one: a tick needs ``lead`` seconds to ask the VESC for its values, so a step later
    than that takes the first tick on the grid that still leaves ``lead``."""
    deadline = tick + period
    if now <= deadline - lead:
        return deadline, False
    return tick + period * math.ceil((now + lead - tick) / period), True


def _sleep_until(t: float) -> None:
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)

