"""The run log on the scripts' --real path (on by default there), against the emulated VESC and
UST-20LX in real time: the loop timing it records, a finished file on SIGTERM and on a lost
device, and a resume that starts a new file beside the old one."""
import glob
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from envs import ticklog
from hardware.emulate import Emulators

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LENIENT = ["--real-car.scan-timeout", "0.5", "--real-car.sensor-timeout", "0.5",
           "--real-car.write-timeout", "0.5", "--real-car.pause-periods", "25"]  # a busy machine
DEADMAN = 5  # RealCarConfig.deadman_button
SAC_TINY = ["--threads", "1", "--hidden-dim", "32", "--batch-size", "32",
            "--learning-starts", "20", "--buffer-size", "2000"]


@pytest.fixture
def emu():
    e = Emulators()
    e.gamepad.press(DEADMAN)  # the operator holds the deadman (required with --real)
    yield e
    e.close()


def launch(script, emu, args, cwd):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, script), "--real", *emu.flags,
                             *LENIENT, *args], cwd=cwd, env={**os.environ, "PYTHONPATH": ROOT},
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def wait_for_episode(proc, k, timeout=120):
    deadline = time.monotonic() + timeout
    for line in proc.stdout:
        if line.startswith(f"episode {k}/"):
            return line
        assert time.monotonic() < deadline
    raise AssertionError(proc.stderr.read()[-2000:])


def test_a_real_run_logs_every_tick_with_its_loop_timing(emu, tmp_path):
    proc = launch("mppi.py", emu, ["--total-episodes", "1", "--env.max-episode-steps", "50"],
                  tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "ticks-000.mcap"))
    run = ticklog.read_log(path, scans=True)
    assert run.complete and run.metadata["car"] == "RealCar"
    learner = run.phase == ticklog.PHASES.index("learner")
    (length,) = re.findall(r"^episode 1/1 return \S+ length (\d+)", out, re.M)
    assert learner.sum() == int(length)  # the episode's steps (it may end on a wall)
    # the real car paces the loop: a command's compute plus the wait for the tick is a period
    # (a missed tick counts as an overrun, read from the car's own counter)
    period = run.compute_time[learner] + run.step_time[learner]
    on_time = ~run.overrun[learner]
    # a saturated test machine misses some (15 of 34 were on time once in CI, beside a sweep):
    # enough on-time ticks for the median below, however loaded the machine
    assert on_time.sum() >= 10
    assert np.median(period[on_time]) == pytest.approx(0.02, abs=0.004)
    assert np.all(np.diff(run.log_time) >= 0)  # stamps anchored to UTC, in order
    assert np.isfinite(run.scan[learner]).any(axis=1).all()  # the emulated LiDAR's scans


def test_sigterm_finishes_the_log_and_a_resume_starts_a_new_file(emu, tmp_path):
    proc = launch("sac.py", emu, ["--total-episodes", "50", "--env.max-episode-steps", "30",
                                  *SAC_TINY], tmp_path)
    wait_for_episode(proc, 1)
    time.sleep(0.3)  # mid-episode 2
    proc.terminate()
    proc.wait(timeout=60)
    assert proc.returncode == 130, proc.stderr.read()[-2000:]
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    first = ticklog.read_log(os.path.join(run_dir, "ticks-000.mcap"))
    assert first.complete and first.events[-1][2] == "close"
    size = os.path.getsize(os.path.join(run_dir, "ticks-000.mcap"))
    proc = launch("sac.py", emu, ["--resume", os.path.join(run_dir, "checkpoint.pt"),
                                  "--total-episodes", "3"], tmp_path)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-2000:]
    second = ticklog.read_log(os.path.join(run_dir, "ticks-001.mcap"))
    (length,) = re.findall(r"^episode 3/3 return \S+ length (\d+)", out, re.M)
    assert second.complete
    assert (second.phase == ticklog.PHASES.index("learner")).sum() == int(length)
    assert os.path.getsize(os.path.join(run_dir, "ticks-000.mcap")) == size


def test_a_lost_device_still_finishes_the_log(emu, tmp_path):
    proc = launch("mppi.py", emu, ["--total-episodes", "50", "--env.max-episode-steps", "40"],
                  tmp_path)
    first = int(re.search(r"length (\d+)", wait_for_episode(proc, 1)).group(1))
    time.sleep(0.3)
    emu.vesc.unplug()
    proc.wait(timeout=60)
    err = proc.stderr.read()
    assert proc.returncode == 1 and len(err.strip().splitlines()) == 1, err[-2000:]
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "ticks-000.mcap"))
    run = ticklog.read_log(path)
    assert run.complete and run.events[-1][2] == "close"
    # episode 1 whole (and whatever followed up to the loss)
    assert (run.phase == ticklog.PHASES.index("learner")).sum() >= first
    assert [e[2] for e in run.events].count("episode_end") >= 1
