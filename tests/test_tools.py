"""tools/sweep.py (both launchers) and tools/plot.py on tiny real runs, and --capture-video."""
import glob
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
import envs  # noqa: E402

TINY = "--env.max-episode-steps 12"


def run(args, cwd, timeout=120, **env):
    env = dict(os.environ, PYTHONPATH=REPO, **env)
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


def test_a_killed_sweep_keeps_the_runs_wall_clock(tmp_path):
    # SIGKILL to the sweep and its script (a session's hard end): the finally that writes the
    # run's elapsed time never runs, so the sweep must have kept it on disk as it went
    out = tmp_path / "sweep_sim"
    proc = subprocess.Popen([sys.executable, f"{REPO}/tools/sweep.py", "--out", str(out),
                             "--methods", "sac", "--seeds", "1", "--total-episodes", "100000",
                             "--args", TINY], cwd=tmp_path, env=dict(os.environ, PYTHONPATH=REPO),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.time() + 60
        while not glob.glob(f"{out}/sac__s1/runs/*/checkpoint.pt"):
            assert time.time() < deadline and proc.poll() is None, "no checkpoint"
            time.sleep(0.05)
        started = time.time()
        time.sleep(12)
        os.kill(proc.pid, signal.SIGKILL)  # the sweep alone: its script drives on, holding the lock
        proc.wait()
        kept = float((out / "sac__s1" / "elapsed.txt").read_text())
        # a second sweep over the same folder leaves the run alone (no second script beside it)
        r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "sac", "--seeds", "1",
                 "--total-episodes", "100000", "--args", TINY], cwd=tmp_path)
        assert r.returncode == 0 and "sac__s1: skipped, another sweep is running it" in r.stdout, \
            r.stdout + r.stderr
        log = (out / "sac__s1" / "log.txt").read_text().splitlines()
        assert sum(line.startswith("$ ") for line in log) == 1  # one command: the first sweep's
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the script too (its group is the sweep's)
        except ProcessLookupError:
            pass
        proc.wait()
    assert 12 - 5 - 0.5 <= kept <= time.time() - started + 60  # within one write interval (5 s)
    ep, _ = ckpt_episode(out / "sac__s1")
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "sac", "--seeds", "1",
             "--total-episodes", str(ep + 1), "--args", TINY], cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.load(open(out / "sac__s1" / "done.json"))["seconds"] > kept  # both attempts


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
    # mppi.py records its config and what ran it, as the learners do
    assert {"hyperparameters/text_summary", "software/text_summary"} <= set(acc.Tags()["tensors"])
    ret = np.mean([e.value for e in acc.Scalars("charts/episodic_return")][-20:])
    table = (figs / "sweep_sim_table.md").read_text()
    row = next(l for l in table.splitlines() if l.startswith("| mppi |"))
    assert f"{ret:.1f} ± 0.0" in row
    # method, seeds, episodes, return, collisions, stuck, longest reset, minutes, commit
    assert row.count("|") == 10
    longest = max(e.value for e in acc.Scalars("charts/reset_steps"))
    assert row.split("|")[7].strip() == str(int(longest))
    # the code that ran it, from its software text: this checkout's HEAD ("+": modified)
    head, dirty = envs.git_commit()
    assert row.split("|")[9].strip() == head[:7] + ("+" if dirty else "")
    assert any(l.startswith("| ppo | 1 | ") for l in table.splitlines())


def test_eval_drives_again_an_inference_run_stopped_part_way(tmp_path):
    # a session's end can stop an inference run mid-way; its *_eval folder then holds some
    # episodes, so the folder alone must not mark the run as evaluated
    sys.path.insert(0, os.path.join(REPO, "tools"))
    import plot
    out = tmp_path / "sweep_sim"
    assert sweep(out).returncode == 0
    ev = [f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "mppi", "--seeds", "1",
          "--args", TINY, "--eval", "3"]
    r = run(ev + ["--dry-run"], cwd=tmp_path)  # lists the inference run, starts nothing
    assert r.returncode == 0 and "1 of 1 learner runs trained, 0 already evaluated, 1 to evaluate" \
        in r.stdout, r.stdout + r.stderr
    assert re.search(r"ppo__s1 eval: .*--eval-checkpoint \S+checkpoint\.pt --eval-episodes 3", r.stdout)
    assert not glob.glob(f"{out}/ppo__s1/runs/*_eval") and not (out / "ppo__s1/eval_log.txt").exists()
    r = run(ev, cwd=tmp_path)
    assert r.returncode == 0 and "ppo__s1 eval: ok" in r.stdout, r.stdout + r.stderr
    (folder,) = glob.glob(f"{out}/ppo__s1/runs/*_eval")
    assert len(plot.eval_episodes(folder)[0]) == 3
    # stopped part-way: no end line in its log, its last episode missing
    log = out / "ppo__s1" / "eval_log.txt"
    log.write_text("".join(l for l in log.read_text().splitlines(True)
                           if not l.startswith("eval mean return")))
    os.remove(sorted(glob.glob(f"{folder}/paths/episode_*.npy"))[-1])
    # while another sweep evaluates it (it holds the run's lock), this one leaves it alone
    import fcntl
    with open(out / "ppo__s1" / ".running", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        r = run(ev, cwd=tmp_path)
    assert r.returncode == 0 and "ppo__s1 eval: skipped, another sweep is running it" in r.stdout
    assert len(glob.glob(f"{folder}/paths/episode_*.npy")) == 2 and "removing" not in r.stdout
    r = run(ev, cwd=tmp_path)
    assert r.returncode == 0 and "0 already evaluated, 1 to evaluate" in r.stdout, r.stdout
    assert "ppo__s1 eval: removing the unfinished inference run" in r.stdout
    (again,) = glob.glob(f"{out}/ppo__s1/runs/*_eval")
    assert len(plot.eval_episodes(again)[0]) == 3  # its episodes once, not beside the old ones
    assert len(glob.glob(f"{again}/paths/episode_*.npy")) == 3
    assert log.read_text().count("eval mean return") == 1
    r = run(ev, cwd=tmp_path)
    assert "1 already evaluated, 0 to evaluate" in r.stdout and "eval: ok" not in r.stdout


def test_capture_video_writes_mp4(tmp_path):
    r = run([f"{REPO}/mppi.py", "--total-episodes", "1", "--capture-video", *TINY.split()],
            cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    mp4 = glob.glob(f"{tmp_path}/runs/*/videos/*.mp4")
    assert mp4 and os.path.getsize(mp4[0]) > 1000


# ------------------------------------------- --launcher slurm, through submitit's local executor
# (--cluster local: the same submitit jobs, checkpoint and requeue as on Slurm, as processes here)
def slurm_args(out, *methods, episodes=2):
    return [f"{REPO}/tools/sweep.py", "--out", str(out), "--launcher", "slurm", "--cluster", "local",
            "--methods", *methods, "--seeds", "1", "--total-episodes", str(episodes), "--cpus", "1",
            "--args", TINY]


def test_slurm_sweep_completes_then_skips_finished_runs(tmp_path):
    out = tmp_path / "sweep_sim"
    r = run(slurm_args(out, "mppi", "sac"), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 to run as submitit jobs" in r.stdout
    for key in ("mppi__s1", "sac__s1"):
        assert f"{key}: ok" in r.stdout
        assert json.load(open(out / key / "done.json"))["rc"] == 0
        assert len(glob.glob(f"{out}/{key}/runs/*/paths/episode_*.npy")) == 2
        # the job's id and log, then the command line, then the script's own output
        log = open(out / key / "log.txt").read()
        job_log = re.match(r"# submitit job \S+ on \S+ \(pid \d+\), its log (\S+)_0_log", log)
        assert job_log and os.path.isfile(job_log.group(1) + "_0_log.err")
        assert log.count("\n$ ") == 1 and f"--exp-name {key[:-4]} " in log
        assert "--threads 1" in log or key == "mppi__s1"  # a learner's threads: the job's CPUs
    assert ckpt_episode(out / "sac__s1")[0] == 2
    # finished runs are not resubmitted
    job_files = sorted(os.listdir(out / "slurm"))
    r = run(slurm_args(out, "mppi", "sac"), cwd=tmp_path)
    assert r.returncode == 0 and "2 already done, 0 to run" in r.stdout, r.stdout + r.stderr
    assert sorted(os.listdir(out / "slurm")) == job_files
    assert open(out / "sac__s1" / "log.txt").read().count("\n$ ") == 1
    # the figures and table read these runs as they read local ones
    r = run([f"{REPO}/tools/plot.py", str(out), "--out", str(tmp_path / "figs"), "--smooth", "1"],
            cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    table = (tmp_path / "figs" / "sweep_sim_table.md").read_text()
    assert any(l.startswith("| sac | 1 | 2 |") for l in table.splitlines()), table
    assert any(l.startswith("| mppi | 1 | 2 |") for l in table.splitlines()), table


def test_slurm_preempted_job_is_requeued_and_resumes(tmp_path):
    out = tmp_path / "sweep_sim"
    sweep = subprocess.Popen([sys.executable, *slurm_args(out, "sac", episodes=20)], cwd=tmp_path,
                             env=dict(os.environ, PYTHONPATH=REPO), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 60
        while not glob.glob(f"{out}/sac__s1/runs/*/checkpoint.pt"):  # after its first episode
            assert time.time() < deadline and sweep.poll() is None, "no checkpoint"
            time.sleep(0.05)
        job = int(re.search(r"\(pid (\d+)\)", open(out / "sac__s1" / "log.txt").read()).group(1))
        script = [int(p) for p in open(f"/proc/{job}/task/{job}/children").read().split()]
        # what Slurm does before a preemption or the time limit: the warning signal to every
        # process of the job (the script must survive it; the job stops it, it saves)
        for pid in [job] + script:
            os.kill(pid, signal.SIGUSR2)
        stdout, _ = sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 0 and "sac__s1: ok" in stdout, stdout
    log = open(out / "sac__s1" / "log.txt").read()
    first, second = log.split("\n$ ")[1:]  # two attempts of the same job
    k = int(re.search(r"interrupted \(SIGTERM\) at episode (\d+)", first).group(1))
    assert 1 <= k < 20 and "--resume" not in first.splitlines()[0]
    ep, path = ckpt_episode(out / "sac__s1")
    assert f"--resume {path}" in second.splitlines()[0]
    # the requeued attempt continues after episode k, it does not start over
    episodes = [int(e) for e in re.findall(r"^episode (\d+)/20", second, re.M)]
    assert episodes == list(range(k + 1, 21)) and ep == 20
    assert "preempted" in open(glob.glob(f"{out}/slurm/*_0_log.err")[0]).read()
    assert json.load(open(out / "sac__s1" / "done.json"))["rc"] == 0


def test_slurm_dry_run_resources_and_no_slurm(tmp_path):
    out = tmp_path / "sweep_sim"
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--launcher", "slurm", "--seeds", "1", "2",
             "--partition", "gpu", "--account", "lab", "--qos", "high", "--time", "90",
             "--resources", "sac=cpus:3", "--dry-run"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    jobs = {l.split()[0]: l for l in r.stdout.splitlines()[1:]}
    assert len(jobs) == 14 and not out.exists()  # printing submits and creates nothing
    assert all("90 min" in l and "partition gpu, account lab, qos high" in l for l in jobs.values())
    for key in ("tdmpc2__s1", "tdmpc2-residual__s2"):
        assert "[cpus 4, gpus 1," in jobs[key] and "--threads 4 --cuda" in jobs[key]
    for key in ("sac__s1", "sac-residual__s1"):  # a base name's resources apply to -residual
        assert "[cpus 3, gpus 0," in jobs[key] and (jobs[key] + " ").count("--threads 3 ") == 1
    assert "[cpus 1, gpus 0," in jobs["mppi__s2"] and "--cuda" not in jobs["ppo__s1"]
    # no Slurm here: one clear line, nothing created
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--launcher", "slurm"], cwd=tmp_path,
            PATH=str(tmp_path))
    assert r.returncode != 0 and not out.exists()
    assert r.stderr.startswith("error:") and "sbatch" in r.stderr and len(r.stderr.splitlines()) == 1
    r = run([f"{REPO}/tools/sweep.py", "--launcher", "slurm", "--resources", "tdmpc2=gpu:1"],
            cwd=tmp_path)
    assert r.returncode != 0 and "--resources 'tdmpc2=gpu:1'" in r.stderr
    assert "Traceback" not in r.stderr


def kept_files_of(folder):
    return [f for f in glob.glob(f"{folder}/**", recursive=True) if os.path.isfile(f)
            and not f.endswith(".pt")]


def test_archive_keeps_what_plot_reads_and_no_weights(tmp_path):
    # a sweep folder is git-ignored and lost with its machine; the archive is what gets
    # committed, so tools/plot.py must read it exactly as it reads the sweep
    import shutil
    sys.path.insert(0, os.path.join(REPO, "tools"))
    import plot
    out = tmp_path / "sweep_sim"
    assert sweep(out).returncode == 0
    r = run([f"{REPO}/tools/sweep.py", "--out", str(out), "--methods", "ppo", "--seeds", "1",
             "--eval", "2", "--args", TINY], cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    shutil.copytree(out / "ppo__s1", out / "sac__s1")  # an interrupted run: no done.json
    os.remove(out / "sac__s1" / "done.json")
    (out / "notes").mkdir()
    dest = tmp_path / "archive"
    r = run([f"{REPO}/tools/archive.py", str(out), "--to", str(dest)], cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 finished run(s)" in r.stdout
    kept = {os.path.relpath(f, dest) for f in glob.glob(f"{dest}/**", recursive=True)
            if os.path.isfile(f)}
    assert not any(f.endswith(".pt") for f in kept) and glob.glob(f"{out}/ppo__s1/runs/*/*.pt")
    assert not any(f.startswith(("sweep_sim/sac__s1", "sweep_sim/notes")) for f in kept)
    assert {"sweep_sim/ppo__s1/done.json", "sweep_sim/mppi__s1/log.txt",
            "sweep_sim/ppo__s1/eval_log.txt"} <= kept
    assert len([f for f in kept if "_eval/paths/episode_" in f]) == 2
    a, b = plot.load_sweep(str(out)), plot.load_sweep(str(dest / "sweep_sim"))
    assert [(x.method, x.seed) for x in a] == [(x.method, x.seed) for x in b] == [
        ("mppi", 1), ("ppo", 1)]
    for x, y in zip(a, b):
        assert x.returns.tolist() == y.returns.tolist() and x.steps.tolist() == y.steps.tolist()
        assert x.seconds == y.seconds and x.collisions == y.collisions
        assert [os.path.basename(f) for f in x.eval_folders] == [
            os.path.basename(f) for f in y.eval_folders]
        assert [os.path.basename(f) for f in plot.path_files(x.folder)] == [
            os.path.basename(f) for f in plot.path_files(y.folder)] != []
    # a second pass copies nothing; a run that finishes later is picked up
    r = run([f"{REPO}/tools/archive.py", str(out), "--to", str(dest)], cwd=tmp_path)
    assert "2 finished run(s), 0 file(s) copied" in r.stdout, r.stdout
    shutil.copy(out / "ppo__s1" / "done.json", out / "sac__s1" / "done.json")
    r = run([f"{REPO}/tools/archive.py", str(out), "--to", str(dest)], cwd=tmp_path)
    assert "3 finished run(s)" in r.stdout and (dest / "sweep_sim" / "sac__s1").is_dir()
    assert "removed" not in r.stdout
    # a run done again (its folder deleted, the sweep run again) has a new TensorBoard name: its
    # copy replaces the old one's, inference runs included, rather than sitting beside it
    (tb,) = [d for d in glob.glob(f"{out}/ppo__s1/runs/*") if not d.endswith("_eval")]
    os.rename(tb, tb + "0")
    os.rename(tb + "_eval", tb + "0_eval")
    r = run([f"{REPO}/tools/archive.py", str(out), "--to", str(dest)], cwd=tmp_path)
    n_archived = len(kept_files_of(dest / "sweep_sim" / "ppo__s1"))
    assert r.returncode == 0 and re.search(r"\d+ file\(s\) the runs no longer have removed",
                                           r.stdout), r.stdout
    assert sorted(os.listdir(dest / "sweep_sim" / "ppo__s1" / "runs")) == sorted(
        os.path.basename(d) for d in (tb + "0", tb + "0_eval"))
    (x,) = [r for r in plot.load_sweep(str(dest / "sweep_sim")) if r.method == "ppo"]
    assert x.folder.endswith("0") and [os.path.basename(f) for f in x.eval_folders] == [
        os.path.basename(tb) + "0_eval"]
    assert n_archived == len(kept_files_of(out / "ppo__s1"))  # the whole run, nothing else
    # bad input is one line
    r = run([f"{REPO}/tools/archive.py", str(tmp_path / "nope")], cwd=tmp_path)
    assert r.returncode != 0 and r.stderr.strip().startswith("error:")
    r = run([f"{REPO}/tools/archive.py", str(dest / "sweep_sim"), "--to", str(dest)], cwd=tmp_path)
    assert r.returncode != 0 and "its own archive" in r.stderr and "Traceback" not in r.stderr
