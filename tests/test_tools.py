"""tools/sweep.py and tools/plot.py on tiny real runs, and --capture-video."""
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = "--env.max-episode-steps 12"


def run(args, cwd, timeout=120):
    env = dict(os.environ, PYTHONPATH=REPO)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def sweep(out, *extra, episodes=1):
    return run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "mppi",
                "--seeds", "1", "--total-episodes", str(episodes), "--workers", "2",
                "--args", TINY, *extra], cwd=out.parent)


def ckpt_episode(folder):
    import torch
    (path,) = glob.glob(f"{folder}/runs/*/checkpoint.pt")
    return torch.load(path, weights_only=False)["episode"], path


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sw") / "sweep_sim"
    r = sweep(out)
    assert r.returncode == 0, r.stdout + r.stderr
    return out, r


def test_sweep_runs_then_resumes_without_redoing(swept):
    out, first = swept
    assert "2 to run" in first.stdout
    for key in ("ppo__s1", "mppi__s1"):
        done = json.load(open(out / key / "done.json"))
        assert done["rc"] == 0 and done["seconds"] > 0
        assert f"--exp-name {key[:-4]}" in done["command"] and "--env.max-episode-steps 12" in done["command"]
        assert len(glob.glob(f"{out}/{key}/runs/*/paths/episode_0001.npy")) == 1
    # finished runs are not redone
    r = sweep(out)
    assert r.returncode == 0 and "2 already done, 0 to run" in r.stdout, r.stdout
    assert len(glob.glob(f"{out}/*/runs/*")) == 2
    # a finished run that lost its marker is recognised from its checkpoint, not rerun
    os.remove(out / "ppo__s1" / "done.json")
    assert "2 already done" in sweep(out).stdout
    # a larger budget continues the PPO run from its checkpoint (same run folder)
    ep, path = ckpt_episode(out / "ppo__s1")
    assert ep == 1 and not (out / "ppo__s1" / "done.json").exists()
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "--seeds", "1",
             "--total-episodes", "2", "--args", TINY], cwd=out.parent)
    assert r.returncode == 0, r.stdout + r.stderr
    ep2, path2 = ckpt_episode(out / "ppo__s1")
    assert (ep2, path2) == (2, path)
    assert "--resume" in open(out / "ppo__s1" / "log.txt").read()


def test_print_commands(swept):
    out, _ = swept
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "sac-residual",
             "mppi", "--seeds", "1", "2", "--total-episodes", "1", "--gap",
             "--extra", "sac=--batch-size 32", "--print-commands"], cwd=out.parent)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    # ppo__s1 and mppi__s1 are done: 4 runs left
    assert len(lines) == 4
    assert not any(f"{out}/ppo__s1 " in l or f"{out}/mppi__s1 " in l for l in lines)
    sac = [l for l in lines if "sac.py" in l]
    assert len(sac) == 2 and all("--residual" in l and "--batch-size 32" in l for l in sac)
    assert all("--env.obs-delay 1" in l and "--env.imu-noise 0.05" in l for l in lines)
    assert any("sac-residual__s2" in l and "--seed 2" in l for l in lines)
    assert not glob.glob(f"{out}/*__s2")  # printing runs nothing


def test_sweep_bad_input_is_one_line(tmp_path):
    r = run([f"{REPO}/tools/sweep.py", "--methods", "dqn"], cwd=tmp_path)
    assert r.returncode != 0 and "unknown method 'dqn'" in r.stderr
    assert "Traceback" not in r.stderr
    r = run([f"{REPO}/tools/plot.py", str(tmp_path / "nope")], cwd=tmp_path)
    assert r.returncode != 0 and r.stderr.strip().startswith("error:")


def test_plot_from_real_runs(swept):
    out, _ = swept
    # a trained policy at inference (Fig. 5): --eval-checkpoint saves its paths too
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "mppi",
             "--seeds", "1", "--eval", "2", "--args", TINY], cwd=out.parent)
    assert r.returncode == 0 and "ppo__s1 eval: ok" in r.stdout, r.stdout + r.stderr
    assert "mppi__s1 eval" not in r.stdout  # nothing to evaluate: no learner
    assert len(glob.glob(f"{out}/ppo__s1/runs/*_eval/paths/episode_*.npy")) == 2
    figs = out.parent / "figs"
    r = run([f"{REPO}/tools/plot.py", str(out), "--out", str(figs), "--smooth", "1"],
            cwd=out.parent)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("returns", "paths_ppo", "paths_mppi", "eval_ppo"):
        png = figs / f"sweep_sim_{name}.png"
        assert png.stat().st_size > 5000, name
    # the table's mean is the logged returns' mean (read back independently)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    (tb,) = [d for d in glob.glob(f"{out}/mppi__s1/runs/*") if not d.endswith("_eval")]
    acc = EventAccumulator(tb)
    acc.Reload()
    ret = np.mean([e.value for e in acc.Scalars("charts/episodic_return")][-20:])
    table = (figs / "sweep_sim_table.md").read_text()
    row = next(l for l in table.splitlines() if l.startswith("| mppi |"))
    assert f"{ret:.1f} ± 0.0" in row
    assert row.count("|") == 8  # method, seeds, episodes, return, collisions, stuck, minutes
    assert any(l.startswith("| ppo | 1 | ") for l in table.splitlines())


def test_capture_video_writes_mp4(tmp_path):
    r = run([f"{REPO}/mppi.py", "--total-episodes", "1", "--capture-video", *TINY.split()],
            cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    mp4 = glob.glob(f"{tmp_path}/runs/*/videos/*.mp4")
    assert mp4 and os.path.getsize(mp4[0]) > 1000
