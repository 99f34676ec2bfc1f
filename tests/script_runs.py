"""Helpers shared by the end-to-end tests of the algorithm scripts (test_ppo, test_sac,
test_tdmpc2): run a script in a subprocess, read its progress lines, checkpoints and logs."""
import os
import re
import subprocess
import sys

import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(script, cwd, *args, timeout=120):
    env = {**os.environ, "PYTHONPATH": REPO}
    return subprocess.run([sys.executable, os.path.join(REPO, script), *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


def lengths(stdout: str) -> list[int]:
    """Episode lengths from the scripts' progress lines."""
    return [int(m) for m in re.findall(r"^episode \d+/\d+ return -?[\d.]+ length (\d+)", stdout,
                                       re.M)]


def load(path):
    return torch.load(path, weights_only=True)


def scalars(run_dir, tag):
    """(step, value) of one TensorBoard scalar, read with tensorboard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(run_dir)
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []
