"""Helpers shared by the end-to-end tests of the algorithm scripts (test_ppo, test_sac,
test_tdmpc2): run a script in a subprocess, read its progress lines, checkpoints and logs."""
import glob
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


def episodes(stdout: str) -> list[tuple]:
    """(episode, return, length, collisions) of each progress line."""
    return [(int(e), r, int(n), int(c)) for e, r, n, c in re.findall(
        r"^episode (\d+)/\d+ return (-?[\d.]+) length (\d+) collisions (\d+)", stdout, re.M)]


def assert_same_tensors(a, b, where=""):
    """Two checkpoint entries (nested dicts / lists of tensors and numbers) equal bit for bit."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same_tensors(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tensors(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b or (a != a and b != b), where  # NaN equals NaN here


def assert_resume_completes(run, cwd, path, first_stdout, whole_stdout, whole_run_dir, keys,
                            total="4"):
    """Resume the checkpoint at ``path`` to ``total`` episodes and check that it completes the
    uninterrupted run: the part before (``first_stdout``) and the resumed part print its
    episodes, and the two final checkpoints hold the same ``keys``, bit for bit."""
    p = run(cwd, "--resume", path, "--total-episodes", total)
    assert p.returncode == 0, p.stderr
    assert episodes(first_stdout) + episodes(p.stdout) == episodes(whole_stdout)
    a, b = load(path), load(os.path.join(whole_run_dir, "checkpoint.pt"))
    for k in keys:
        assert_same_tensors(a[k], b[k], k)


def load(path):
    return torch.load(path, weights_only=True)


def scalars(run_dir, tag):
    """(step, value) of one TensorBoard scalar, read with tensorboard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(run_dir)
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def texts(run_dir, tag):
    """(step, markdown) of one TensorBoard text, read with tensorboard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(run_dir)
    acc.Reload()
    name = f"{tag}/text_summary"
    return ([(e.step, e.tensor_proto.string_val[0].decode()) for e in acc.Tensors(name)]
            if name in acc.Tags()["tensors"] else [])


def software_steps(run_dir) -> list[int]:
    """The steps of a run's "software" texts (one per part of a resumed run), each checked to
    name this process's torch and a commit; and the config written once, at step 0."""
    assert [step for step, _ in texts(run_dir, "hyperparameters")] == [0]
    soft = texts(run_dir, "software")
    assert all(f"|torch|{torch.__version__}|" in t and "|commit|" in t for _, t in soft)
    return [step for step, _ in soft]


def train(run, cwd, *args):
    """A finished training run: (its run folder, its stdout)."""
    p = run(cwd, *args)
    assert p.returncode == 0, p.stderr
    (run_dir,) = glob.glob(os.path.join(str(cwd), "runs", "*"))
    return run_dir, p.stdout


def start_long_run(script, cwd, *args, **popen):
    """The script in a subprocess with a budget it will not reach (1000 episodes)."""
    return subprocess.Popen([sys.executable, os.path.join(REPO, script), "--total-episodes",
                             "1000", *args], cwd=cwd, env={**os.environ, "PYTHONPATH": REPO},
                            **popen)


def interrupt_after(script, cwd, episode, *args, sigint_ignored=False):
    """Start a long run, send SIGINT once episode ``episode`` is printed, wait for the exit:
    (the process, the rest of its stdout, its stderr). ``sigint_ignored``: start it as a shell
    script starts a command with ``&`` (SIGINT ignored, which Python then leaves so)."""
    import signal
    proc = start_long_run(script, cwd, *args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True,
                          preexec_fn=((lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
                                      if sigint_ignored else None))
    for line in proc.stdout:
        if line.startswith(f"episode {episode}/"):
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return proc, out, err


def interrupt_at(script, cwd, target, call, *args):
    """Run the script's main() in a subprocess whose ``target`` ("module:function" or
    "module:Class.method") sends the process SIGINT on its ``call``-th call (after doing its
    work), so that the Ctrl-C lands at a known point: an env step is part-way through an
    episode, a replay-buffer sample part-way through an update burst. Returns (the process,
    its stdout, its stderr)."""
    module, _, attr = target.partition(":")
    owner_path, _, method = attr.rpartition(".")
    code = f"""
import importlib, os, signal, sys
sys.argv = [{script!r}, *{list(args)!r}]
main = importlib.import_module({os.path.splitext(script)[0]!r}).main
owner = importlib.import_module({module!r})
for name in {owner_path!r}.split(".") if {owner_path!r} else []:
    owner = getattr(owner, name)
inner, calls = getattr(owner, {method!r}), [0]
def counted(*a, **k):
    out = inner(*a, **k)
    calls[0] += 1
    if calls[0] == {call}:
        os.kill(os.getpid(), signal.SIGINT)
    return out
setattr(owner, {method!r}, counted)
main()
"""
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": REPO}, timeout=180)


def kill_after_first_checkpoint(script, cwd, *args):
    """Start a long run and SIGKILL it as soon as its first checkpoint is on disk, as a lost
    machine does (no handler runs): the checkpoint's path."""
    import signal
    import time
    with open(os.path.join(str(cwd), "killed_run.log"), "w") as log:
        proc = start_long_run(script, cwd, *args, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while not (found := glob.glob(os.path.join(str(cwd), "runs", "*", "checkpoint.pt"))):
            assert proc.poll() is None and time.monotonic() < deadline, "no checkpoint"
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    return found[0]


def assert_driving_logged_as_driven(run_dir):
    """The per-episode driving measures a script logs (charts/mean_speed, slow_share and
    speed_sign_changes, Sec. IV-D's failure modes) equal the ones recomputed here from the same
    run's tick logs (--log-ticks; one per car): the measured speed and the applied speed command
    of each finished episode's learner ticks, nothing of the reset driving. With several cars
    (PPO's --num-envs) the episodes interleave, so they are compared as a set. Returns the
    number of episodes."""
    import numpy as np

    from envs.mdp import SIGN_DEADBAND, SLOW_SPEED
    from envs.ticklog import PHASES, read_log
    want = []  # (mean speed, slow share, sign changes) per finished episode
    logs = sorted(glob.glob(os.path.join(run_dir, "ticks-*000.mcap")))
    assert logs, run_dir
    for path in logs:
        log = read_log(path)
        learner = np.flatnonzero(log.phase == PHASES.index("learner"))
        starts = [i for i, j in enumerate(learner) if log.episode_step[j] == 1]
        for a, b in zip(starts, starts[1:] + [len(learner)]):
            ticks = learner[a:b]
            assert list(log.episode_step[ticks]) == list(range(1, len(ticks) + 1))
            if not (log.terminated[ticks[-1]] or log.truncated[ticks[-1]]):
                continue  # the run ended before this car's episode did: not logged
            v = log.speed[ticks]
            flips, last = 0, 0.0
            for c in log.applied[ticks, 0]:
                if abs(c) >= SIGN_DEADBAND:
                    flips += last != 0.0 and np.sign(c) != last
                    last = np.sign(c)
            want.append((v.mean(), np.mean(np.abs(v) < SLOW_SPEED), flips))
    got = list(zip(*([v for _, v in scalars(run_dir, f"charts/{name}")]
                     for name in ("mean_speed", "slow_share", "speed_sign_changes"))))
    if len(logs) > 1:
        want, got = sorted(want), sorted(got)
    np.testing.assert_allclose(np.array(got, dtype=float), np.array(want, dtype=float),
                               rtol=1e-5, atol=1e-6)
    return len(want)
