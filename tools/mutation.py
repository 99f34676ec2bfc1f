"""Mutation testing with mutmut (requirements-dev.txt): how many small deliberate bugs in a
module the fast tests catch, per module, with the survivors listed.

    nice -n 10 python tools/mutation.py vesc            # one target (a few minutes)
    nice -n 10 python tools/mutation.py vesc hokuyo mdp
    nice -n 10 python tools/mutation.py                 # every target (slow: see the README)
    python tools/mutation.py --list

Each target mutates one file (only the functions named by its patterns, where it has any) and
runs only the fast tests that exercise it: no end-to-end script runs, no device emulators.
The run happens in a scratch copy of the working tree (/tmp/mutation/<target>), never in the
repository, because mutmut writes its mutants and its config next to the code. Not part of
CI: a run takes minutes to hours. Exit status 0 when every target reaches --min-score.
Timeouts count as killed (mutmut's rule: the mutant made the tests hang).

Each target's result (score, survivors with their diffs, the commit, date, load and time) is
saved to runs/mutation/<target>.json; `--report FILE` writes the table of all saved results
(the README's figures come from it), and `--collect` re-reads the results of targets already
run (their scratch copies) without running anything.

    python tools/mutation.py --report docs/mutation.md
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CODE = ["envs", "hardware", "mppi.py", "sac.py", "ppo.py", "tdmpc2.py"]
RESULTS = os.path.join(REPO, "runs", "mutation")  # one <target>.json per target run
COMMIT_FILE = ".mutation_commit"  # in the scratch copy: the commit its files came from

SAC_UNIT = ("td_target or critic_loss or policy_loss or actor_step or temperature or polyak "
            "or log_prob or scales or replay_buffer")
PPO_UNIT = "hand or bootstrap or surrogate or better or action_mapping or gae"
# the update rules' tests on stub models and hand-made batches (tests/test_tdmpc2.py)
TDMPC2_UNIT = "rule"
TDMPC2_RULES = [("TDMPC2", "td_target"), ("TDMPC2", "world_model_loss"), ("TDMPC2", "policy_loss"),
                ("TDMPC2", "estimate_value"), ("WorldModel", "q")]

# (the lockstep test against the study's commit runs two envs for a few hundred steps: 10 s)
MPPI_FAST = "not reset_policy_ and not default_track and not lockstep"

# the codecs' fuzz tests of 500-2000 examples each: a minute per mutant of the decoder under
# load; left out, they can only lower the score (their decisive cases are explicit tests)
SLOW_PROPERTIES = ["random_bytes_never_raises", "frame_between_garbage", "corrupted_or_truncated",
                   "only_raise_their_error", "split_across_arbitrary_reads", "raise_only_scip_error"]

# name -> (file to mutate, pytest arguments, mutant-name patterns (None: the whole file))
TARGETS = {
    "vesc": ("hardware/vesc.py", ["tests/test_vesc.py", "tests/test_codecs_strict.py", "-k",
                                  "not " + " and not ".join(SLOW_PROPERTIES)],
             # the codec and the conversions; VescSerial is the I/O thread (tests/test_car.py)
             ["hardware.vesc.x_*", "hardware.vesc.xǁFrameDecoderǁ*"]),
    "hokuyo": ("hardware/hokuyo.py",
               ["tests/test_hokuyo.py", "tests/test_codecs_strict.py", "-k",
                "not client and not emulator and not " + " and not ".join(SLOW_PROPERTIES)],
               # the SCIP codec; HokuyoClient is the TCP client (emulator tests)
               ["hardware.hokuyo.x_*", "hardware.hokuyo.xǁReplyFramerǁ*",
                "hardware.hokuyo.xǁReplyǁ*"]),
    # all of tests/test_mdp.py but gymnasium's env checker (it drives the real MPPI base policy);
    # the render tests stay in (a frame takes milliseconds): they alone call render
    "mdp": ("envs/mdp.py", ["tests/test_mdp.py", "-k", "not env_checker"], None),
    # the run log (ticklog.py: the ROS 2 message encoders, the MCAP writer and reader) with its
    # fast tests; not the 5 s test that drives the real MPPI through a whole log
    # (_msgdef and _cdr_struct run once at import, where mutmut cannot tell which test uses
    # them: its "no tests"; the encoders they build are checked byte for byte against the
    # library's own by test_the_fast_encoders_write_the_library_s_bytes)
    "ticklog": ("envs/ticklog.py", ["tests/test_ticklog.py", "-k", "not mppi_log_ticks"],
                [f"envs.ticklog.x_{f}__mutmut_*" for f in (
                    "_stamp", "_head", "encode_drive", "encode_imu", "encode_tick", "encode_scan",
                    "next_log_path", "_jsonable", "attach", "read_log", "recover")]
                + ["envs.ticklog.xǁTickLogǁ*"]),
    # the frame of render_mode="rgb_array" (the render tests of tests/test_mdp.py)
    "render": ("envs/render.py", ["tests/test_mdp.py", "-k", "render"], None),
    # the package's front door (make, base_policy, indicator, the printed and logged strings)
    "envs_init": ("envs/__init__.py", ["tests/test_envs_api.py"], None),
    # the real car's settings and what a resumed run takes from the command line (no device:
    # make_real_car's connect is hardware/car.py, which runs against emulated devices)
    "real": ("envs/real.py", ["tests/test_real_config.py", "tests/test_car.py", "-k",
                              "accepted or refused or negative or command_box or given_flags "
                              "or resume_takes or resume_notes"], None),
    # the joystick event codec and reader thread (its tests on a pseudo-terminal)
    "gamepad": ("hardware/gamepad.py", ["tests/test_gamepad.py", "tests/test_car.py", "-k",
                                        "joystick or gamepad"], None),
    # the real car's control loop and its safety (watchdog, clamps, holds, the stop on every
    # exit path) against the emulated devices of tests/test_car.py, in real time: slow (its
    # tests take about 35 s a pass, most of it waiting on 20 ms ticks). Not the tests that
    # drive the car from a child process (signals, a frozen process): mutmut's trampolines in
    # the child hang its SIGINT path, and it cannot see what a child covers anyway
    "car": ("hardware/car.py", ["tests/test_car.py", "-k", "not joystick_event_codec and not "
                                "signals_and_an_unhandled and not frozen_process"], None),
    "config": ("envs/config.py", ["tests/test_config_strict.py", "tests/test_mdp.py", "-k",
                                  "bad_settings or accepted or refused or overrides"], None),
    "sim": ("envs/sim.py", ["tests/test_sim.py"], None),
    # mppi.py in two targets of a few hundred mutants each: the planner's rules (the collision
    # indicator, the contact side, the cost terms of rollout_reward, solve's reset rules and
    # update) and its model (the cost map and the kinematic prediction). Not the baseline
    # script (main, drive_episode: tests/test_user_facing.py), not the closed-loop resets and
    # laps (seconds to minutes each). mutmut skips decorated functions, so not the compiled
    # loops (@_jit) either: tests/test_mppi_compiled.py holds them bit for bit against the
    # numpy formulation
    "mppi": ("mppi.py", ["tests/test_mppi.py", "tests/test_mppi_compiled.py", "-k", MPPI_FAST],
             [f"mppi.x_{f}__mutmut_*" for f in ("footprint_circles", "capsule_returns",
                                                 "collision_indicator")]
             + [f"mppi.xǁMPPIǁ{f}__mutmut_*" for f in ("rollout_reward", "solve", "reset")]),
    "mppi_model": ("mppi.py", ["tests/test_mppi.py", "tests/test_mppi_compiled.py", "-k",
                             MPPI_FAST],
                   [f"mppi.xǁCostMapǁ{f}__mutmut_*" for f in ("__init__", "build", "lookup",
                                                               "footprint")]
                   + ["mppi.xǁMPPIǁpredict__mutmut_*"]),
    "sac": ("sac.py", ["tests/test_sac.py", "-k", SAC_UNIT],
            [f"sac.x_{f}__mutmut_*" for f in ("td_target", "critic_loss", "policy_loss",
                                              "temperature_loss", "polyak_update")]),
    "ppo": ("ppo.py", ["tests/test_ppo.py", "-k", PPO_UNIT],
            [f"ppo.x_{f}__mutmut_*" for f in ("gae", "clipped_surrogate", "value_loss",
                                              "episode_bootstrap", "ppo_update")]),
    # the TD target, the world-model losses, the policy prior's loss, the planner's scoring and
    # the Q ensemble's head reduction (min / mean of two random heads)
    "tdmpc2": ("tdmpc2.py", ["tests/test_tdmpc2.py", "-k", TDMPC2_UNIT],
               [f"tdmpc2.xǁ{c}ǁ{f}__mutmut_*" for c, f in TDMPC2_RULES]),
}


def setup_cfg(path: str, tests: list[str], timeout_constant: float = 10.0) -> str:
    def lines(items):
        return "".join(f"\n    {x}" for x in items)
    return (f"[mutmut]\nsource_paths ={lines(CODE)}\nonly_mutate =\n    {path}\n"
            f"also_copy ={lines(['pytest.ini'])}\n"
            f"pytest_add_cli_args_test_selection ={lines(tests)}\n"
            # torch and the threads of the codec tests: fork each mutant from a clean server
            "process_isolation = forkserver\n"
            # a mutant is stopped after 3 x (its tests' time + 10 s) of wall time (mutmut: 15 x
            # (time + 1 s)): a loop made endless (i += 1 -> i = 1) costs 30 s, not minutes, and
            # a fast test forked on a loaded machine still gets 30 s, so no false timeouts
            # (on a machine whose cores are taken by other work, raise --timeout-constant)
            f"timeout_multiplier = 3.0\ntimeout_constant = {timeout_constant}\n")


def scratch_copy(target: str) -> str:
    """The tracked and untracked (not ignored) files of the working tree, copied."""
    work = os.path.join("/tmp/mutation", target)
    shutil.rmtree(work, ignore_errors=True)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for f in files:
        if os.path.isfile(os.path.join(REPO, f)):
            os.makedirs(os.path.join(work, os.path.dirname(f)), exist_ok=True)
            shutil.copy2(os.path.join(REPO, f), os.path.join(work, f))
    commit = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"], cwd=REPO,
                            capture_output=True, text=True).stdout.strip() or "unknown"
    with open(os.path.join(work, COMMIT_FILE), "w") as f:
        f.write(commit + "\n")
    return work


def run_target(target: str, children: int, timeout_constant: float = 10.0) -> dict:
    path, tests, patterns = TARGETS[target]
    work = scratch_copy(target)
    with open(os.path.join(work, "setup.cfg"), "w") as f:
        f.write(setup_cfg(path, tests, timeout_constant))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    t0 = time.time()
    p = subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(children),
                        *(patterns or [])], cwd=work, env=env, capture_output=True, text=True)
    seconds = time.time() - t0
    if p.returncode != 0:
        sys.exit(f"error: mutmut failed on {target} (see {work}):\n{(p.stdout + p.stderr)[-3000:]}")
    r = collect(target, seconds)
    r.update(children=children, load=round(os.getloadavg()[0], 1))
    return r


def collect(target: str, seconds: float | None = None) -> dict:
    """The score and survivors of a target from its scratch copy's mutmut results."""
    path, _, patterns = TARGETS[target]
    work = os.path.join("/tmp/mutation", target)
    if not os.path.isdir(os.path.join(work, "mutants")):
        sys.exit(f"error: no mutmut results for {target} in {work}: run the target first")
    try:
        with open(os.path.join(work, COMMIT_FILE)) as f:
            commit = f.read().strip()
    except OSError:
        commit = "unknown"
    res = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=work,
                         capture_output=True, text=True, check=True).stdout
    status = dict(re.findall(r"^\s+(\S+): (.+)$", res, re.M))
    if patterns:  # mutmut generates mutants for the whole file; count the selected ones
        rx = re.compile("|".join(re.escape(x).replace(r"\*", ".*") for x in patterns) + "$")
        status = {k: v for k, v in status.items() if rx.match(k)}
    killed = sum(v in ("killed", "timeout", "caught by type check") for v in status.values())
    timeouts = sum(v == "timeout" for v in status.values())
    counted = sum(v not in ("skipped", "not checked") for v in status.values())
    survivors = sorted(k for k, v in status.items() if v not in ("killed", "timeout", "skipped",
                                                                  "caught by type check"))
    diffs = {k: mutant_diff(k, work) for k in survivors}
    # a survivor that only rewrites the text of a raised error's message is counted apart:
    # the tests check which error is raised, not its wording
    message = [k for k in survivors if is_message_only(diffs[k])]
    return {"target": target, "file": path, "killed": killed, "counted": counted,
            "timeouts": timeouts, "score": 100.0 * killed / max(counted, 1), "seconds": seconds,
            "message": len(message),
            "score_behaviour": 100.0 * killed / max(counted - len(message), 1),
            "commit": commit, "date": results_date(work),
            "survivors": [(k, status[k], k in message, diffs[k]) for k in survivors]}


def results_date(work: str) -> str:
    """The day mutmut last wrote a verdict in this scratch copy."""
    metas = [os.path.join(d, f) for d, _, fs in os.walk(os.path.join(work, "mutants"))
             for f in fs if f.endswith(".meta")]
    return time.strftime("%Y-%m-%d", time.localtime(max(map(os.path.getmtime, metas), default=0)))


def save(r: dict) -> str:
    os.makedirs(RESULTS, exist_ok=True)
    out = os.path.join(RESULTS, f"{r['target']}.json")
    with open(out, "w") as f:
        json.dump(r, f, indent=1, ensure_ascii=False)
    return out


def report(results: list[dict]) -> str:
    """A markdown table of saved results, then each target's survivors with their diffs."""
    lines = ["# Mutation testing: the saved results", "",
             "Written by `python tools/mutation.py --report` from runs/mutation (mutmut runs of "
             "the commit each row names; time with the 1-minute load average at its end).", "",
             "| target | file | commit | date | mutants | killed | score | without message text "
             "| time (load) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        t = "?" if r.get("seconds") is None else f"{r['seconds'] / 60:.1f} min"
        if r.get("load") is not None:
            t += f" ({r['load']})"
        lines.append(f"| `{r['target']}` | `{r['file']}` | {r['commit']} | {r['date']} | "
                     f"{r['counted']} | {r['killed']} ({r['timeouts']} by timeout) | "
                     f"{r['score']:.1f}% | {r['score_behaviour']:.1f}% | {t} |")
    for r in results:
        lines += ["", f"### {r['target']}: {len(r['survivors'])} survivors", ""]
        for name, status, message, diff in r["survivors"]:
            lines.append(f"- {status}{' (message text)' if message else ''}: `{name}`")
            lines += [f"  `{x[0]} {x[1:].strip()}`" for x in diff if x[1:].strip()]
    return "\n".join(lines) + "\n"


def load_results(targets: list[str] | None = None) -> list[dict]:
    names = targets or [t for t in TARGETS if os.path.exists(os.path.join(RESULTS, f"{t}.json"))]
    out = []
    for t in names:
        try:
            with open(os.path.join(RESULTS, f"{t}.json")) as f:
                out.append(json.load(f))
        except OSError:
            sys.exit(f"error: no saved result for {t} in {RESULTS}: run the target first")
    return out


def mutant_diff(name: str, work: str) -> list[str]:
    """The changed lines of one mutant (- original, + mutant)."""
    out = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=work,
                         capture_output=True, text=True).stdout
    return [x for x in out.splitlines() if x[:1] in "-+" and x[:3] not in ("---", "+++")]


def is_message_only(diff: list[str]) -> bool:
    removed = [x[1:].strip() for x in diff if x.startswith("-")]
    return bool(removed) and removed[0].startswith("raise ")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("targets", nargs="*", help=f"some of: {', '.join(TARGETS)} (default: all)")
    ap.add_argument("--list", action="store_true", help="list the targets and exit")
    ap.add_argument("--children", type=int, default=1, help="mutants tested in parallel")
    ap.add_argument("--min-score", type=float, default=90.0,
                    help="percent per target, message-text mutants not counted")
    ap.add_argument("--diffs", action="store_true", help="print each survivor's diff")
    ap.add_argument("--timeout-constant", type=float, default=10.0,
                    help="seconds added to each mutant's test time before x3 (a loaded machine "
                         "needs more: a false timeout counts as killed)")
    ap.add_argument("--collect", action="store_true",
                    help="re-read the results of targets already run (their scratch copies "
                         "under /tmp/mutation) and save them, without running mutmut")
    ap.add_argument("--report", metavar="FILE",
                    help="write the table of every saved result (runs/mutation) to FILE and exit")
    a = ap.parse_args()
    if a.report:
        results = load_results(a.targets or None)
        if not results:
            sys.exit(f"error: no saved results in {RESULTS}: run a target first")
        with open(a.report, "w") as f:
            f.write(report(results))
        print(f"{len(results)} targets: {a.report}")
        return
    if a.list:
        for name, (path, tests, patterns) in TARGETS.items():
            print(f"{name:8s} {path:20s} {' '.join(tests)}")
        return
    unknown = [t for t in a.targets if t not in TARGETS]
    if unknown:
        sys.exit(f"error: unknown target {unknown[0]!r}; choose from {', '.join(TARGETS)}")
    if a.children < 1:
        sys.exit(f"error: --children must be >= 1, got {a.children}")
    try:
        import mutmut  # noqa: F401
    except ImportError:
        sys.exit("error: mutmut is not installed: pip install -r requirements-dev.txt")
    results = []
    for target in a.targets or list(TARGETS):
        r = collect(target) if a.collect else run_target(target, a.children, a.timeout_constant)
        save(r)
        results.append(r)
        print(f"{r['target']:8s} {r['file']:20s} {r['killed']:4d}/{r['counted']:<4d} killed "
              f"{r['score']:5.1f}% ({r['timeouts']} by timeout); {r['score_behaviour']:5.1f}% "
              f"without the {r['message']} message-text mutants"
              + ("" if r["seconds"] is None else f"; {r['seconds'] / 60:.1f} min"),
              flush=True)
        for name, status, message, diff in r["survivors"]:
            print(f"    {status}{' (message text)' if message else ''}: {name}")
            if a.diffs:
                print("\n".join("        " + x for x in diff))
    sys.exit(0 if all(r["score_behaviour"] >= a.min_score for r in results) else 1)


if __name__ == "__main__":
    main()
