"""End to end: the scripts' ``--real`` path against the emulated VESC (pty), UST-20LX (TCP) and
gamepad (pty), in real time: a full mppi.py episode, a short sac.py run, the deadman released
and a takeover mid-run (the episode ends truncated, logged), and a LiDAR killed / the serial
device or the gamepad unplugged mid-run (the car stops, the last checkpoint stays, one clear
message)."""
import os
import queue
import subprocess
import sys
import threading
import time

import pytest

from hardware.emulate import Emulators

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# 500 ms staleness, write and pause limits (100 / 50 / 100 ms by default): the machine running
# the tests is shared and often saturated
LENIENT = ["--real-car.scan-timeout", "0.5", "--real-car.sensor-timeout", "0.5",
           "--real-car.write-timeout", "0.5", "--real-car.pause-periods", "25"]
SAC_TINY = ["--threads", "1", "--hidden-dim", "32", "--batch-size", "32",
            "--learning-starts", "20", "--buffer-size", "2000"]


DEADMAN, TAKEOVER = 5, 4


@pytest.fixture
def emu():
    e = Emulators()
    e.gamepad.press(DEADMAN)  # the operator holds the deadman
    yield e
    e.close()


def launch(script, emu, args, cwd):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, script), "--real", *emu.flags,
                             *LENIENT, *args], cwd=cwd,
                            env={**os.environ, "PYTHONPATH": ROOT}, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def lines_of(stream):
    q = queue.Queue()
    threading.Thread(target=lambda: [q.put(x) for x in stream] + [q.put(None)],
                     daemon=True).start()
    return q


def assert_stopped(emu):
    time.sleep(0.2)
    assert emu.vesc.commands()[-1][1] == "SET_CURRENT_BRAKE"
    assert abs(emu.car.speed) < 0.06  # stopped (not coasting on the firmware's timeout)


def test_mppi_full_episode_on_the_emulated_car(emu, tmp_path):
    proc = launch("mppi.py", emu, ["--total-episodes", "1", "--env.max-episode-steps", "50"],
                  tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    assert "episode 1/1 return" in out
    rpm = emu.vesc.commands({"SET_RPM"})
    assert len(rpm) >= 50 and max(v for _, _, v in rpm) > 0  # it drove
    assert any(p.startswith("ResetFreeRacingReal-v0__mppi") for p in os.listdir(tmp_path / "runs"))
    assert_stopped(emu)


def test_sac_short_run_on_the_emulated_car(emu, tmp_path):
    if not os.path.exists(os.path.join(ROOT, "sac.py")):
        pytest.skip("sac.py not written yet")
    proc = launch("sac.py", emu, ["--total-episodes", "2", "--env.max-episode-steps", "30",
                                  *SAC_TINY], tmp_path)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-2000:]
    assert "episode 2/2" in out and "done: 2 episodes" in out
    (run,) = os.listdir(tmp_path / "runs")
    assert os.path.exists(tmp_path / "runs" / run / "checkpoint.pt")
    assert len(emu.vesc.commands({"SET_RPM"})) >= 40
    assert_stopped(emu)


@pytest.mark.parametrize("loss", ["kill_lidar", "unplug_vesc", "unplug_gamepad"])
def test_losing_a_device_mid_run_stops_the_car_and_keeps_the_checkpoint(emu, tmp_path, loss):
    if not os.path.exists(os.path.join(ROOT, "sac.py")):
        pytest.skip("sac.py not written yet")
    proc = launch("sac.py", emu, ["--total-episodes", "50", "--env.max-episode-steps", "40",
                                  *SAC_TINY], tmp_path)
    lines, deadline = lines_of(proc.stdout), time.monotonic() + 120
    while True:  # wait for the first episode (and its checkpoint), then pull the plug
        line = lines.get(timeout=max(1.0, deadline - time.monotonic()))
        assert line is not None, proc.stderr.read()[-2000:]
        if line.startswith("episode 1/"):
            break
    time.sleep(0.3)  # mid-episode 2
    moving = abs(emu.car.speed)
    t = time.monotonic()
    {"kill_lidar": emu.ust.kill, "unplug_vesc": emu.vesc.unplug,
     "unplug_gamepad": emu.gamepad.unplug}[loss]()
    proc.wait(timeout=60)
    err = proc.stderr.read()
    assert proc.returncode == 1, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    msg = err.strip().splitlines()[-1]
    assert "lost the car" in msg and "car stopped" in msg and "--resume" in msg, msg
    assert {"kill_lidar": "LiDAR", "unplug_vesc": "VESC", "unplug_gamepad": "gamepad"}[loss] \
        in msg, msg
    (run,) = os.listdir(tmp_path / "runs")
    assert os.path.exists(tmp_path / "runs" / run / "checkpoint.pt")
    if loss != "unplug_vesc":  # the VESC is still there: it was braked at once
        brakes = [e[0] for e in emu.vesc.commands({"SET_CURRENT_BRAKE"}) if e[0] > t]
        print(f"{loss} at {moving:.2f} m/s: first brake after {1e3 * (brakes[0] - t):.0f} ms")
        # on the broken connection, not on a stale scan: the newest scan was at most 25 ms old
        # at the loss and goes stale at 100 ms, so a stale-scan brake comes 75 ms after it at
        # the earliest (a bound of 2 periods failed once, at 55 ms, on a saturated machine)
        assert brakes[0] - t < 0.075
        assert_stopped(emu)


def test_resume_on_another_day_takes_the_devices_from_the_command_line(emu, tmp_path):
    if not os.path.exists(os.path.join(ROOT, "sac.py")):
        pytest.skip("sac.py not written yet")
    proc = launch("sac.py", emu, ["--total-episodes", "1", "--env.max-episode-steps", "20",
                                  *SAC_TINY], tmp_path)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-2000:]
    (run,) = os.listdir(tmp_path / "runs")
    ckpt = str(tmp_path / "runs" / run / "checkpoint.pt")
    # the next day: the emulator restarted, so every device is somewhere else
    other = Emulators()
    try:
        other.gamepad.press(DEADMAN)
        assert other.vesc.port != emu.vesc.port and other.ust.port != emu.ust.port
        emu.close()
        proc = launch("sac.py", other, ["--resume", ckpt, "--total-episodes", "2",
                                        "--seed", "9"], tmp_path)
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-2000:]
        assert "note: --seed 9 is ignored on --resume: the run keeps 1 from its checkpoint" \
            in out, out
        assert "episode 2/2" in out and "done: 2 episodes" in out
        assert len(other.vesc.commands({"SET_RPM"})) >= 10  # it drove the new devices
        assert_stopped(other)
    finally:
        other.close()


def wait_for_episode(proc, k, timeout=120):
    lines, deadline = lines_of(proc.stdout), time.monotonic() + timeout
    while True:
        line = lines.get(timeout=max(1.0, deadline - time.monotonic()))
        assert line is not None, proc.stderr.read()[-2000:]
        if line.startswith(f"episode {k}/"):
            return


def test_mppi_losing_the_vesc_mid_run_is_one_error_line(emu, tmp_path):
    proc = launch("mppi.py", emu, ["--total-episodes", "50", "--env.max-episode-steps", "40"],
                  tmp_path)
    wait_for_episode(proc, 1)
    time.sleep(0.3)
    emu.vesc.unplug()
    proc.wait(timeout=60)
    err = proc.stderr.read()
    assert proc.returncode == 1 and "Traceback" not in err, err[-2000:]
    (msg,) = err.strip().splitlines()
    assert msg.startswith("error: lost the car") and "VESC" in msg and "car stopped" in msg, msg


def test_sigterm_saves_and_stops_the_car_like_a_first_ctrl_c(emu, tmp_path):
    if not os.path.exists(os.path.join(ROOT, "sac.py")):
        pytest.skip("sac.py not written yet")
    proc = launch("sac.py", emu, ["--total-episodes", "50", "--env.max-episode-steps", "40",
                                  *SAC_TINY], tmp_path)
    wait_for_episode(proc, 1)
    time.sleep(0.3)  # mid-episode 2
    proc.terminate()
    proc.wait(timeout=60)
    err = proc.stderr.read()
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    msg = err.strip().splitlines()[-1]
    assert "interrupted (SIGTERM) at episode 2" in msg and "twice" not in msg, msg
    assert "car stopped" in msg and "--resume" in msg, msg
    import torch
    (run,) = os.listdir(tmp_path / "runs")
    ck = torch.load(tmp_path / "runs" / run / "checkpoint.pt", weights_only=True)
    assert ck["episode"] == 2  # the interrupted episode was saved, as on a first Ctrl-C
    assert_stopped(emu)


def wait_line(lines, start, proc, timeout=60):
    """The next line that starts with ``start`` (a string or a tuple of them; the lines before
    it are skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        line = lines.get(timeout=max(1.0, deadline - time.monotonic()))
        assert line is not None, proc.stderr.read()[-2000:]
        if line.startswith(start):
            return line


def test_deadman_release_and_takeover_end_episodes_truncated_and_are_logged(emu, tmp_path):
    from script_runs import scalars
    proc = launch("mppi.py", emu, ["--total-episodes", "40", "--env.max-episode-steps", "100"],
                  tmp_path)
    lines = lines_of(proc.stdout)

    def during_an_episode(act, undo, reason):
        """mppi.py prints an episode's line after the reset that follows it: acting right after
        a line lands in the next episode, unless that one ends first (a quick collision on a
        loaded machine), when the act lands in the reset-free reset, or has not begun yet (a
        loaded machine again), when the next start just waits for the deadman; then try
        again."""
        for _ in range(5):
            wait_line(lines, "episode ", proc)
            t = act()
            line = wait_line(lines, ("car braked", "waiting for the deadman"), proc)
            if line.startswith("waiting"):  # between episodes: nothing was driving to end
                undo()
                continue
            assert reason in line, line
            wait_line(lines, "waiting for the deadman", proc)
            brakes = [e[0] for e in emu.vesc.commands({"SET_CURRENT_BRAKE"}) if e[0] > t]
            assert brakes and brakes[0] - t < 2 * 0.02  # at once, from the gamepad's thread
            undo()
            line = wait_line(lines, "episode ", proc)
            if "(held: " in line:
                assert line.rstrip().endswith(f"(held: {reason})"), line
                return
        raise AssertionError(f"never landed inside an episode: {line}")

    def release():
        t = emu.gamepad.release(DEADMAN)
        assert abs(emu.car.wait_still(0.06)) < 0.06  # braked to a standstill
        time.sleep(0.2)
        assert abs(emu.car.speed) < 0.06  # and held still while the deadman is up
        return t

    during_an_episode(release, lambda: emu.gamepad.press(DEADMAN),
                      "the deadman (button 5) was released")
    takeovers = []

    def take_over():
        emu.gamepad.move(1, -0.25)  # 0.5 m/s by hand
        takeovers.append(emu.gamepad.press(TAKEOVER))
        return takeovers[-1]

    def hand_back():
        time.sleep(0.5)
        manual = [v for x, _, v in emu.vesc.commands({"SET_RPM"}) if x > takeovers[-1] + 0.1]
        assert len(manual) >= 10 and set(manual) == {round(0.5 * 4614)}  # the sticks drive
        emu.gamepad.release(TAKEOVER)

    during_an_episode(take_over, hand_back, "takeover: the operator drives (button 4)")
    wait_line(lines, "episode ", proc)
    proc.terminate()
    proc.wait(timeout=60)
    (run,) = os.listdir(tmp_path / "runs")
    interventions = scalars(str(tmp_path / "runs" / run), "charts/interventions")
    manual_steps = scalars(str(tmp_path / "runs" / run), "charts/manual_steps")
    assert interventions[0][1] == 0 and interventions[-1][1] == len(takeovers)
    assert manual_steps[-1][1] >= 20 * len(takeovers)
    assert_stopped(emu)


def test_the_emulator_command_prints_the_flags_and_serves_a_car(tmp_path):
    import envs
    usage = subprocess.run([sys.executable, "-m", "hardware.emulate", "--help"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert usage.stdout.startswith("usage: python -m hardware.emulate "), usage.stdout[:200]
    assert ROOT not in usage.stdout  # no absolute path
    proc = subprocess.Popen([sys.executable, "-m", "hardware.emulate", "--lidar-port", "0",
                             "--status-every", "0"], cwd=ROOT, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        lines = lines_of(proc.stdout)
        flags = wait_line(lines, "flags: ", proc).split()[1:]
        opts = dict(zip(flags[::2], flags[1::2]))
        assert set(opts) == {"--real-car.port", "--real-car.lidar-host", "--real-car.lidar-port",
                             "--real-car.gamepad"}
        proc.stdin.write("d\n")  # hold the deadman, as an operator would type
        proc.stdin.flush()
        assert "button 5 held" in wait_line(lines, "gamepad button", proc)
        car = envs.real.make_real_car(envs.RealCarConfig(
            port=opts["--real-car.port"], lidar_host=opts["--real-car.lidar-host"],
            lidar_port=int(opts["--real-car.lidar-port"]), gamepad=opts["--real-car.gamepad"],
            scan_timeout=0.5, sensor_timeout=0.5), envs.EnvConfig())
        try:
            car.start(0)
            assert "motor BRAKE" in wait_line(lines, "motor changed", proc)  # the watchdog
            speeds = [car.step(1.0, 0.0).speed for _ in range(25)]
            assert speeds[-1] > 0.5
            assert "motor RPM" in wait_line(lines, "motor changed", proc)
        finally:
            car.close()
        # what the README's "check that the motor braked" looks at
        assert "motor BRAKE" in wait_line(lines, "motor changed", proc)
    finally:
        proc.terminate()  # SIGTERM: the emulator exits cleanly
        assert proc.wait(timeout=10) == 0
