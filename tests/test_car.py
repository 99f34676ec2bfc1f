"""The real car (hardware/car.py) against the emulated VESC and UST-20LX, in real time: the
20 ms loop, clamps, the watchdog's brake latency, hold/resume, stop on close and on SIGTERM,
and every bad-data / lost-device path stopping the car with a clear error."""
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
import traceback
import tty

import numpy as np
import pytest

import envs
from hardware import CarFault, DeviceLost, RealCarUnavailable, SensorFault
from hardware.emulate import Emulators

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PERIOD = 0.02
DEADMAN, TAKEOVER = 5, 4  # the F1TENTH buttons, the defaults


def config(emu, **kw):
    # staleness and pause limits of 500 ms instead of 100: the machine running the tests is
    # shared and often saturated, and the emulators run in the test's own process
    kw = {"scan_timeout": 0.5, "sensor_timeout": 0.5, "pause_periods": 25, **kw}
    kw = {"gamepad": emu.gamepad.port, **kw}
    return envs.RealCarConfig(port=emu.vesc.port, lidar_host="127.0.0.1",
                              lidar_port=emu.ust.port, **kw)


@pytest.fixture
def rig(request):
    kw = getattr(request, "param", {})
    emu = Emulators(layout=kw.pop("layout", 74))
    emu.gamepad.press(DEADMAN)  # the operator holds the deadman
    car = envs.real.make_real_car(config(emu, **kw), envs.EnvConfig())
    yield emu, car
    car.close()
    emu.close()


def _logged_sends(car):
    """(time sent, command id) of every frame the host sends from now on."""
    from hardware import vesc
    sent, send = [], car.vesc.send

    def logged_send(data):
        t = time.monotonic()
        send(data)
        sent.extend((t, p[0]) for p in vesc.FrameDecoder().feed(data))

    car.vesc.send = logged_send
    return sent


def _wait_for(ready, timeout: float = 2.0, poll: float = 0.001) -> None:
    """Poll until ``ready()`` holds; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert time.monotonic() < deadline
        time.sleep(poll)


def brakes_after(emu, t):
    return [e[0] for e in emu.vesc.commands({"SET_CURRENT_BRAKE"}) if e[0] > t]


def test_start_never_moves_and_the_watchdog_keeps_the_vesc_fed(rig):
    emu, car = rig
    r = car.start(0)
    t0 = time.monotonic()
    time.sleep(0.3)
    assert emu.vesc.commands({"SET_RPM"}) == []
    gaps = np.diff(brakes_after(emu, t0))
    # a brake every control period (the firmware would coast after 1 s without one)
    assert len(gaps) >= 10 and np.median(gaps) == pytest.approx(PERIOD, abs=0.002)
    assert gaps.max() < 0.1
    assert r.speed == 0.0 and emu.car.speed == 0.0 and not emu.car.timed_out
    assert r.steering == 0.0  # no command yet: the wheels as the servo's centre puts them
    assert r.scan.shape == (1081,) and 0.5 < np.nanmin(r.scan) < 1.5


def test_steps_run_at_20ms_and_read_the_simulated_car(rig):
    emu, car = rig
    car.start(0)
    t0 = time.monotonic()
    readings = [car.step(1.0, 0.3) for _ in range(40)]
    elapsed = time.monotonic() - t0
    info = car.info()
    # on the 20 ms grid: never faster, and slower only by the periods it had to skip (a
    # loaded machine makes the odd tick late; overruns are counted, not hidden)
    assert 40 * PERIOD - 0.005 <= elapsed <= (40 + info["loop_overruns"]) * PERIOD + 0.1
    assert np.median(np.diff([x.stamp for x in readings])) == pytest.approx(PERIOD, abs=0.0015)
    assert 0 < readings[0].stamp < 30  # s since the car was made
    assert info["loop_overruns"] < 10 and info["loop_jitter_ms"] < 10
    r = readings[-1]
    # wheel speed from ERPM (the sim's speed controller has reached the 1 m/s commanded),
    # yaw rate from the IMU gyro: a left turn reads counter-clockwise positive
    assert r.speed == pytest.approx(1.0, abs=0.1)
    assert 0.3 < r.yaw_rate < 1.0 / 0.33 * math.tan(0.3) + 0.1
    assert r.steering == pytest.approx(0.3, abs=1e-3)
    rpm = emu.vesc.commands({"SET_RPM"})
    assert len(rpm) == 40 and all(v == 4614 for _, _, v in rpm)


def test_commands_are_clamped_and_nan_brakes(rig):
    emu, car = rig
    car.start(0)
    r = car.step(10.0, 1.0)
    (_, _, erpm), = emu.vesc.commands({"SET_RPM"})
    (_, _, servo), = emu.vesc.commands({"SET_SERVO_POS"})
    assert erpm == round(3.0 * 4614) and servo == 0.15  # 3 m/s; servo clamp
    assert r.steering == pytest.approx((0.15 - 0.5304) / -1.2135, abs=1e-3)
    car.step(-10.0, -1.0)
    assert emu.vesc.commands({"SET_RPM"})[-1][2] == -4614  # reverse limit 1 m/s
    assert emu.vesc.commands({"SET_SERVO_POS"})[-1][2] == 0.85
    t = time.monotonic()
    car.step(math.nan, 0.0)
    assert len(emu.vesc.commands({"SET_RPM"})) == 2 and brakes_after(emu, t)
    assert car.nonfinite_commands == 1
    car.step(0.0, math.inf)
    assert car.nonfinite_commands == 2 and len(emu.vesc.commands({"SET_RPM"})) == 2


def test_watchdog_brakes_within_two_control_periods_when_the_learner_stalls(rig):
    emu, car = rig
    car.start(0)
    # when the host sent each command (the emulator's arrival times lag by however late its
    # thread gets to read them on a loaded machine)
    from hardware import vesc
    sent = _logged_sends(car)
    latencies = []
    for _ in range(5):
        for _ in range(5):
            car.step(1.0, 0.0)
        time.sleep(0.15)  # the learner stalls
        last_rpm = [t for t, c in sent if c == vesc.SET_RPM][-1]
        brakes = [t for t, c in sent if c == vesc.SET_CURRENT_BRAKE and t > last_rpm]
        latencies.append(brakes[0] - last_rpm)
        assert np.diff(brakes).max() < 0.1  # and keeps braking every period
        assert brakes_after(emu, last_rpm)  # which reached the VESC
    print(f"watchdog brake latency after the last command: "
          f"{1e3 * min(latencies):.1f}-{1e3 * max(latencies):.1f} ms")
    assert max(latencies) < 2 * PERIOD
    assert min(latencies) >= 1.5 * PERIOD - 0.001  # not before the configured 1.5 periods
    assert car.info()["watchdog_trips"] == 5 and car.info()["loop_overruns"] >= 4


def test_hold_brakes_to_a_standstill_and_resume_reads_afresh(rig):
    emu, car = rig
    car.start(0)
    for _ in range(100):  # the emulated physics runs in real time, slower on a loaded machine
        car.step(1.5, 0.0)
        if emu.car.speed > 1.0:
            break
    assert emu.car.speed > 1.0
    car.hold()
    assert emu.car.wait_still(0.01) == pytest.approx(0.0, abs=0.01) and not emu.car.timed_out
    r = car.resume()
    assert r.speed == 0.0
    assert car.step(1.0, 0.0).speed >= 0.0 and emu.vesc.commands({"SET_RPM"})[-1][2] == 4614


def test_close_brakes_until_the_wheels_stop(rig):
    emu, car = rig
    car.start(0)
    for _ in range(20):
        car.step(2.0, 0.0)
    assert emu.car.speed > 1.5
    car.close()
    assert abs(emu.car.speed) < 0.06
    assert emu.vesc.commands()[-1][1] == "SET_CURRENT_BRAKE"
    car.close()  # idempotent
    for _ in range(100):  # the emulator's thread reads the QT when it gets the CPU
        if list(emu.ust.commands)[-1] == b"QT":
            break
        time.sleep(0.01)
    assert b"QT" == list(emu.ust.commands)[-1]


@pytest.mark.parametrize("rig", [{"layout": 73}], indirect=True)
def test_old_firmware_values_layout(rig):
    emu, car = rig
    car.start(0)
    for _ in range(15):
        r = car.step(1.0, 0.0)
    assert r.speed > 0.5


def _drive_until_fault(car, steps=100):
    t = time.monotonic()
    with pytest.raises(CarFault) as e:
        for _ in range(steps):
            car.step(1.0, 0.0)
    return e.value, time.monotonic() - t


@pytest.mark.parametrize("fault, kind, text, limits", [
    ("kill_lidar", DeviceLost, "LiDAR", {}),
    ("stall_lidar", SensorFault, "stale LiDAR scan", {"scan_timeout": 0.1}),  # the default
    ("corrupt_vesc", SensorFault, "failed their CRC", {}),
    ("mute_vesc", SensorFault, "no fresh VESC values", {"sensor_timeout": 0.1}),
    ("freeze_imu", SensorFault, "dead IMU", {}),
    ("mute_imu", SensorFault, "no fresh IMU data", {"sensor_timeout": 0.1}),
    ("nan_imu", SensorFault, "dead IMU", {}),
])
def test_bad_data_or_a_lost_lidar_stops_the_car_with_a_clear_error(fault, kind, text, limits):
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    car = envs.real.make_real_car(config(emu, imu_frozen_ticks=10, stop_timeout=0.3, **limits),
                                  envs.EnvConfig())
    try:
        car.start(0)
        for _ in range(12):
            car.step(1.5, 0.0)
        t = time.monotonic()
        {"kill_lidar": emu.ust.kill, "stall_lidar": lambda: setattr(emu.ust, "stall", True),
         "corrupt_vesc": lambda: setattr(emu.vesc, "corrupt_next", 10 ** 6),
         "mute_vesc": lambda: setattr(emu.vesc, "mute", True),
         "freeze_imu": lambda: setattr(emu.vesc, "freeze_imu", True),
         "mute_imu": lambda: emu.vesc.ignore.add("GET_IMU_DATA"),
         "nan_imu": lambda: setattr(emu.vesc, "nan_imu", True)}[fault]()
        steps = []
        step = car.step
        car.step = lambda *a: (steps.append(1), step(*a))[1]
        err, took = _drive_until_fault(car)
        car.step = step
        assert isinstance(err, kind) and text in str(err), str(err)
        assert isinstance(err, envs.RealCarUnavailable)  # what the scripts catch
        msg = str(err)
        if fault == "stall_lidar":  # its age and limit in ms
            age = re.fullmatch(r"stale LiDAR scan: the newest is (\d+) ms old \(limit 100 ms\)", msg)
            assert age and 100 <= int(age.group(1)) < 1000, msg  # over 100 ms, rounded
        if fault == "mute_vesc":
            age = re.fullmatch(r"no fresh VESC values \(GET_VALUES\) from the VESC on \S+ for "
                               r"(\d+) ms", msg)
            assert age and 100 <= int(age.group(1)) < 1000, msg  # over 100 ms, rounded
        if fault == "kill_lidar":  # the reader's reconnects failed: a lost device, not a stale
            # scan (the client reports it at once, well before the scan would go stale)
            assert re.fullmatch(rf"LiDAR at 127\.0\.0\.1:{emu.ust.port} lost \(.*"
                                rf"reconnect 3/3: .*\)", msg), msg
        if fault == "mute_imu":
            age = re.fullmatch(r"no fresh IMU data \(dead IMU\?\) from the VESC on \S+ for "
                               r"(\d+) ms", msg)
            assert age and 100 <= int(age.group(1)) < 1000, msg  # over 100 ms, rounded
        if fault == "nan_imu":  # acc_x and gyro_z were NaN: the sample as the VESC sent it
            assert re.fullmatch(r"dead IMU: non-finite IMU data \(nan, \S+, \S+, \S+, \S+, "
                                r"nan\)", msg), msg
        if fault == "freeze_imu":  # 10 identical readings after the first frozen one
            assert msg == "dead IMU: identical IMU data for 10 readings"
            assert 10 <= len(steps) <= 13
        assert took < 1.0
        time.sleep(0.05)  # let the emulator log what arrived
        brakes = brakes_after(emu, t)
        assert brakes and brakes[0] - t < took + 0.05
        assert emu.car.wait_still(0.05) == pytest.approx(0.0, abs=0.05)  # stopped, not coasting
        with pytest.raises(CarFault):  # and it stays stopped
            car.step(1.0, 0.0)
    finally:
        car.close()
        emu.close()


def test_an_unplugged_vesc_is_a_lost_device():
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    car = envs.real.make_real_car(config(emu), envs.EnvConfig())
    try:
        car.start(0)
        for _ in range(10):
            car.step(1.0, 0.0)
        emu.vesc.unplug()
        err, took = _drive_until_fault(car)
        assert isinstance(err, DeviceLost) and "VESC" in str(err) and took < 0.2
        time.sleep(0.3)  # the watchdog keeps trying to brake the dead VESC meanwhile
        with pytest.raises(DeviceLost) as again:
            car.step(1.0, 0.0)
        assert str(again.value) == str(err)  # the first loss, recorded once
        frames = len(traceback.extract_tb(again.value.__traceback__))
        with pytest.raises(DeviceLost) as third:
            car.step(1.0, 0.0)
        # not grown by each raise (a stored exception re-raised as is collects every raise's
        # frames; compared, not counted, so a tracer's extra frames do not matter)
        assert len(traceback.extract_tb(third.value.__traceback__)) == frames, \
            traceback.format_exception(third.value)
        assert again.value.__suppress_context__  # no chain of contexts either
    finally:
        car.close()
        emu.close()


def test_a_vesc_write_timeout_only_when_the_port_takes_no_bytes(monkeypatch):
    from hardware import vesc
    master, slave = os.openpty()
    tty.setraw(slave)
    lost = []
    port = vesc.VescSerial(os.ttyname(slave), write_timeout=0.05, on_error=lost.append)
    try:
        write = os.write

        def descheduled_write(fd, data):  # a loaded machine: 100 ms before the write runs
            time.sleep(0.1)
            return write(fd, data)

        monkeypatch.setattr(os, "write", descheduled_write)
        port.send(vesc.set_current_brake(20.0))  # the bytes went out: not a lost device
        monkeypatch.setattr(os, "write", write)
        assert os.read(master, 100) == vesc.set_current_brake(20.0) and not lost
        t = time.monotonic()
        with pytest.raises(DeviceLost, match="write timed out"):  # nobody reads the pty
            for _ in range(1000):
                port.send(bytes(1000))
        assert time.monotonic() - t < 1.0 and len(lost) == 1
        for _ in range(3):  # later sends: the same loss, reported once, a short traceback
            with pytest.raises(DeviceLost, match="write timed out") as e:
                port.send(b"x")
            assert len(traceback.extract_tb(e.value.__traceback__)) == 2 and len(lost) == 1
    finally:
        port.close()
        os.close(master)
        os.close(slave)


def test_connecting_to_missing_or_silent_devices_gives_clear_errors(tmp_path):
    with pytest.raises(RealCarUnavailable, match="cannot open the VESC serial port"):
        envs.real.make_real_car(envs.RealCarConfig(port=str(tmp_path / "ttyACM9")), None)
    master, slave = os.openpty()  # a serial port where nothing answers
    try:
        t = time.monotonic()
        with pytest.raises(RealCarUnavailable, match="no VESC answers"):
            envs.real.make_real_car(envs.RealCarConfig(port=os.ttyname(slave),
                                                       connect_timeout=0.3), None)
        assert time.monotonic() - t < 1.0
    finally:
        os.close(master)
        os.close(slave)
    emu = Emulators()
    try:
        emu.ust.kill()
        with pytest.raises(RealCarUnavailable, match="no UST-20LX"):
            envs.real.make_real_car(config(emu, connect_timeout=0.3), None)
        assert emu.vesc.commands()[-1][1] == "SET_CURRENT_BRAKE"
    finally:
        emu.close()
    with pytest.raises(ValueError, match="EnvConfig.speed_max .* --real-car.speed-limit"):
        envs.real.make_real_car(envs.RealCarConfig(port="/dev/null", speed_limit=2.0),
                                envs.EnvConfig())
    with pytest.raises(ValueError, match="--real-car.servo-min"):
        envs.RealCarConfig(servo_min=0.9).validate()
    with pytest.raises(ValueError, match="--real-car.odometry-sign"):
        envs.RealCarConfig(odometry_sign=0.5).validate()


DRIVER = textwrap.dedent("""
    import sys, time
    import envs
    cfg = envs.RealCarConfig(port=sys.argv[1], lidar_host="127.0.0.1", lidar_port=int(sys.argv[2]),
                             gamepad=sys.argv[4], scan_timeout=0.5, sensor_timeout=0.5)
    car = envs.real.make_real_car(cfg, envs.EnvConfig())
    car.start(0)
    print("driving", flush=True)
    try:
        while True:
            car.step(1.5, 0.1)
            if sys.argv[3] == "raise" and car.ticks == 30:
                raise RuntimeError("the learner crashed")
    except KeyboardInterrupt as e:
        print(f"interrupted: {e}", flush=True)
        car.close()
""")


@pytest.mark.parametrize("how", ["sigterm", "sigint", "sigint-ignored", "raise"])
def test_signals_and_an_unhandled_exception_stop_the_car(how, tmp_path):
    """sigint-ignored: the driver started as a script starts a command with & (SIGINT
    ignored): the car still stops on it."""
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    try:
        script = tmp_path / "driver.py"
        script.write_text(DRIVER)
        proc = subprocess.Popen([sys.executable, str(script), emu.vesc.port, str(emu.ust.port),
                                 how, emu.gamepad.port], cwd=tmp_path,
                                env={**os.environ, "PYTHONPATH": ROOT},
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(
                                    signal.SIGINT, signal.SIG_IGN if how == "sigint-ignored"
                                    else signal.SIG_DFL))
        assert proc.stdout.readline().strip() == "driving"
        time.sleep(0.4)
        moving = emu.car.speed
        t = time.monotonic()
        if how != "raise":
            proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert moving > 0.3
        brakes = brakes_after(emu, t if how != "raise" else 0)
        assert brakes, err
        if how != "raise":
            assert "interrupted" in out and proc.returncode == 0, err
            assert how == "sigint" or f"{how.split('-')[0].upper()} received" in out
            print(f"{how}: first brake {1e3 * (brakes[0] - t):.0f} ms after the signal")
            assert brakes[0] - t < 2 * PERIOD
        else:
            assert "the learner crashed" in err and proc.returncode == 1  # atexit stopped it
        time.sleep(0.2)  # let the emulator log what arrived
        assert emu.vesc.commands()[-1][1] == "SET_CURRENT_BRAKE"
        assert abs(emu.car.wait_still(0.06)) < 0.06
    finally:
        emu.close()


def test_the_drivers_do_not_import_the_env_layer():
    # hardware/ sits below envs/: importing every driver must load no envs module
    code = ("import sys, hardware.car, hardware.vesc, hardware.hokuyo, hardware.types; "
            "print(sorted(m for m in sys.modules if m == 'envs' or m.startswith('envs.')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    assert envs.Reading is envs.mdp.Reading is __import__("hardware.types").types.Reading


def test_the_lidar_client_ages_scans_by_the_sensor_timestamp():
    client = hokuyo_client()
    # scans every 25 ms, arriving 2-4 ms after they were taken (sensor clock = host - 100 s)
    for k in range(10):
        taken = client._taken((k * 25) % (1 << 24), 100.0 + k * 0.025 + 0.002 + 0.002 * (k % 2))
    # the least delay (2 ms) is the clock offset, plus the drift allowance since (27 us)
    assert taken == pytest.approx(100.0 + 9 * 0.025 + 0.002 + 0.027e-3, abs=1e-9)
    # the process was stopped 4.5 s: the 180 scans taken meanwhile are read within 50 ms
    # after it resumes, and are as old as their stamps say, not as fresh as their arrival
    last = 100.0 + 9 * 0.025
    ages = []
    for k in range(10, 190):
        stamp = k * 25
        arrival = last + 4.5 + (k - 10) * 0.05 / 180
        ages.append(arrival - client._taken(stamp, arrival))
    # truly 4.475 s old (taken 25 ms after the last prompt one, read 4.5 s after it), less the
    # 2 ms least delay inside the offset, the 27 us allowance before and the 1000 ppm drift
    # allowance over the 4.496 s since the last arrival
    assert ages[0] == pytest.approx(4.475 - 0.002 - 0.027e-3 - 4.496e-3, abs=1e-9)
    assert ages[0] > ages[-1] > 0.03  # even the newest queued one is no live scan
    # the 24-bit millisecond counter wraps: no jump in the host times
    client._clock = None
    t1 = client._taken((1 << 24) - 10, 50.0)
    t2 = client._taken(15, 50.025)
    assert t2 - t1 == pytest.approx(0.025, abs=1e-9)


def hokuyo_client():
    from hardware import hokuyo
    return hokuyo.HokuyoClient("127.0.0.1", 1)


FROZEN = textwrap.dedent("""
    import os, signal, sys, time, warnings
    import envs
    from hardware import vesc
    cfg = envs.RealCarConfig(port=sys.argv[1], lidar_host="127.0.0.1", lidar_port=int(sys.argv[2]),
                             gamepad=sys.argv[4], scan_timeout=0.5, sensor_timeout=0.5,
                             pause_periods=10)
    car = envs.real.make_real_car(cfg, envs.EnvConfig())
    where = sys.argv[3]

    stopped = []

    def stop_here():  # once
        if not stopped:
            stopped.append(print("stopping", flush=True))
            os.kill(os.getpid(), signal.SIGSTOP)

    if where == "before_write":  # the command is computed, the process stops before the send
        clamp = car._clamp
        car._clamp = lambda *a: (stop_here() if car.ticks == 30 else None, clamp(*a))[1]
    elif where == "in_write":  # stops between the last clock check and the write
        send = car.vesc.send
        car.vesc.send = lambda d: (stop_here() if car.ticks == 30 and vesc.set_rpm(6921) in d
                                   else None, send(d))[1]
    elif where == "waiting":  # the command went out; stops while waiting for the tick
        wait = car.vesc.wait
        car.vesc.wait = lambda *a: (stop_here() if car.ticks == 30 else None, wait(*a))[1]
    car.start(0)
    print("driving", flush=True)
    warnings.simplefilter("ignore")
    for k in range(2000):
        r = car.step(1.5, 0.0)
        if r.held:
            age = time.monotonic() - car.lidar.latest()[1]
            print(f"held {r.speed:.3f} {age:.3f} {car.pauses} {r.held}", flush=True)
            break
        if where == "between" and car.ticks == 30:
            stop_here()
    car.close()
""")


@pytest.mark.parametrize("where", ["between", "before_write", "in_write", "waiting",
                                   "external"])
def test_a_frozen_process_does_not_drive_on(where, tmp_path):
    # the old 1.5 m arena: driving on during the freeze, the car reaches the wall and stops there,
    # so a reading from after the freeze tells itself apart from the queued ones by its speed
    emu = Emulators(envs.EnvConfig(wall_radius=1.5))
    emu.gamepad.press(DEADMAN)
    try:
        script = tmp_path / "frozen.py"
        script.write_text(FROZEN)
        proc = subprocess.Popen([sys.executable, str(script), emu.vesc.port, str(emu.ust.port),
                                 where, emu.gamepad.port], cwd=tmp_path,
                                env={**os.environ, "PYTHONPATH": ROOT},
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "driving", proc.stderr.read()
        if where == "external":  # at whatever point of a step it happens to be
            deadline = time.monotonic() + 20
            while emu.car.speed < 1.0 and time.monotonic() < deadline:
                time.sleep(0.01)
            proc.send_signal(signal.SIGSTOP)
        else:
            assert proc.stdout.readline().strip() == "stopping", proc.stderr.read()
        _wait_for(lambda: _state(proc.pid) == "T", 10.0, poll=0.005)  # really stopped
        stopped_at = time.monotonic()
        moving = emu.car.speed
        time.sleep(1.5)  # past the firmware's 1 s timeout: the car coasted to a stop
        assert emu.car.timed_out
        t = time.monotonic()
        proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        held = out.split("held ", 1)[1].split()
        speed, age, pauses = float(held[0]), float(held[1]), int(held[2])
        assert "the control loop paused for" in out and pauses == 1, out
        rpm_after = [e for e in emu.vesc.commands({"SET_RPM"}) if e[0] > t]
        if where == "in_write":  # the one write under way goes out, and a brake right after
            assert len(rpm_after) <= 1
            if rpm_after:
                after = [e for e in emu.vesc.commands() if e[0] >= rpm_after[0][0]]
                nxt = next(e for e in after if e[1] in ("SET_RPM", "SET_CURRENT_BRAKE"))
                assert nxt[1] == "SET_CURRENT_BRAKE" or len(after) > 1
                brake = next(e for e in after if e[1] == "SET_CURRENT_BRAKE")
                assert brake[0] - rpm_after[0][0] < 0.05
        else:  # nothing computed before the freeze reaches the motor after it
            assert rpm_after == [], rpm_after
        assert brakes_after(emu, t)
        # the reading that ended the episode is from after the freeze: the car stands still
        # (it was moving before) and its scan is live, not one of those queued meanwhile
        assert moving > 0.5 and abs(speed) < 0.05 and age < 0.3, (moving, speed, age)
        print(f"{where}: stopped {t - stopped_at:.2f} s, first brake after SIGCONT "
              f"{1e3 * (brakes_after(emu, t)[0] - t):.1f} ms, scan age {1e3 * age:.0f} ms")
    finally:
        emu.close()


def _state(pid):
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


class HeldAt:
    """The simulated car, but the reading of chosen steps says the car stopped itself."""

    def __init__(self, held_steps):
        self.sim = envs.SimCar(envs.EnvConfig(lidar_noise=0.0))
        self.held_steps, self.steps, self.calls = set(held_steps), 0, []

    def start(self, seed):
        return self.sim.start(seed)

    def step(self, speed, steering):
        self.steps += 1
        r = self.sim.step(speed, steering)
        if self.steps in self.held_steps:
            r.held = "the deadman was released"
        return r

    def hold(self):
        self.calls.append("hold")
        self.sim.hold()

    def resume(self):
        self.calls.append("resume")
        return self.sim.resume()

    def close(self):
        self.sim.close()

    def info(self):
        return self.sim.info()


def test_a_held_reading_ends_the_episode_truncated_not_as_a_collision():
    cfg = envs.EnvConfig(lidar_noise=0.0)
    probe = envs.mdp.ResetFreeEnv(HeldAt(()), cfg, envs.base_policy(cfg), envs.indicator(cfg))
    probe.reset(seed=0)
    hit = next(k for k in range(1, 500) if probe.step(np.array([3.0, 0.0]))[2])
    # the same run, but the step that hits the wall, and the first step of the reset after it,
    # say the car stopped itself
    car = HeldAt({hit, hit + 1})
    env = envs.mdp.ResetFreeEnv(car, cfg, envs.base_policy(cfg), envs.indicator(cfg))
    env.reset(seed=0)
    for k in range(1, hit + 1):
        _, _, terminated, truncated, info = env.step(np.array([3.0, 0.0]))
        assert not terminated and (truncated == (k == hit))
    assert env.collision and info["held"] == "the deadman was released"
    assert car.calls == ["hold"]
    _, info = env.reset()  # resume, the held reset step, resume again, then drive out
    assert car.calls == ["hold", "resume", "resume"] and info["reset_steps"] > 1
    assert not env.collision


# --- the deadman gamepad ---
def test_joystick_event_codec_known_bytes():
    from hardware import gamepad
    # struct js_event on a little-endian machine: u32 time, s16 value, u8 type, u8 number
    assert gamepad.encode_event(1000, 1, gamepad.BUTTON, 5) == bytes.fromhex("e803000001000105")
    assert gamepad.encode_event(7, -32767, gamepad.AXIS, 1) == bytes.fromhex("0700000001800201")
    data = bytes.fromhex("e803000001008105") + bytes.fromhex("0700000001800201") + b"\x01\x02"
    events, rest = gamepad.decode_events(data)
    # the INIT flag (0x80) is stripped; an incomplete event is left for the next read
    assert events == [(1000, 1, gamepad.BUTTON, 5), (7, -32767, gamepad.AXIS, 1)]
    assert rest == b"\x01\x02"


@pytest.fixture
def sent(rig):
    """When the host sent each VESC command (id), by wrapping the serial port's send."""
    return _logged_sends(rig[1])


def test_releasing_the_deadman_brakes_within_a_period_and_ends_the_episode(rig, sent):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    latencies = []
    for _ in range(5):
        for _ in range(10):
            r = car.step(1.0, 0.0)
            assert not r.held
        t = emu.gamepad.release(DEADMAN)  # the learner is somewhere inside its next step
        _wait_for(lambda: [x for x, c in sent if c == vesc.SET_CURRENT_BRAKE and x > t])
        latencies.append(min(x for x, c in sent if c == vesc.SET_CURRENT_BRAKE and x > t) - t)
        r = car.step(1.0, 0.0)  # the command of this step never goes out
        assert r.held == f"the deadman (button {DEADMAN}) was released"
        assert not [x for x, c in sent if c == vesc.SET_RPM and x > t]
        waiting = threading.Thread(target=car.resume)
        waiting.start()
        time.sleep(0.2)
        assert waiting.is_alive()  # resume waits for the deadman, the car braked meanwhile
        assert np.diff([x for x, c in sent if c == vesc.SET_CURRENT_BRAKE and x > t]).max() < 0.1
        emu.gamepad.press(DEADMAN)
        waiting.join(timeout=2)
        assert not waiting.is_alive()
    print(f"deadman released -> brake sent after {1e3 * min(latencies):.1f}-"
          f"{1e3 * max(latencies):.1f} ms")
    assert np.median(latencies) < PERIOD and max(latencies) < 2 * PERIOD
    assert car.step(1.0, 0.0).held == ""  # drives again


def test_the_takeover_button_hands_the_car_to_the_sticks(rig, sent):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    emu.gamepad.move(1, -0.5)        # left stick half up: 1 m/s forward
    emu.gamepad.move(3, -0.5)        # right stick half left: 0.17 rad, left
    t = emu.gamepad.press(TAKEOVER)
    _wait_for(lambda: car.info()["interventions"] != 0)  # the gamepad's thread read the press
    r = car.step(3.0, 0.0)           # the learner's command is dropped
    assert r.held == f"takeover: the operator drives (button {TAKEOVER})"
    t1, steps1 = time.monotonic(), car.manual_steps
    time.sleep(0.3)
    t2, steps2 = time.monotonic(), car.manual_steps
    manual = [e for e in emu.vesc.commands({"SET_RPM", "SET_SERVO_POS"}) if e[0] > t]
    rpm = [v for _, name, v in manual if name == "SET_RPM"]
    servo = [v for _, name, v in manual if name == "SET_SERVO_POS"]
    assert len(rpm) >= 5 and set(rpm) == {4614}  # every period, from the watchdog thread
    assert set(servo) == {round(-1.2135 * 0.17 + 0.5304, 3)}
    # one manual step per command sent (at most one a period), and no brake between them
    assert 5 <= steps2 - steps1 <= (t2 - t1) / PERIOD + 2
    assert not [x for x in brakes_after(emu, t1 + 0.05) if x < t2]
    emu.gamepad.move(1, -1.0)        # full stick, 2 m/s ...
    car.cfg.manual_speed = 5.0       # ... or more: clamped like every command (3 m/s)
    time.sleep(0.1)
    assert emu.vesc.commands({"SET_RPM"})[-1][2] == round(3.0 * 4614)
    info = car.info()
    assert info["interventions"] == 1 and info["manual_steps"] >= 15
    resumed = []
    waiting = threading.Thread(target=lambda: resumed.append(car.resume()))
    waiting.start()
    time.sleep(0.1)
    assert waiting.is_alive()        # the learner waits while the operator drives
    t = emu.gamepad.release(TAKEOVER)
    time.sleep(0.1)
    assert brakes_after(emu, t)      # letting go of the sticks' button brakes
    waiting.join(timeout=2)
    assert not waiting.is_alive()    # the deadman is still held: the learner goes on
    # the episode starts where the operator left the wheels: the sticks' last steering
    assert resumed[0].steering == pytest.approx(0.17, abs=2e-3)
    assert not car.step(1.0, 0.0).held and car.info()["interventions"] == 1
    car.hold()                       # the learner updates; the sticks are still deflected
    t = time.monotonic()
    time.sleep(0.2)
    assert not [e for e in emu.vesc.commands({"SET_RPM"}) if e[0] > t]  # braked, not driven
    assert len(brakes_after(emu, t)) >= 5
    emu.gamepad.press(TAKEOVER)      # a second takeover is a second intervention
    _wait_for(lambda: car.info()["interventions"] >= 2)
    emu.gamepad.release(TAKEOVER)


def _operator_drives(emu, car):
    """Start the car and hand it to the sticks: takeover held, 1.5 m/s forward, until the car
    goes faster than 1 m/s."""
    car.start(0)
    emu.gamepad.move(1, -0.75)
    emu.gamepad.press(TAKEOVER)
    _wait_for(lambda: emu.car.speed >= 1.0, 5.0, poll=0.01)


def test_closing_during_a_takeover_brakes_whatever_the_sticks_say(rig):
    emu, car = rig
    _operator_drives(emu, car)
    from hardware import vesc
    sent = _logged_sends(car)
    t = time.monotonic()
    car.close()                      # the operator still holds the button and the stick
    assert abs(emu.car.speed) < 0.06
    # at most the one the watchdog was already sending when close() began
    assert len([x for x, c in sent if c == vesc.SET_RPM and x > t]) <= 1


def test_a_gamepad_that_disappears_stops_the_car(rig):
    emu, car = rig
    car.start(0)
    for _ in range(10):
        car.step(1.0, 0.0)
    t = time.monotonic()
    emu.gamepad.unplug()
    err, took = _drive_until_fault(car)
    assert isinstance(err, DeviceLost) and "gamepad" in str(err) and took < 0.5, str(err)
    time.sleep(0.3)
    assert brakes_after(emu, t) and emu.car.speed == pytest.approx(0.0, abs=0.05)


def test_no_gamepad_is_a_clear_error_unless_the_deadman_is_turned_off(tmp_path, capsys):
    emu = Emulators()
    try:
        with pytest.raises(RealCarUnavailable, match="cannot open the gamepad .*js9.* "
                                                     "--real-car.no-deadman"):
            envs.real.make_real_car(config(emu, gamepad=str(tmp_path / "js9")), None)
        car = envs.real.make_real_car(config(emu, deadman=False), None)
        try:
            assert "--real-car.no-deadman: no deadman gamepad" in capsys.readouterr().out
            car.start(0)
            assert not car.step(1.0, 0.0).held  # a bench run drives without a gamepad
        finally:
            car.close()
    finally:
        emu.close()


def test_resume_takes_the_devices_from_the_command_line_and_notes_what_it_ignores(capsys):
    from dataclasses import dataclass, field

    @dataclass
    class Args:  # the shape of the scripts' Args
        seed: int = 1
        total_episodes: int = 200
        save_model: bool = True
        env: envs.EnvConfig = field(default_factory=envs.EnvConfig)
        real_car: envs.RealCarConfig = field(default_factory=envs.RealCarConfig)

    saved = Args(seed=3, total_episodes=10, env=envs.EnvConfig(mu=0.8),
                 real_car=envs.RealCarConfig(port="/dev/ttyACM0", lidar_port=10940,
                                             speed_limit=2.5))
    argv = ["--resume", "ck.pt", "--total-episodes", "20", "--real-car.port", "/dev/ttyACM1",
            "--real_car.lidar-port=10941", "--real-car.no-deadman", "--seed", "4",
            "--env.mu", "0.8", "--env.max-episode-steps=300", "--no-save-model"]
    cli = Args(seed=4, total_episodes=20, save_model=False,
               env=envs.EnvConfig(mu=0.8, max_episode_steps=300),
               real_car=envs.RealCarConfig(port="/dev/ttyACM1", lidar_port=10941,
                                           deadman=False))
    out = envs.real.resume_settings(saved, cli, ("total_episodes",), argv)
    assert out.total_episodes == 20 and out.seed == 3 and out.env == saved.env
    car = out.real_car  # the devices given, the rest of the car as saved
    assert (car.port, car.lidar_port, car.deadman) == ("/dev/ttyACM1", 10941, False)
    assert car.speed_limit == 2.5 and car.lidar_host == "192.168.0.10"
    notes = capsys.readouterr().out.splitlines()
    # one line per flag given whose value the checkpoint overrides (--env.mu is the same)
    assert notes == [
        "note: --seed 4 is ignored on --resume: the run keeps 3 from its checkpoint",
        "note: --save-model False is ignored on --resume: the run keeps True from its checkpoint",
        "note: --env.max-episode-steps 300 is ignored on --resume: the run keeps 500 from its "
        "checkpoint"]


def test_a_pause_between_steps_brakes_drops_the_stale_command_and_ends_the_episode(rig, capsys):
    """In process (the frozen-process tests run a child): the learner stops between two
    steps for longer than the pause limit (25 periods in these tests); the next step sends no
    drive command, brakes, and returns a fresh reading marked held with the reason; the step
    after it drives again."""
    from hardware import vesc
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    sent = _logged_sends(car)
    time.sleep(0.5 + 0.3)  # past the 0.5 s limit
    t = time.monotonic()
    r = car.step(1.0, 0.0)
    assert r.held.startswith("the control loop paused for ") and "(limit 0.50 s;" in r.held
    assert float(r.held.split()[5]) >= 0.8
    assert not [s for s, c in sent if c == vesc.SET_RPM]  # the stale command was dropped
    assert [s for s, c in sent if c == vesc.SET_CURRENT_BRAKE and s >= t]
    assert car.pauses == 1 and car.info()["pauses"] == 1
    assert f"car braked, episode ended: {r.held}" in capsys.readouterr().out
    again = car.step(1.0, 0.0)
    assert not again.held and [s for s, c in sent if c == vesc.SET_RPM]
    assert car.pauses == 1
    time.sleep(0.8)  # a second pause counts on
    assert car.step(1.0, 0.0).held and car.info()["pauses"] == 2


def test_the_sigterm_handler_marks_the_command_stale_and_unwinds(rig):
    """The handler itself (a child process gets the real signal in
    test_signals_and_an_unhandled_exception_stop_the_car): it raises Terminated, and the
    watchdog brakes within two periods of the last command, as after a stall."""
    from hardware import vesc
    from hardware.car import Terminated
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    sent = _logged_sends(car)
    t = time.monotonic()  # within a period of the last command
    with pytest.raises(Terminated, match="^SIGTERM received: stopping the car$"):
        car._on_sigterm(signal.SIGTERM, None)
    time.sleep(0.1)
    brakes = [s for s, c in sent if c == vesc.SET_CURRENT_BRAKE and s > t]
    assert brakes and brakes[0] - t < 2 * PERIOD
    assert car.info()["watchdog_trips"] == 0  # a hold asked for, not a stall


def test_info_reports_the_loop_statistics(rig):
    emu, car = rig
    fresh = type(car)(car.cfg)  # not connected: no devices, no ticks
    assert fresh.info() == {"loop_jitter_ms": 0.0, "loop_jitter_max_ms": 0.0,
                            "loop_overruns": 0, "watchdog_trips": 0, "scan_age_ms": pytest.approx(
                                math.nan, nan_ok=True), "pauses": 0, "interventions": 0,
                            "manual_steps": 0, "vesc_crc_errors": 0, "lidar_errors": 0}
    car.start(0)
    for _ in range(10):
        car.step(1.0, 0.0)
    time.sleep(0.15)  # one stall: a watchdog trip
    car.step(1.0, 0.0)
    i = car.info()
    assert car.ticks == 11 and i["watchdog_trips"] == 1
    assert i["loop_jitter_ms"] == pytest.approx(1e3 * car._jitter_sum / 11)
    assert 0 <= i["loop_jitter_ms"] <= i["loop_jitter_max_ms"] < 20
    assert i["loop_jitter_max_ms"] == pytest.approx(1e3 * car._jitter_max)
    assert 0 < i["scan_age_ms"] < 500  # the scan of the last reading, in ms
    assert i["scan_age_ms"] == pytest.approx(1e3 * car._scan_age)
    assert i["loop_overruns"] == car.overruns >= 1  # the stalled step missed its tick
    assert (i["pauses"], i["interventions"], i["manual_steps"]) == (0, 0, 0)
    assert i["vesc_crc_errors"] == car.vesc.decoder.crc_errors == 0
    assert i["lidar_errors"] == car.lidar.errors == 0


def _circle(car, steps=50):
    """A left circle at 1 m/s: at least ``steps`` readings, the last 10 at speed (the emulated
    physics runs in real time, slower on a loaded machine)."""
    car.start(0)
    r = [car.step(1.0, 0.3) for _ in range(steps)]
    while len(r) < 300 and not all(abs(x.speed - 1.0) < 0.05 for x in r[-10:]):
        r.append(car.step(1.0, 0.3))
    return r


@pytest.mark.parametrize("rig", [{}, {"yaw_rate_sign": -1.0, "accel_x_sign": -1.0,
                                      "accel_y_sign": -1.0, "lidar_upside_down": True}],
                         indirect=True)
def test_imu_readings_in_si_units_with_the_mounting_signs(rig):
    """A left circle at 1 m/s: the IMU's gyro (deg/s) and accelerations (g) read as rad/s and
    m/s^2, counter-clockwise and leftwards positive; each mounting sign flips its reading, and
    an upside-down LiDAR's scan is reversed (the inner wall, on the left, stays on the left)."""
    emu, car = rig
    flip = car.cfg.yaw_rate_sign
    drive = _circle(car)
    assert max(flip * x.accel_x for x in drive[:15]) > 1.0  # speeding up: forwards
    r = drive[-10:]
    v = np.mean([x.speed for x in r])
    yaw = flip * np.mean([x.yaw_rate for x in r])
    ay = flip * np.mean([x.accel_y for x in r])
    ax = flip * np.mean([x.accel_x for x in r])
    assert v == pytest.approx(1.0, abs=0.1)
    assert 0.3 < yaw < 1.0  # rad/s (a deg/s reading would be 57 times this)
    assert ay == pytest.approx(v * yaw, abs=0.25) and ay > 0.3  # m/s^2 (not g)
    assert abs(ax) < 0.3  # steady speed
    # the nearest return: the outer wall to the right at the start pose, the scan's
    # right-hand half (beams below 540) as mounted; reversed upside down
    scan = r[-1].scan
    assert (int(np.nanargmin(scan)) < 540) == (flip > 0)


@pytest.mark.parametrize("rig", [{"imu": False}], indirect=True)
def test_without_the_imu_the_rates_come_from_the_odometry(rig):
    """--real-car.no-imu: yaw rate v tan(steering) / wheelbase, longitudinal acceleration the
    change of the wheel speed over a period, lateral v times the yaw rate; no IMU request."""
    from hardware import vesc
    emu, car = rig
    sent = _logged_sends(car)
    first = car.start(0)  # at rest, wheels straight: no rate, no acceleration
    assert (first.speed, first.steering, first.yaw_rate, first.accel_x, first.accel_y) == (
        0.0, 0.0, 0.0, 0.0, 0.0)
    r = _circle(car, 30)
    for prev, x in zip(r[-10:-1], r[-9:]):
        assert x.yaw_rate == pytest.approx(x.speed * math.tan(x.steering) / 0.33)
        assert x.accel_x == pytest.approx((x.speed - prev.speed) / PERIOD)
        assert x.accel_y == pytest.approx(x.speed * x.yaw_rate)
    assert 0.5 < r[-1].yaw_rate < 1.2
    assert not [c for _, c in sent if c == vesc.GET_IMU_DATA]


def test_the_car_takes_sigterm_while_connected_and_gives_it_back():
    """In the main thread with SIGTERM at its default, connecting installs the car's handler
    and closing restores the default; a handler of the program's own is left alone. A closed
    car cannot be connected again."""
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    try:
        car = envs.real.make_real_car(config(emu), envs.EnvConfig())
        assert car.connected and signal.getsignal(signal.SIGTERM) == car._on_sigterm
        car.close()
        assert not car.connected and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        with pytest.raises(RealCarUnavailable, match="^the real car was closed; build a new env$"):
            car.connect()

        def own(signum, frame):
            pass

        signal.signal(signal.SIGTERM, own)
        car = envs.real.make_real_car(config(emu), envs.EnvConfig())
        assert signal.getsignal(signal.SIGTERM) is own
        car.close()
        assert signal.getsignal(signal.SIGTERM) is own
    finally:
        signal.signal(signal.SIGTERM, old)
        emu.close()


def test_close_at_rest_returns_at_once_and_resume_follows_the_deadman_within_a_tick(rig, capsys):
    """close() brakes only until the wheels read still (here at once, not its 1.5 s
    stop_timeout); resume() waits while the deadman is released, says so, and drives on within
    a period or two of the press."""
    emu, car = rig
    car.start(0)
    emu.gamepad.release(DEADMAN)
    deadline = time.monotonic() + 3.0  # the gamepad's thread reads the release when it runs
    while car.gamepad.button(DEADMAN) and time.monotonic() < deadline:
        time.sleep(0.01)
    done = {}
    waiter = threading.Thread(target=lambda: done.setdefault("t", (car.resume(),
                                                                   time.monotonic())))
    waiter.start()
    time.sleep(0.3)
    assert "t" not in done  # still waiting, braked
    pressed = emu.gamepad.press(DEADMAN)
    waiter.join(timeout=2.0)
    assert done["t"][1] - pressed < 0.2
    assert "waiting for the deadman: hold button 5 to drive (button 4 drives by hand)" \
        in capsys.readouterr().out
    t = time.monotonic()
    car.close()
    assert time.monotonic() - t < 0.5


@pytest.mark.parametrize("rig", [{"speed_to_erpm_offset": 50.0, "steering_to_servo_offset": 0.55,
                                  "odometry_sign": -1.0}], indirect=True)
def test_the_calibration_offsets_and_the_odometry_sign_reach_the_wire(rig):
    """The stock VESC calibration's offsets go into every command, and the odometry sign into
    the speed read back (a motor wired the other way round reads forward as negative)."""
    emu, car = rig
    first = car.start(0)
    assert first.steering == 0.0
    r = [car.step(1.0, 0.0) for _ in range(40)]
    rpm = {v for _, _, v in emu.vesc.commands({"SET_RPM"})}
    servo = {v for _, _, v in emu.vesc.commands({"SET_SERVO_POS"})}
    assert rpm == {4614 + 50} and servo == {0.55}
    assert r[-1].steering == pytest.approx(0.0, abs=1e-9)
    assert r[-1].speed == pytest.approx(-1.0, abs=0.1)  # 1 m/s forward, read with the sign


# --- the tick schedule, the pause checks, the counters, what connect passes on ---

def test_next_deadline_takes_the_first_tick_that_leaves_the_request_lead():
    from hardware.car import REQUEST_LEAD, next_deadline
    # binary-exact times (lead 0.125 s, period 0.5 s), so the boundaries are exact
    assert next_deadline(8.0, 8.0, 0.5, 0.125) == (8.5, False)
    assert next_deadline(8.0, 8.375, 0.5, 0.125) == (8.5, False)   # exactly the lead: in time
    assert next_deadline(8.0, 8.4375, 0.5, 0.125) == (9.0, True)   # too late to ask for 8.5
    assert next_deadline(8.0, 8.875, 0.5, 0.125) == (9.0, True)    # exactly the lead before 9.0
    assert next_deadline(8.0, 8.9375, 0.5, 0.125) == (9.5, True)   # ... and just past it
    assert next_deadline(8.0, 9.75, 0.5, 0.125) == (10.0, True)
    # the car's own lead and period: 3 ms before the 20 ms tick
    assert next_deadline(1.0, 1.0169, 0.02) == (1.02, False)
    tick, missed = next_deadline(1.0, 1.0175, 0.02)
    assert missed and tick == pytest.approx(1.04) and REQUEST_LEAD == 0.003


@pytest.mark.parametrize("rig", [{}, {"imu": False}], indirect=True)
def test_each_step_asks_the_vesc_before_its_tick_and_waits_for_the_replies_past_it(rig,
                                                                                  monkeypatch):
    from hardware import car as car_module
    from hardware import vesc
    emu, car = rig
    imu = car.cfg.imu
    if not imu:
        emu.vesc.ignore.add("GET_IMU_DATA")  # a VESC without an IMU never answers it
    sleeps, waits = [], []
    sleep_until, wait = car_module._sleep_until, car.vesc.wait

    def logged_sleep(t):
        sleeps.append(t)
        sleep_until(t)

    def logged_wait(ids, seq, timeout):
        waits.append((tuple(ids), time.monotonic() + timeout))
        return wait(ids, seq, timeout)

    monkeypatch.setattr(car_module, "_sleep_until", logged_sleep)
    car.vesc.wait = logged_wait
    car.start(0)
    asked = (vesc.GET_VALUES, vesc.GET_IMU_DATA) if imu else (vesc.GET_VALUES,)
    assert [w[0] for w in waits] == [asked]  # the fresh reading of start
    jitters = []
    for i in range(10):
        if i >= 5:
            time.sleep(0.05)  # the learner is late: this step cannot make its next tick
        before, sleeps[:], waits[:] = car.overruns, [], []
        r = car.step(1.0, 0.0)
        tick = car._tick
        # ask 3 ms before the tick, then read at the tick; replies may come until 4 ms after it
        assert sleeps == [tick - car_module.REQUEST_LEAD, tick]
        (ids, until), = waits
        assert ids == asked and until == pytest.approx(tick + car_module.REPLY_GRACE, abs=2e-3)
        assert car.overruns - before == (i >= 5)  # one overrun per late step, none otherwise
        jitters.append(r.stamp + car._t0 - tick)
    info = car.info()
    assert car.ticks == 10 and min(jitters) >= 0
    assert info["loop_jitter_ms"] == pytest.approx(1e3 * np.mean(jitters))
    assert info["loop_jitter_max_ms"] == pytest.approx(1e3 * max(jitters))
    # a step that ends an episode asks once more before its fresh reading
    waits[:] = []
    emu.gamepad.release(DEADMAN)
    _wait_for(lambda: car._hold_reason)
    t = time.monotonic()
    assert car.step(1.0, 0.0).held
    assert [w[0] for w in waits] == [asked, asked]
    assert time.monotonic() - t < 0.4  # it did not wait for a reply that never comes


def _stall(car, monkeypatch, where, seconds):
    """Stop the step once at ``where`` for ``seconds`` (what SIGSTOP or swap would do there)."""
    from hardware import vesc
    once = [True]

    def stop():
        if once[0]:
            once[0] = False
            time.sleep(seconds)

    if where == "before_write":  # after the command was computed, before it goes out
        may_drive = car._may_drive
        monkeypatch.setattr(car, "_may_drive", lambda: (stop(), may_drive())[1])
    elif where == "in_write":
        send = car.vesc.send

        def slow_send(data):
            send(data)
            if any(p[0] == vesc.SET_RPM for p in vesc.FrameDecoder().feed(data)):
                stop()
        car.vesc.send = slow_send
    elif where == "after_drive":  # between the write and the wait for the tick
        drive = car._drive
        monkeypatch.setattr(car, "_drive", lambda *a: (drive(*a), stop()))
    elif where == "waiting":  # while waiting for the VESC's replies
        wait = car.vesc.wait
        car.vesc.wait = lambda *a: (stop(), wait(*a))[1]


@pytest.mark.parametrize("where", ["before_write", "in_write", "after_drive", "waiting"])
def test_a_pause_inside_a_step_brakes_and_ends_the_episode_with_its_length(rig, where,
                                                                          monkeypatch):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    sent = _logged_sends(car)
    for n in (1, 2):  # a second pause is counted too
        _stall(car, monkeypatch, where, 0.6)  # limit: 25 periods, 0.5 s
        r = car.step(1.0, 0.0)
        gap = re.fullmatch(r"the control loop paused for (\d\.\d\d) s \(limit 0\.50 s; the "
                           r"process was stopped or stalled\)", r.held)
        assert gap and 0.55 <= float(gap.group(1)) < 1.5, r.held
        assert car.pauses == n and car.info()["pauses"] == n
        rpm = [t for t, c in sent if c == vesc.SET_RPM]
        brakes = [t for t, c in sent if c == vesc.SET_CURRENT_BRAKE]
        if where == "before_write":
            assert not rpm  # the stale command never went out
        else:  # it went out before the stop: a brake followed it
            assert rpm and brakes and max(brakes) > max(rpm)
        sent[:] = []
        car.resume()
    assert not car.step(1.0, 0.0).held  # and it drives on


@pytest.mark.parametrize("rig", [{"max_crc_errors": 5}], indirect=True)
def test_crc_failures_fault_at_the_limit_in_a_row_and_are_counted(rig):
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    emu.vesc.corrupt_next, emu.vesc.then_mute = 5, True  # 5 bad frames, then silence
    err, _ = _drive_until_fault(car, 30)
    # the 5th in a row faults (the silence would fault later, as no fresh values)
    assert str(err) == f"5 VESC frames in a row failed their CRC on {car.cfg.port}"
    assert car.info()["vesc_crc_errors"] == 5


def test_lidar_checksum_errors_are_counted(rig):
    emu, car = rig
    car.start(0)
    emu.ust.corrupt_next = 2  # two scans with a bad data-line checksum: dropped, counted
    for _ in range(20):
        car.step(1.0, 0.0)
    assert car.info()["lidar_errors"] == car.lidar.errors == 2


def test_a_broken_lidar_stream_brakes_ends_the_episode_and_the_next_starts_on_a_live_scan(rig):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    for _ in range(10):
        car.step(1.0, 0.0)
    sent = _logged_sends(car)
    t = time.monotonic()
    emu.ust.drop()  # the connection breaks; the sensor takes the client's reconnect
    for n in range(1, 26):
        r = car.step(1.0, 0.0)
        if r.held:
            break
    assert r.held.startswith("the LiDAR stream broke (") and r.held.endswith("); reconnecting")
    assert n <= 5, n  # the reader noticed within a few ticks
    rpm_after = [x for x, c in sent if c == vesc.SET_RPM and x > t]
    brakes = [x for x, c in sent if c == vesc.SET_CURRENT_BRAKE and x > t]
    # the steps before the reader noticed may have sent theirs; none went out after the brake
    assert brakes and len(rpm_after) <= n and min(brakes) > max(rpm_after, default=t)
    r = car.resume()
    assert car.lidar.reconnections == 1 and 1e3 * car._scan_age < 50  # a live scan
    for _ in range(5):
        assert not car.step(1.0, 0.0).held


def test_the_port_settings_reach_the_serial_port_and_the_watchdog_is_a_daemon():
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    car = envs.real.make_real_car(config(emu, baud=230400, write_timeout=0.07), None)
    try:
        assert car.vesc.ser.baudrate == 230400
        assert car.vesc.ser.write_timeout == 0.07 == car.vesc.write_timeout
        # a daemon, so that a script ending without close() still reaches atexit (which
        # closes the car); named for a reader of faulthandler or py-spy dumps
        assert car._watchdog.daemon and car._watchdog.name == "car-watchdog"
        assert car._watchdog.is_alive()
    finally:
        car.close()
        emu.close()
    assert not car._watchdog.is_alive()


def test_a_vesc_that_does_not_answer_a_request_or_a_lidar_without_scans_is_a_clear_error():
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    try:
        port = emu.vesc.port
        emu.vesc.ignore = {"GET_IMU_DATA"}  # firmware without an IMU
        with pytest.raises(RealCarUnavailable) as e:
            envs.real.make_real_car(config(emu, connect_timeout=0.3), None)
        assert str(e.value) == (f"the VESC on {port} does not answer GET_IMU_DATA (firmware "
                                f"6+ with an IMU; else --real-car.no-imu)")
        car = envs.real.make_real_car(config(emu, connect_timeout=0.3, imu=False), None)
        car.start(0)
        for _ in range(10):  # --real-car.no-imu drives it
            r = car.step(1.0, 0.0)
        assert not r.held and r.speed > 0
        car.close()
        emu.vesc.ignore = {"GET_VALUES", "GET_IMU_DATA"}
        with pytest.raises(RealCarUnavailable) as e:
            envs.real.make_real_car(config(emu, connect_timeout=0.3), None)
        assert str(e.value) == f"the VESC on {port} does not answer GET_VALUES"
        emu.vesc.ignore = set()
        emu.ust.stall = True
        with pytest.raises(RealCarUnavailable) as e:
            envs.real.make_real_car(config(emu, connect_timeout=0.3), None)
        assert str(e.value) == (f"the LiDAR at 127.0.0.1:{emu.ust.port} accepted MD but sent "
                                f"no scan within 0.3 s")
    finally:
        emu.close()


def test_a_lidar_that_never_answers_fails_within_the_connect_timeout():
    import socket
    silent = socket.socket()  # takes the connection (the kernel's backlog), answers nothing
    silent.bind(("127.0.0.1", 0))
    silent.listen(1)
    emu = Emulators()
    try:
        cfg = config(emu, connect_timeout=0.3)
        cfg.lidar_port = silent.getsockname()[1]
        t = time.monotonic()
        with pytest.raises(RealCarUnavailable, match=f"no UST-20LX LiDAR at 127.0.0.1:"
                                                     f"{cfg.lidar_port}"):
            envs.real.make_real_car(cfg, None)
        assert time.monotonic() - t < 0.9  # the configured 0.3 s, not the client's default 1 s
    finally:
        silent.close()
        emu.close()


def test_the_lidar_host_is_the_configured_one():
    emu = Emulators(lidar_host="127.0.0.2")  # not the loopback default
    emu.gamepad.press(DEADMAN)
    try:
        cfg = config(emu)
        cfg.lidar_host = "127.0.0.2"
        car = envs.real.make_real_car(cfg, None)
        assert car.start(0).scan.shape == (1081,)
        car.close()
    finally:
        emu.close()


def test_the_deadman_read_released_before_its_event_is_handled_still_drops_the_command(rig):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    car.step(1.0, 0.0)
    car.gamepad.on_change = None  # the gamepad thread has not yet handled the release
    sent = _logged_sends(car)
    emu.gamepad.release(DEADMAN)
    _wait_for(lambda: not car.gamepad.button(DEADMAN))
    r = car.step(1.0, 0.0)
    assert r.held == f"the deadman (button {DEADMAN}) is not held"
    assert not [x for x, c in sent if c == vesc.SET_RPM]


class _Terminal:
    """A stdout that shows only what was flushed (a pipe to tee or a log file: what an operator
    sees at once)."""

    def __init__(self):
        self.pending, self.shown = "", ""

    def write(self, s):
        self.pending += s
        return len(s)

    def flush(self):
        self.shown, self.pending = self.shown + self.pending, ""


def test_the_operator_notes_are_flushed_at_once(monkeypatch):
    out = _Terminal()
    monkeypatch.setattr(sys, "stdout", out)
    emu = Emulators()
    try:
        car = envs.real.make_real_car(config(emu, deadman=False), None)
        car.close()
        assert out.shown == ("note: --real-car.no-deadman: no deadman gamepad, the car drives "
                             "whenever the script runs (a bench run, wheels off the ground)\n")
        out.shown = ""
        car = envs.real.make_real_car(config(emu), None)  # the deadman is not held yet
        waiting = threading.Thread(target=car.start)
        waiting.start()
        _wait_for(lambda: out.shown)
        assert out.shown == (f"waiting for the deadman: hold button {DEADMAN} to drive (button "
                             f"{TAKEOVER} drives by hand)\n")
        emu.gamepad.press(DEADMAN)
        waiting.join(timeout=2)
        out.shown = ""
        emu.gamepad.release(DEADMAN)
        _wait_for(lambda: car._hold_reason)
        car.step(1.0, 0.0)
        assert out.shown == (f"car braked, episode ended: the deadman (button {DEADMAN}) was "
                             f"released\n")
        car.close()
    finally:
        emu.close()


def test_close_before_connect_and_after_it_leaves_nothing_behind():
    import gc
    import weakref
    from hardware.car import RealCar
    emu = Emulators()
    emu.gamepad.press(DEADMAN)
    try:
        cfg = config(emu)
        RealCar(cfg).close()  # never connected: nothing to stop, and no error
        car = envs.real.make_real_car(cfg, None)
        car.start(0)
        car.step(1.0, 0.0)
        ref = weakref.ref(car)
        car.close()
        del car
        gc.collect()
        # nothing holds a closed car (atexit let go of its close): a process that builds many
        # envs, a sweep in one process, does not keep them all
        assert ref() is None
    finally:
        emu.close()


@pytest.mark.parametrize("rig", [{"imu": False}], indirect=True)
def test_without_the_imu_the_car_asks_for_values_alone(rig):
    from hardware import vesc
    emu, car = rig
    car.start(0)
    wire, send = [], car.vesc.send
    car.vesc.send = lambda data: (wire.append(data), send(data))[1]
    car.step(1.0, 0.0)
    car.step(1.0, 0.0)
    requests = [d for d in wire if vesc.FrameDecoder().feed(d)[0][0] == vesc.GET_VALUES]
    assert requests == [vesc.get_values()] * 2  # the frame and nothing after it
    assert car.info()["loop_jitter_ms"] >= 0 and car.ticks == 2


def test_loop_statistics_after_one_tick(rig):
    emu, car = rig
    car.start(0)
    r = car.step(1.0, 0.0)
    jitter = r.stamp + car._t0 - car._tick
    assert car.ticks == 1 and car.info()["loop_jitter_ms"] == pytest.approx(1e3 * jitter)


@pytest.mark.parametrize("rig", [{"imu_frozen_ticks": 10}], indirect=True)
def test_a_frozen_imu_counts_from_the_first_reading_of_the_episode(rig):
    emu, car = rig
    car.start(0)
    for _ in range(5):
        car.step(1.0, 0.0)
    car.hold()
    emu.vesc.freeze_imu = True  # dies while the learner updates: it repeats its last reply
    car.resume()  # the episode's first reading: the first repeat (1)
    steps = 0
    with pytest.raises(SensorFault, match="identical IMU data for 10 readings"):
        for steps in range(1, 30):
            car.step(1.0, 0.0)
    assert steps >= 9  # at most one more a reading: never before the 9th step


def test_a_gamepad_lost_during_a_takeover_brakes_whatever_the_sticks_said(rig):
    from hardware import vesc
    emu, car = rig
    _operator_drives(emu, car)
    emu.gamepad.unplug()
    _wait_for(lambda: car.gamepad.error is not None)
    sent = _logged_sends(car)
    t = time.monotonic()
    time.sleep(0.2)
    assert not [x for x, c in sent if c == vesc.SET_RPM and x > t]  # the sticks are gone
    assert len([x for x, c in sent if c == vesc.SET_CURRENT_BRAKE]) >= 5
    with pytest.raises(DeviceLost, match="gamepad"):
        car.step(1.0, 0.0)
