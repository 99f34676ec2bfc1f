"""Run the paper's simulation study: methods x seeds, on this machine or on a Slurm cluster.

    python tools/sweep.py --out runs/sweep_sim --seeds 1 2 3 --workers 2
    python tools/sweep.py --out runs/sweep_gap --gap --seeds 1 2
    python tools/sweep.py --launcher slurm --partition gpu --seeds 1 2 3 4 5 --dry-run
    python tools/sweep.py --out runs/sweep_sim --print-commands     # for a scheduler of your own

Every run gets its own folder OUT/{method}__s{seed} (the script runs there, so its TensorBoard
folder is OUT/{method}__s{seed}/runs/{run_name}); stdout/stderr go to log.txt after the command
line, and a finished run writes done.json (command, seconds, return code). A run with done.json,
or whose checkpoint / paths already reach the budget, is not redone; an interrupted learner
continues with --resume (in the sim exactly as if it had never stopped: the checkpoint holds
the car and the env too). Both launchers share that decision (status, run_one): --launcher local
runs it in a process pool here, --launcher slurm submits one submitit job per run that calls the
same run_one on a node (and again after a preemption or timeout: submitit requeues the job).
A run folder is locked while its run goes (OUT/{method}__s{seed}/.running), so a second sweep
over the same folder, started by mistake or to share the work, skips the runs that one holds.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import glob
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

import submitit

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
# what one Slurm job of a method asks for (a -residual variant asks what its base method does):
# MPPI is single-threaded (numpy and numba); PPO and SAC are small MLPs next to a single-threaded sim;
# TD-MPC2 plans with a 5M-parameter world model every step, which wants a GPU
RESOURCES = {"mppi": {"cpus": 1, "gpus": 0}, "ppo": {"cpus": 2, "gpus": 0},
             "sac": {"cpus": 2, "gpus": 0}, "tdmpc2": {"cpus": 4, "gpus": 1}}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None,
                   help="sweep folder (default runs/sweep_sim, or runs/sweep_gap with --gap)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), metavar="M",
                   help=f"methods to run, of: {' '.join(METHODS)}")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--total-episodes", type=int, default=200, help="episodes per run")
    p.add_argument("--workers", type=int, default=2, help="runs in parallel")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads per run (--threads); on Slurm a learner gets its job's CPUs")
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
                   help="instead of training: evaluate every finished learner run whose "
                        "inference run has not run to its end (one stopped part-way is driven "
                        "again from its start) with --eval-checkpoint for this many episodes "
                        "(Fig. 5); with --dry-run, print those inference runs and exit")
    p.add_argument("--print-commands", action="store_true",
                   help="print one shell line per run not yet finished, and exit")
    p.add_argument("--launcher", choices=("local", "slurm"), default="local",
                   help="local: a process pool here (--workers); slurm: one job per run through "
                        "submitit")
    p.add_argument("--dry-run", action="store_true",
                   help="print the runs not yet finished with their command and resources, and exit")
    s = p.add_argument_group("slurm (--launcher slurm)")
    s.add_argument("--partition", default=None, help="Slurm partition (default: the cluster's)")
    s.add_argument("--account", default=None, help="Slurm account to charge")
    s.add_argument("--qos", default=None, help="Slurm quality of service")
    s.add_argument("--time", type=int, default=240, metavar="MIN",
                   help="time limit per job in minutes; a job that hits it saves, is requeued "
                        "and resumes (up to --max-timeouts times)")
    s.add_argument("--cpus", type=int, default=None,
                   help="CPUs per job for every method (default per method: "
                        + ", ".join(f"{m} {r['cpus']}" for m, r in RESOURCES.items())
                        + "); the learners get as many torch --threads")
    s.add_argument("--gpus", type=int, default=None,
                   help="GPUs per job for every method (default: 1 for tdmpc2, 0 otherwise); "
                        "a learner with a GPU runs with --cuda")
    s.add_argument("--mem-gb", type=float, default=None, help="memory per job (default: the "
                   "cluster's)")
    s.add_argument("--resources", action="append", default=[], metavar="METHOD=KEY:V,...",
                   help="one method's own resources, keys cpus, gpus, time (min), mem (GB), e.g. "
                        "--resources tdmpc2=gpus:1,cpus:8,time:720 (repeatable; a base name "
                        "applies to its -residual variant too)")
    s.add_argument("--array-parallelism", type=int, default=32, metavar="N",
                   help="at most N jobs of one method run at a time (each method is one job "
                        "array)")
    s.add_argument("--max-timeouts", type=int, default=5,
                   help="requeues after hitting --time before a job gives up (preemptions do not "
                        "count)")
    s.add_argument("--wait", action="store_true",
                   help="stay until every job has ended and report each, as --launcher local does")
    s.add_argument("--cluster", choices=("slurm", "local"), default="slurm",
                   help="submitit's executor: slurm, or local to run the same jobs as processes "
                        "on this machine (to try the Slurm path without a cluster; implies --wait)")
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
    resources = {}
    for e in a.resources:
        m, sep, spec = e.partition("=")
        pairs = [(k, _resource(k, v)) for k, _, v in (kv.partition(":") for kv in spec.split(","))]
        if not sep or m.removesuffix("-residual") not in METHODS or any(v is None for _, v in pairs):
            p.error(f"--resources {e!r}: expected METHOD=KEY:VALUE,... with KEY cpus or time "
                    f"(>= 1), gpus (>= 0) or mem (GB, > 0), and METHOD one of {', '.join(METHODS)}")
        resources.setdefault(m, {}).update(pairs)
    a.resources = resources
    if (a.time < 1 or a.array_parallelism < 1 or (a.cpus is not None and a.cpus < 1)
            or (a.gpus or 0) < 0 or (a.mem_gb is not None and a.mem_gb <= 0) or a.max_timeouts < 0):
        p.error("--time, --array-parallelism and --cpus must be >= 1, --mem-gb > 0, --gpus and "
                "--max-timeouts >= 0")
    if a.cluster == "local":
        a.wait = True  # the jobs are children of this process's submitit controllers
    if a.out is None:
        a.out = os.path.join("runs", "sweep_gap" if a.gap else "sweep_sim")
    a.out = os.path.abspath(a.out)
    return a


def _resource(key: str, value: str) -> int | float | None:
    """One --resources value, or None where it is not one."""
    try:
        v = float(value) if key == "mem" else int(value)
    except ValueError:
        return None
    ok = {"cpus": v >= 1, "time": v >= 1, "gpus": v >= 0, "mem": v > 0}.get(key, False)
    return v if ok else None


def run_key(method: str, seed: int) -> str:
    return f"{method}__s{seed}"


def episodes_of(a: argparse.Namespace, method: str) -> int:
    return a.budget.get(method, a.budget.get(method.removesuffix("-residual"), a.total_episodes))


def resources_of(a: argparse.Namespace, method: str) -> dict:
    """One Slurm job's cpus, gpus, time (min) and mem (GB or None): the method's defaults, then
    --cpus/--gpus/--time/--mem-gb, then --resources of its base name, then of the method."""
    base = method.removesuffix("-residual")
    r = dict(RESOURCES[base], time=a.time, mem=a.mem_gb)
    r.update({k: v for k, v in (("cpus", a.cpus), ("gpus", a.gpus)) if v is not None})
    r.update(a.resources.get(base, {}))
    r.update(a.resources.get(method, {}) if method != base else {})
    return r


def threads_of(a: argparse.Namespace, method: str) -> int:
    """torch threads of a run: --threads here, the job's CPUs on Slurm."""
    return resources_of(a, method)["cpus"] if a.launcher == "slurm" else a.threads


def command(a: argparse.Namespace, method: str, seed: int) -> list[str]:
    script, own = METHODS[method]
    cmd = [sys.executable, os.path.join(REPO, script), "--seed", str(seed),
           "--exp-name", method, "--total-episodes", str(episodes_of(a, method))]
    if script != "mppi.py":  # the baseline has no torch model
        cmd += ["--threads", str(threads_of(a, method))]
        if a.launcher == "slurm" and resources_of(a, method)["gpus"] > 0:
            cmd += ["--cuda"]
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


def planned(a: argparse.Namespace, method: str, seed: int) -> tuple[str, list[str] | None]:
    """What a sweep does with one run: ('done', None), or 'new' / 'resume' and its command."""
    state, ckpt = status(a, method, seed)
    if state == "done":
        return state, None
    return state, command(a, method, seed) + (["--resume", ckpt] if ckpt else [])


ELAPSED_EVERY = 5.0  # seconds between writes of a running run's elapsed.txt
# a run folder's lock, held (flock) by the sweep that runs it: a second sweep over the same folder
# skips the run instead of resuming the same checkpoint beside it, or deleting a run that has
# not saved one yet; the OS drops the lock when its process dies, however it dies
LOCK = ".running"


@contextlib.contextmanager
def run_lock(folder: str):
    """The run folder's lock: yields its open file (pass its fileno() to the script, so that a
    script that outlives its sweep still holds it), or None while another process holds it."""
    with open(os.path.join(folder, LOCK), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield None
            return
        yield lock


def run_one(a: argparse.Namespace, method: str, seed: int, header: str = "",
            on_start=None, preexec_fn=None) -> tuple[str, int | None, float]:
    """Run, resume or skip one run in its folder. Both launchers call this (Slurm's inside the
    job, so a requeued job decides afresh); on_start gets the script's Popen. rc None: another
    sweep holds the run's lock, so this one left it alone."""
    folder = os.path.join(a.out, run_key(method, seed))
    os.makedirs(folder, exist_ok=True)
    with run_lock(folder) as lock:
        if lock is None:
            return run_key(method, seed), None, 0.0
        return _run_locked(a, method, seed, folder, header, on_start, preexec_fn, lock.fileno())


def _run_locked(a, method, seed, folder, header, on_start, preexec_fn,
                lock_fd: int) -> tuple[str, int, float]:
    state, cmd = planned(a, method, seed)
    if state == "done":
        if not os.path.isfile(os.path.join(folder, DONE)):  # finished but not marked
            with open(os.path.join(folder, DONE), "w") as f:
                json.dump({"command": None, "seconds": None, "rc": 0}, f)
        return run_key(method, seed), 0, 0.0
    if state == "new" and os.path.isdir(os.path.join(folder, "runs")):  # partial, no checkpoint
        shutil.rmtree(os.path.join(folder, "runs"))
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS=str(max(threads_of(a, method), 1)))
    elapsed = os.path.join(folder, "elapsed.txt")
    before = float(open(elapsed).read()) if os.path.isfile(elapsed) else 0.0  # earlier attempts
    t0 = time.time()

    def keep_elapsed() -> float:
        seconds = before + time.time() - t0
        with open(elapsed, "w") as f:
            f.write(f"{seconds:.1f}")
        return seconds

    try:
        with open(os.path.join(folder, "log.txt"), "a") as log:
            log.write(f"{header}$ {shlex.join(cmd)}\n")
            log.flush()
            # the script shares the lock: a script that outlives its sweep still holds the run
            with subprocess.Popen(cmd, cwd=folder, stdout=log, stderr=subprocess.STDOUT, env=env,
                                  preexec_fn=preexec_fn, pass_fds=(lock_fd,)) as proc:
                if on_start is not None:
                    on_start(proc)
                while True:  # on disk as it goes: a SIGKILL (a session's or a node's end)
                    try:      # skips the finally below
                        rc = proc.wait(timeout=ELAPSED_EVERY)
                        break
                    except subprocess.TimeoutExpired:
                        keep_elapsed()
    finally:  # also when a preempted job exits from here: wall-clock over all attempts
        seconds = keep_elapsed()
    if rc == 0:
        with open(os.path.join(folder, DONE), "w") as f:
            json.dump({"command": shlex.join(cmd), "seconds": seconds, "rc": rc,
                       "method": method, "seed": seed, "total_episodes": episodes_of(a, method),
                       "gap": a.gap, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}, f)
    return run_key(method, seed), rc, seconds


EVAL_LOG = "eval_log.txt"
EVAL_END = "eval mean return"  # the learners' last line of an inference run, printed once it ends


def eval_finished(folder: str) -> bool:
    """Whether a run's inference run ran to its end. Its runs/*_eval folder alone does not say:
    an inference run stopped part-way (a session's end) leaves one with some episodes in it."""
    try:
        with open(os.path.join(folder, EVAL_LOG)) as f:
            return any(line.startswith(EVAL_END) for line in f)
    except FileNotFoundError:
        return False


def eval_command(a: argparse.Namespace, method: str, seed: int) -> list[str]:
    ckpt, _ = progress(os.path.join(a.out, run_key(method, seed)))
    cmd = command(a, method, seed)[:2] + ["--eval-checkpoint", ckpt, "--eval-episodes",
                                          str(a.eval), "--seed", str(seed),
                                          "--threads", str(a.threads)]
    return cmd + (GAP_ARGS if a.gap else []) + shlex.split(a.args)


def eval_one(a: argparse.Namespace, method: str, seed: int) -> tuple[str, int | None, float]:
    """--eval-checkpoint of a finished run, in its folder (-> runs/{run_name}_eval). rc None:
    another sweep holds the run's lock (it is evaluating it), so this one left it alone."""
    key = run_key(method, seed)
    folder = os.path.join(a.out, key)
    with run_lock(folder) as lock:
        if lock is None:
            return key, None, 0.0
        if eval_finished(folder):  # by a sweep that held the lock until just now
            return key, 0, 0.0
        cmd = eval_command(a, method, seed)
        # an unfinished inference run is driven again from its start (10 episodes take
        # minutes): its folder goes first, or the new run's events would land beside the old's
        for stale in glob.glob(os.path.join(folder, "runs", "*_eval")):
            print(f"{key} eval: removing the unfinished inference run {os.path.relpath(stale, a.out)}",
                  flush=True)
            shutil.rmtree(stale)
        t0 = time.time()
        with open(os.path.join(folder, EVAL_LOG), "w") as log:
            log.write(f"$ {shlex.join(cmd)}\n")
            log.flush()
            rc = subprocess.call(cmd, cwd=folder, stdout=log, stderr=subprocess.STDOUT,
                                 env=dict(os.environ, PYTHONPATH=REPO), pass_fds=(lock.fileno(),))
        return key, rc, time.time() - t0


# --------------------------------------------------------------- the Slurm launcher (submitit)
STOP_GRACE_S = 60  # the script's time to save after SIGTERM (submitit warns 90 s before --time)


def _ignore_preemption_signals() -> None:
    """In the script's process before exec: Slurm sends its warning signal (USR2 for submitit)
    to every process of the job, and by default it would kill the script mid-episode; stopping
    the script is the job's to do (SIGTERM: it stops the car; in the sim the checkpoint of its last
    whole episode stays, so the resume is exact)."""
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


def stop_script(pid: int, grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM the script and wait until it has exited (SIGKILL after grace_s; its last
    checkpoint is written atomically), without reaping it: the Popen.wait() that this signal
    handler interrupted still owns the child."""
    try:
        os.kill(pid, signal.SIGTERM)
        deadline = time.time() + grace_s
        while os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
            if time.time() > deadline:
                os.kill(pid, signal.SIGKILL)
                deadline = float("inf")
            time.sleep(0.1)
    except (ProcessLookupError, ChildProcessError):  # already gone
        pass


class SlurmRun(submitit.helpers.Checkpointable):
    """One run as a submitit job: run_one on the node. On preemption or near --time submitit
    calls checkpoint() in the job: it stops the script (whose last checkpoint stays) and returns
    the same call, which submitit requeues; the requeued run_one then resumes the checkpoint."""

    def __init__(self) -> None:
        self.pid = None  # the script's, while it runs

    def __call__(self, a: argparse.Namespace, method: str, seed: int) -> tuple[str, int, float]:
        env = submitit.JobEnvironment()
        header = (f"# submitit job {env.job_id} on {env.hostname} (pid {os.getpid()}), its log "
                  f"{os.path.join(a.out, 'slurm', env.job_id)}_0_log.*\n")
        key, rc, seconds = run_one(a, method, seed, header, on_start=self._started,
                                   preexec_fn=_ignore_preemption_signals)
        self.pid = None
        if rc is None:
            raise RuntimeError(f"{key}: another sweep or job is running it (it holds "
                               f"{os.path.join(a.out, key, LOCK)}); this job did nothing")
        if rc != 0:  # the job ends FAILED; a rerun of the sweep resumes what was saved
            raise RuntimeError(f"{key}: the script exited with rc {rc}, see "
                               f"{os.path.join(a.out, key, 'log.txt')}")
        return key, rc, seconds

    def _started(self, proc: subprocess.Popen) -> None:
        self.pid = proc.pid

    def checkpoint(self, a: argparse.Namespace, method: str, seed: int):
        if self.pid is not None:
            stop_script(self.pid)
            self.pid = None
        return super().checkpoint(a, method, seed)  # the same call, requeued by submitit


def executor(a: argparse.Namespace, method: str) -> submitit.AutoExecutor:
    """The submitit executor of one method's job array (its jobs' logs in OUT/slurm)."""
    r = resources_of(a, method)
    ex = submitit.AutoExecutor(folder=os.path.join(a.out, "slurm"), cluster=a.cluster,
                               slurm_max_num_timeout=a.max_timeouts)
    ex.update_parameters(name=f"{os.path.basename(a.out)}-{method}", timeout_min=r["time"],
                         cpus_per_task=r["cpus"], gpus_per_node=r["gpus"] or None,
                         mem_gb=r["mem"], slurm_partition=a.partition, slurm_account=a.account,
                         slurm_qos=a.qos, slurm_array_parallelism=a.array_parallelism)
    return ex


def describe(a: argparse.Namespace, method: str) -> str:
    """A job's resources, as --dry-run prints them."""
    if a.launcher == "local":
        return f"local, 1 of {a.workers} workers"
    r = resources_of(a, method)
    return ", ".join([f"cpus {r['cpus']}", f"gpus {r['gpus']}", f"{r['time']} min"]
                     + ([f"mem {r['mem']:g} GB"] if r["mem"] is not None else [])
                     + [f"{k} {v}" for k, v in (("partition", a.partition),
                                                ("account", a.account), ("qos", a.qos)) if v])


def launch_slurm(a: argparse.Namespace, pending: list[tuple[str, int]]) -> int:
    keys, jobs = {}, []
    for method in a.methods:  # one array per method: its resources, its throttle
        runs = [(m, s) for m, s in pending if m == method]
        if not runs:
            continue
        ex = executor(a, method)
        try:
            with ex.batch():
                batch = [ex.submit(SlurmRun(), a, m, s) for m, s in runs]
        except Exception as e:  # sbatch refused (bad partition, account, ...)
            why = (str(e).strip().splitlines() or [type(e).__name__])[-1]
            sys.exit(f"error: submitting the {method} jobs failed ({len(jobs)} jobs of other "
                     f"methods were submitted): {why}")
        for (m, s), job in zip(runs, batch):
            keys[job.job_id] = run_key(m, s)
            print(f"{run_key(m, s)}: job {job.job_id} [{describe(a, m)}]", flush=True)
        jobs += batch
    if not a.wait:
        print(f"submitted {len(jobs)} jobs (squeue --me); each run logs to OUT/<run>/log.txt; "
              "rerunning this command skips finished runs and resumes the others", flush=True)
        return 0
    failed = 0
    t0 = time.time()
    for job in submitit.helpers.as_completed(jobs, poll_frequency=1 if a.cluster == "local" else 60):
        key = keys[job.job_id]
        try:
            _, _, sec = job.result()
            print(f"{key}: ok in {sec / 60:.1f} min (sweep {(time.time() - t0) / 60:.1f} min)",
                  flush=True)
        except Exception as e:
            failed += 1
            why = (str(e).strip().splitlines() or [type(e).__name__])[-1]
            print(f"{key}: FAILED ({why}); job log {job.paths.stderr}", flush=True)
    return 1 if failed else 0


def main(argv=None) -> int:
    a = parse(argv)
    if a.launcher == "slurm" and a.eval:
        sys.exit("error: --eval runs here, with --launcher local (a few episodes per run)")
    missing = [c for c in ("sbatch", "srun") if shutil.which(c) is None]  # submitit needs both
    if a.launcher == "slurm" and a.cluster == "slurm" and not (a.dry_run or a.print_commands) \
            and missing:
        sys.exit(f"error: --launcher slurm: no {' or '.join(missing)} on PATH, so no Slurm cluster "
                 "to submit to (run it on the cluster's login node; --dry-run shows the jobs here)")
    jobs = [(m, s) for s in a.seeds for m in a.methods]
    if a.eval:
        learners = [(m, s) for m, s in jobs if METHODS[m][0] != "mppi.py"]
        trained = [(m, s) for m, s in learners
                   if os.path.isfile(os.path.join(a.out, run_key(m, s), DONE))]
        jobs = [(m, s) for m, s in trained
                if not eval_finished(os.path.join(a.out, run_key(m, s)))]
        print(f"sweep {a.out} --eval {a.eval}: {len(trained)} of {len(learners)} learner runs "
              f"trained, {len(trained) - len(jobs)} already evaluated, {len(jobs)} to evaluate",
              flush=True)
        if a.dry_run:
            for m, s in jobs:
                print(f"{run_key(m, s)} eval: {shlex.join(eval_command(a, m, s))}")
            return 0
        with ThreadPoolExecutor(a.workers) as pool:
            results = list(pool.map(lambda j: eval_one(a, *j), jobs))
        for key, rc, sec in results:
            if rc is None:
                print(f"{key} eval: skipped, another sweep is running it (it holds "
                      f"{os.path.join(a.out, key, LOCK)})", flush=True)
                continue
            print(f"{key} eval: {'ok' if rc == 0 else f'FAILED (rc {rc}), see eval_log.txt'} "
                  f"in {sec / 60:.1f} min", flush=True)
        return 1 if any(rc for _, rc, _ in results) else 0
    if a.print_commands:
        for m, s in jobs:
            state, cmd = planned(a, m, s)
            if state == "done":
                continue
            folder = os.path.join(a.out, run_key(m, s))
            print(f"mkdir -p {shlex.quote(folder)} && cd {shlex.quote(folder)} && "
                  f"PYTHONPATH={shlex.quote(REPO)} {shlex.join(cmd)} > log.txt 2>&1 && "
                  f"echo '{{\"rc\": 0}}' > {DONE}")
        return 0
    pending = [(m, s) for m, s in jobs if status(a, m, s)[0] != "done"]
    where = (f"on {a.workers} workers" if a.launcher == "local" else
             "as submitit jobs on this machine" if a.cluster == "local" else
             f"as Slurm jobs (one array per method, at most {a.array_parallelism} running each)")
    print(f"sweep {a.out}: {len(jobs)} runs, {len(jobs) - len(pending)} already done, "
          f"{len(pending)} to run {where}", flush=True)
    if a.dry_run:
        for m, s in pending:
            print(f"{run_key(m, s)} [{describe(a, m)}] {shlex.join(planned(a, m, s)[1])}")
        return 0
    if a.launcher == "slurm":
        return launch_slurm(a, pending)
    failed = 0
    t0 = time.time()
    with ThreadPoolExecutor(a.workers) as pool:
        futures = [pool.submit(run_one, a, m, s) for m, s in pending]
        for fut in as_completed(futures):
            key, rc, sec = fut.result()
            if rc is None:
                print(f"{key}: skipped, another sweep is running it (it holds "
                      f"{os.path.join(a.out, key, LOCK)})", flush=True)
                continue
            failed += rc != 0
            print(f"{key}: {'ok' if rc == 0 else f'FAILED (rc {rc}), see log.txt'} "
                  f"in {sec / 60:.1f} min (sweep {(time.time() - t0) / 60:.1f} min)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
