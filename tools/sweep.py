"""Run the paper's simulation study: methods x seeds as parallel subprocesses, resumable.

    python tools/sweep.py --out runs/sweep_sim --seeds 1 2 3 --workers 2
    python tools/sweep.py --out runs/sweep_gap --gap --seeds 1 2
    python tools/sweep.py --out runs/sweep_sim --print-commands     # for a cluster scheduler

Every run gets its own folder OUT/{method}__s{seed} (the script runs there, so its TensorBoard
folder is OUT/{method}__s{seed}/runs/{run_name}); stdout/stderr go to log.txt and a finished run
writes done.json (command, seconds, return code). A run with done.json, or whose checkpoint /
paths already reach the budget, is not redone; an interrupted learner continues with --resume.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# method name -> (script, its own flags)
METHODS = {
    "ppo": ("ppo.py", []),
    "ppo-residual": ("ppo.py", ["--residual"]),
    "sac": ("sac.py", []),
    "sac-residual": ("sac.py", ["--residual"]),
    "tdmpc2": ("tdmpc2.py", []),
    "tdmpc2-residual": ("tdmpc2.py", ["--residual"]),
    "mppi": ("mppi.py", []),
}
# the env's sim-to-real gap settings (envs/config.py): late readings and commands, noisier
# sensors, tyres whose lateral force saturates at mu * normal load
GAP_ARGS = ["--env.obs-delay", "1", "--env.action-delay", "1", "--env.lidar-noise", "0.03",
            "--env.imu-noise", "0.05", "--env.tyre-model", "saturating"]
DONE = "done.json"


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None,
                   help="sweep folder (default runs/sweep_sim, or runs/sweep_gap with --gap)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), metavar="M",
                   help=f"methods to run, of: {' '.join(METHODS)}")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--total-episodes", type=int, default=200, help="episodes per run")
    p.add_argument("--workers", type=int, default=2, help="runs in parallel")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run (--threads)")
    p.add_argument("--gap", action="store_true", help="add the sim-to-real gap settings: "
                   + " ".join(GAP_ARGS))
    p.add_argument("--args", default="", help="extra flags for every run, one string")
    p.add_argument("--extra", action="append", default=[], metavar="METHOD=FLAGS",
                   help="extra flags for one method, e.g. --extra 'tdmpc2=--model-size 1' "
                        "(repeatable; a method's base name applies to its -residual variant too)")
    p.add_argument("--budget", action="append", default=[], metavar="METHOD=EPISODES",
                   help="another episode budget for one method (and its -residual variant), "
                        "e.g. --budget tdmpc2=40 (repeatable)")
    p.add_argument("--eval", type=int, default=0, metavar="EPISODES",
                   help="instead of training: evaluate every finished learner run that has no "
                        "eval yet with --eval-checkpoint for this many episodes (Fig. 5)")
    p.add_argument("--print-commands", action="store_true",
                   help="print one shell line per run not yet finished, and exit")
    a = p.parse_args(argv)
    bad = [m for m in a.methods if m not in METHODS]
    if bad:
        p.error(f"unknown method {bad[0]!r}; choose from {', '.join(METHODS)}")
    if a.total_episodes < 1 or a.workers < 1 or a.threads < 0:
        p.error("--total-episodes and --workers must be >= 1, --threads >= 0")
    extra = {}
    for e in a.extra:
        m, sep, flags = e.partition("=")
        base = m.removesuffix("-residual")
        if not sep or (m not in METHODS and base not in METHODS):
            p.error(f"--extra {e!r}: expected METHOD=FLAGS with METHOD one of {', '.join(METHODS)}")
        extra[m] = shlex.split(flags)
    a.extra = extra
    budget = {}
    for e in a.budget:
        m, sep, n = e.partition("=")
        if not sep or m.removesuffix("-residual") not in METHODS or not n.isdigit() or int(n) < 1:
            p.error(f"--budget {e!r}: expected METHOD=EPISODES (>= 1) with METHOD one of "
                    f"{', '.join(METHODS)}")
        budget[m] = int(n)
    a.budget = budget
    if a.out is None:
        a.out = os.path.join("runs", "sweep_gap" if a.gap else "sweep_sim")
    a.out = os.path.abspath(a.out)
    return a


def run_key(method: str, seed: int) -> str:
    return f"{method}__s{seed}"


def episodes_of(a: argparse.Namespace, method: str) -> int:
    return a.budget.get(method, a.budget.get(method.removesuffix("-residual"), a.total_episodes))


def command(a: argparse.Namespace, method: str, seed: int) -> list[str]:
    script, own = METHODS[method]
    cmd = [sys.executable, os.path.join(REPO, script), "--seed", str(seed),
           "--exp-name", method, "--total-episodes", str(episodes_of(a, method))]
    if script != "mppi.py":  # the baseline has no torch model
        cmd += ["--threads", str(a.threads)]
    cmd += own + (GAP_ARGS if a.gap else []) + shlex.split(a.args)
    base = method.removesuffix("-residual")
    cmd += a.extra.get(base, []) if base != method else []
    cmd += a.extra.get(method, [])
    return cmd


def progress(folder: str) -> tuple[str | None, int]:
    """(checkpoint path or None, episodes done) of the run inside a run folder."""
    ckpts = sorted(glob.glob(os.path.join(folder, "runs", "*", "checkpoint.pt")))
    ckpts = [c for c in ckpts if not os.path.dirname(c).endswith("_eval")]
    if ckpts:
        import torch
        try:
            return ckpts[-1], int(torch.load(ckpts[-1], map_location="cpu",
                                             weights_only=False)["episode"])
        except Exception:  # a broken checkpoint: start over
            return None, 0
    paths = glob.glob(os.path.join(folder, "runs", "*", "paths", "episode_*.npy"))
    return None, len(paths)


def status(a: argparse.Namespace, method: str, seed: int) -> tuple[str, str | None]:
    """'done' | 'resume' | 'new', and the checkpoint to resume."""
    folder = os.path.join(a.out, run_key(method, seed))
    if os.path.isfile(os.path.join(folder, DONE)):
        return "done", None
    ckpt, episodes = progress(folder)
    if episodes >= episodes_of(a, method):
        return "done", None
    return ("resume", ckpt) if ckpt else ("new", None)


def run_one(a: argparse.Namespace, method: str, seed: int) -> tuple[str, int, float]:
    folder = os.path.join(a.out, run_key(method, seed))
    state, ckpt = status(a, method, seed)
    if state == "done":
        if not os.path.isfile(os.path.join(folder, DONE)):  # finished but not marked
            with open(os.path.join(folder, DONE), "w") as f:
                json.dump({"command": None, "seconds": None, "rc": 0}, f)
        return run_key(method, seed), 0, 0.0
    cmd = command(a, method, seed)
    if state == "resume":
        cmd += ["--resume", ckpt]
    elif os.path.isdir(os.path.join(folder, "runs")):  # a partial run with no checkpoint
        shutil.rmtree(os.path.join(folder, "runs"))
    os.makedirs(folder, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS=str(max(a.threads, 1)))
    t0 = time.time()
    with open(os.path.join(folder, "log.txt"), "a") as log:
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        rc = subprocess.call(cmd, cwd=folder, stdout=log, stderr=subprocess.STDOUT, env=env)
    # wall-clock over all the attempts of this run (an interrupted run resumes)
    elapsed = os.path.join(folder, "elapsed.txt")
    seconds = time.time() - t0 + (float(open(elapsed).read()) if os.path.isfile(elapsed) else 0)
    with open(elapsed, "w") as f:
        f.write(f"{seconds:.1f}")
    if rc == 0:
        with open(os.path.join(folder, DONE), "w") as f:
            json.dump({"command": shlex.join(cmd), "seconds": seconds, "rc": rc,
                       "method": method, "seed": seed, "total_episodes": episodes_of(a, method),
                       "gap": a.gap, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}, f)
    return run_key(method, seed), rc, seconds


def eval_one(a: argparse.Namespace, method: str, seed: int) -> tuple[str, int, float]:
    """--eval-checkpoint of a finished run, in its folder (-> runs/{run_name}_eval)."""
    folder = os.path.join(a.out, run_key(method, seed))
    ckpt, _ = progress(folder)
    cmd = command(a, method, seed)[:2] + ["--eval-checkpoint", ckpt, "--eval-episodes",
                                          str(a.eval), "--seed", str(seed),
                                          "--threads", str(a.threads)]
    cmd += (GAP_ARGS if a.gap else []) + shlex.split(a.args)
    t0 = time.time()
    with open(os.path.join(folder, "eval_log.txt"), "w") as log:
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        rc = subprocess.call(cmd, cwd=folder, stdout=log, stderr=subprocess.STDOUT,
                             env=dict(os.environ, PYTHONPATH=REPO))
    return run_key(method, seed) + " eval", rc, time.time() - t0


def main(argv=None) -> int:
    a = parse(argv)
    jobs = [(m, s) for s in a.seeds for m in a.methods]
    if a.eval:
        jobs = [(m, s) for m, s in jobs if METHODS[m][0] != "mppi.py"
                and os.path.isfile(os.path.join(a.out, run_key(m, s), DONE))
                and not glob.glob(os.path.join(a.out, run_key(m, s), "runs", "*_eval"))]
        with ThreadPoolExecutor(a.workers) as pool:
            results = list(pool.map(lambda j: eval_one(a, *j), jobs))
        for key, rc, sec in results:
            print(f"{key}: {'ok' if rc == 0 else f'FAILED (rc {rc}), see eval_log.txt'} "
                  f"in {sec / 60:.1f} min", flush=True)
        return 1 if any(rc for _, rc, _ in results) else 0
    if a.print_commands:
        for m, s in jobs:
            state, ckpt = status(a, m, s)
            if state == "done":
                continue
            cmd = command(a, m, s) + (["--resume", ckpt] if ckpt else [])
            folder = os.path.join(a.out, run_key(m, s))
            print(f"mkdir -p {shlex.quote(folder)} && cd {shlex.quote(folder)} && "
                  f"PYTHONPATH={shlex.quote(REPO)} {shlex.join(cmd)} > log.txt 2>&1 && "
                  f"echo '{{\"rc\": 0}}' > {DONE}")
        return 0
    pending = [(m, s) for m, s in jobs if status(a, m, s)[0] != "done"]
    print(f"sweep {a.out}: {len(jobs)} runs, {len(jobs) - len(pending)} already done, "
          f"{len(pending)} to run on {a.workers} workers", flush=True)
    failed = 0
    t0 = time.time()
    with ThreadPoolExecutor(a.workers) as pool:
        futures = [pool.submit(run_one, a, m, s) for m, s in pending]
        for fut in as_completed(futures):
            key, rc, sec = fut.result()
            failed += rc != 0
            print(f"{key}: {'ok' if rc == 0 else f'FAILED (rc {rc}), see log.txt'} "
                  f"in {sec / 60:.1f} min (sweep {(time.time() - t0) / 60:.1f} min)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
