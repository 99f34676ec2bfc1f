"""What a new user sees (issue 16): the last line names the run folder, errors name the flag as
typed, unreadable checkpoints get one plain line, runs that cannot update say so at the start,
SPS and driven_SPS mean what they say, and the help matches the behaviour. Tiny budgets only."""
from __future__ import annotations

import glob
import os
import re
import subprocess
import sys

import pytest
import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
from script_runs import scalars  # noqa: E402
import ppo  # noqa: E402
import sac  # noqa: E402
import tdmpc2  # noqa: E402

LEARNERS = ("ppo.py", "sac.py", "tdmpc2.py")
SCRIPTS = ("mppi.py", *LEARNERS)
# the smallest settings that drive, update and checkpoint in a second or two
TINY = {
    "mppi.py": ["--env.max-episode-steps", "12", "--num-samples", "64"],
    "ppo.py": ["--env.max-episode-steps", "20", "--num-steps", "30", "--minibatch-size", "16",
               "--update-epochs", "2", "--threads", "1"],
    "sac.py": ["--env.max-episode-steps", "20", "--learning-starts", "30", "--batch-size", "16",
               "--hidden-dim", "32", "--threads", "1"],
    "tdmpc2.py": ["--model-size", "1", "--enc-dim", "32", "--mlp-dim", "32", "--latent-dim", "16",
                  "--num-samples", "32", "--num-elites", "8", "--num-pi-trajs", "4",
                  "--batch-size", "16", "--seed-steps", "40", "--env.max-episode-steps", "20",
                  "--threads", "1"],
}
ENV = {**os.environ, "PYTHONPATH": REPO}


def without(args: list[str], *flags: str) -> list[str]:
    """``args`` less the given flags and their values."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in flags:
            skip = True
        else:
            out.append(a)
    return out


def start(script, cwd, *args):
    return subprocess.Popen([sys.executable, os.path.join(REPO, script), *args], cwd=cwd, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc, timeout=180):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def run(script, cwd, *args, timeout=180):
    return finish(start(script, cwd, *args), timeout)


def output_folder(stdout: str) -> str:
    """The run folder named by a script's last line."""
    last = stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"output in (runs/[^/ ]+)/: (.*)", last)
    assert m, last
    return m.group(1), m.group(2)


# ------------------------------------------------------------------------- the last line
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Every script, 4 tiny episodes (the learners update), side by side: {script: (cwd, out,
    err)}."""
    cwds = {s: tmp_path_factory.mktemp(s.replace(".py", "")) for s in SCRIPTS}
    procs = {s: start(s, cwds[s], "--total-episodes", "4", *TINY[s]) for s in SCRIPTS}
    done = {}
    for script, proc in procs.items():
        rc, out, err = finish(proc)
        assert rc == 0, (script, err[-2000:])
        done[script] = (cwds[script], out, err)
    return done


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_ends_with_its_run_folder(tiny_runs, script):
    cwd, out, err = tiny_runs[script]
    folder, what = output_folder(out)
    (made,) = os.listdir(cwd / "runs")  # the folder it names is the one it made
    assert folder == f"runs/{made}"
    full = cwd / folder
    assert glob.glob(str(full / "events.out.tfevents.*"))
    assert len(glob.glob(str(full / "paths" / "episode_*.npy"))) == 4
    slow = [v for _, v in scalars(str(full), "charts/slow_share")]  # one per episode, a share
    flips = [v for _, v in scalars(str(full), "charts/speed_sign_changes")]  # a count below 12
    assert len(slow) == len(flips) == 4 and all(0 <= v <= 1 for v in slow)
    assert all(v == int(v) and 0 <= v < 12 for v in flips)
    assert os.path.isfile(full / "checkpoint.pt") == (script != "mppi.py")
    assert ("checkpoint.pt" in what) == (script != "mppi.py")
    assert "videos/" not in what  # none were recorded
    # the line before it sums the run up, in the same words in every script
    assert re.match(r"done: 4 episodes, \d+ steps, \d+ collisions", out.strip().splitlines()[-2])


def test_eval_runs_end_with_their_run_folder(tiny_runs):
    procs = {}
    for script in LEARNERS:
        cwd, out, _ = tiny_runs[script]
        trained, _ = output_folder(out)
        procs[script] = (trained, start(script, cwd, "--eval-checkpoint",
                                        f"{trained}/checkpoint.pt", "--eval-episodes", "2",
                                        "--env.max-episode-steps", "20"))
    for script, (trained, proc) in procs.items():
        rc, out, err = finish(proc)
        assert rc == 0, err[-2000:]
        folder, what = output_folder(out)
        assert folder == f"{trained}_eval" and os.path.isdir(tiny_runs[script][0] / folder)
        assert "checkpoint.pt" not in what  # an evaluation writes none
        lines = out.strip().splitlines()  # the same eval lines in every script
        assert re.fullmatch(r"eval mean return -?[\d.]+ over 2 episodes, collisions \d(, .*)?",
                            lines[-2]), lines[-2]
        assert re.match(r"eval episode 2/2 return -?[\d.]+ length \d+ collisions \d", lines[-3])


# ----------------------------------------------------------------- errors name the flag
def test_errors_name_the_flag_the_user_typed(tmp_path):
    cases = [(s, ["--env.mu", "-1"], "error: --env.mu must be > 0, got -1.0") for s in SCRIPTS]
    cases += [
        ("sac.py", ["--env.wall-radius", "0.3"], "error: --env.wall-radius must be >= 0.6 m"),
        ("ppo.py", ["--env.speed-min", "5"], "error: --env.speed-min (5.0) must be below --env.speed-max"),
        ("tdmpc2.py", ["--env.tyre-model", "magic"], "error: --env.tyre-model must be 'linear'"),
        ("mppi.py", ["--env.inner-radius", "2.5"], "inside --env.wall-radius (3.0)"),
        ("mppi.py", ["--temperature", "0"], "error: --temperature must be > 0, got 0.0"),
        ("mppi.py", ["--num-samples", "0"], "error: --num-samples must be >= 1, got 0"),
        ("ppo.py", ["--video-every", "0"], "error: --video-every must be >= 1, got 0"),
        ("mppi.py", ["--video-every", "0"], "error: --video-every must be >= 1, got 0"),
    ]
    procs = [start(s, tmp_path, *a) for s, a, _ in cases]
    for (script, a, msg), proc in zip(cases, procs):
        rc, _, err = finish(proc)
        lines = err.strip().splitlines()
        assert rc != 0 and len(lines) == 1 and msg in lines[0], (script, a, err)
        assert "EnvConfig" not in err and "MPPIConfig" not in err
    assert not os.path.exists(tmp_path / "runs")


# --------------------------------------------------------------- unreadable checkpoints
@pytest.fixture(scope="module")
def bad_checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    whole = d / "whole.pt"
    torch.save({"algo": "ppo", "weights": torch.zeros(1000)}, whole)
    data = whole.read_bytes()
    (d / "truncated.pt").write_bytes(data[: len(data) // 2])
    (d / "empty.pt").write_bytes(b"")
    (d / "text.pt").write_text("not a checkpoint\n")
    torch.save(torch.nn.Linear(2, 2), d / "module.pt")  # a pickled class: weights_only refuses it
    torch.save([1, 2, 3], d / "list.pt")  # loads, but is nobody's checkpoint
    return {"truncated": (d / "truncated.pt", "is truncated"),
            "empty": (d / "empty.pt", "is empty, not a checkpoint"),
            "text": (d / "text.pt", "is not a checkpoint of this project"),
            "module": (d / "module.pt", "is not a checkpoint of this project"),
            "list": (d / "list.pt", "is not a checkpoint of this project")}


def load_error(module, path) -> str:
    """The one-line message of a learner's load_checkpoint (ValueError or sys.exit)."""
    try:
        if module is sac:
            sac.load_checkpoint(str(path))
        else:
            module.load_checkpoint(str(path), "cpu")
    except ValueError as e:
        return f"error: {e}"
    except SystemExit as e:
        return str(e.code)
    raise AssertionError(f"{path} was accepted")


@pytest.mark.parametrize("kind", ["truncated", "empty", "text", "module", "list"])
def test_unreadable_checkpoints_say_what_is_wrong_in_one_line(bad_checkpoints, kind):
    path, msg = bad_checkpoints[kind]
    for module in (ppo, sac, tdmpc2):
        line = load_error(module, path)
        assert line == f"error: {path} {msg}" or line.startswith(f"error: {path} {msg} "), line
        assert "\n" not in line
        # none of torch's or pickle's own words
        assert not re.search(r"Unpickl|pickle|weights_only|zip archive|central directory|"
                             r"PytorchStreamReader|Error", line), line


def test_unreadable_checkpoint_from_the_command_line(bad_checkpoints, tmp_path):
    path, msg = bad_checkpoints["truncated"]
    procs = [start(s, tmp_path, flag, str(path)) for s in LEARNERS
             for flag in ("--resume", "--eval-checkpoint")]
    for proc in procs:
        rc, _, err = finish(proc)
        assert rc != 0 and err.strip().splitlines() == [
            f"error: {path} is truncated (an interrupted copy or a full disk?), "
            f"not a whole checkpoint"], err


# ------------------------------------------------------------------ the no-update warning
def warnings_of(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning:")]


def test_a_run_that_cannot_update_says_so_at_the_start(tmp_path):
    cases = {  # budget (episodes x their longest) below the warm-up / rollout
        "ppo.py": (["--total-episodes", "2", "--env.max-episode-steps", "20"],
                   "an update needs 2048 steps of whole episodes (--num-steps), and 2 episodes "
                   "of at most 20 steps hold 40", ppo.SMALLEST_RUN),
        "sac.py": (["--total-episodes", "1", "--env.max-episode-steps", "20", "--hidden-dim", "32"],
                   "the first update comes after 500 random steps (--learning-starts), and 1 "
                   "episodes of at most 20 steps hold 20", sac.SMALLEST_RUN),
        # the issue's `python tdmpc2.py --total-episodes 3` (a smaller model, same warm-up)
        "tdmpc2.py": (["--total-episodes", "3", *without(TINY["tdmpc2.py"], "--seed-steps",
                                                         "--env.max-episode-steps")],
                      "the first update comes after 2500 random steps (--seed-steps), and 3 "
                      "episodes of at most 500 steps hold 1500", tdmpc2.SMALLEST_RUN),
    }
    procs = {s: start(s, tmp_path / s, *a) for s, (a, _, _) in cases.items()
             if not os.makedirs(tmp_path / s)}
    for script, proc in procs.items():
        rc, out, err = finish(proc)
        assert rc == 0, err[-2000:]
        _, why, smallest = cases[script]
        (w,) = warnings_of(err)  # once (the first episode's check stays quiet)
        assert w == (f"warning: this run cannot update: {why}; the smallest run that updates: "
                     f"{smallest}")
        assert re.search(r"done: .*, 0 updates", out)


def test_the_first_episode_warns_when_the_budget_will_likely_not_update(tmp_path):
    """PPO --total-episodes 5 (the issue's case, with a shorter time limit): the budget could
    reach 2048 steps only if every episode ran to the limit; the first episode's length decides."""
    rc, out, err = run("ppo.py", tmp_path, "--total-episodes", "5", "--env.max-episode-steps",
                       "450", "--threads", "1")
    assert rc == 0, err[-2000:]
    first = int(re.search(r"^episode 1/5 return -?[\d.]+ length (\d+)", out, re.M).group(1))
    expected = 5 * first  # what 5 episodes of the first one's length collect
    got = warnings_of(err)
    if expected < 2048:
        assert got == [f"warning: at {first} steps per episode, the 5 episodes collect about "
                       f"{expected} of the 2048 steps an update needs (--num-steps): this run "
                       f"will likely end without an update; the smallest run that updates: "
                       f"{ppo.SMALLEST_RUN}"]
    else:
        assert got == []


@pytest.mark.parametrize("script", LEARNERS)
def test_a_run_that_updates_gives_no_warning(tiny_runs, script):
    _, out, err = tiny_runs[script]
    assert warnings_of(err) == [], err
    assert re.search(r"done: .*, [1-9]\d* updates", out), out


def test_the_smallest_runs_are_in_the_help():
    for script, module in (("ppo.py", ppo), ("sac.py", sac), ("tdmpc2.py", tdmpc2)):
        flags = module.SMALLEST_RUN.split(f"python {script} ")[1]
        assert flags in help_text(script), script


def help_text(script) -> str:
    """--help of a script (in this process: no second torch import), whitespace collapsed."""
    import contextlib
    import io

    import hardware.emulate
    import mppi
    import tyro
    mains = {"ppo.py": ppo.main, "sac.py": sac.main, "tdmpc2.py": tdmpc2.main, "mppi.py": mppi.main,
             "hardware.emulate": hardware.emulate.main}
    buf, argv, columns = io.StringIO(), sys.argv, os.environ.get("COLUMNS")
    try:
        sys.argv, os.environ["COLUMNS"] = [script, "--help"], "120"  # one column of boxes
        with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as e:
            mains[script]()
        assert e.value.code in (0, None)
    finally:
        sys.argv = argv
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    del tyro
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", buf.getvalue()).split())


# ------------------------------------------------------------ TD-MPC2's warm-up burst
def test_tdmpc2_shows_progress_through_its_warm_up_burst(tmp_path):
    rc, out, err = run("tdmpc2.py", tmp_path, "--total-episodes", "6",
                       *without(TINY["tdmpc2.py"], "--seed-steps"), "--seed-steps", "100")
    assert rc == 0, err[-2000:]
    burst = int(re.search(r"warm-up done \((\d+) random steps\)", out).group(1))
    progress = re.findall(rf"^update (\d+)/{burst} of the burst, [\d.]+ min left$", out, re.M)
    assert [int(k) for k in progress] == [burst // 10 * i for i in range(1, 10)
                                          if burst // 10 * i < burst]
    # and they come between the warm-up line and the next episode's line
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("warm-up done"))
    assert all(lines[at + 1 + j].startswith("update ") for j in range(len(progress)))


# ------------------------------------------------------------------ SPS and driven_SPS
def test_driven_sps_adds_the_reset_driving_to_the_episode_steps(tmp_path):
    """charts/SPS counts episode steps, charts/driven_SPS also the reset policy's steps, over the
    same wall time: their ratio at episode end s is (s + resets before s) / s."""
    # the small arena: short episodes reach the wall there, so resets drive
    rc, out, err = run("ppo.py", tmp_path, "--total-episodes", "6", *TINY["ppo.py"],
                       "--env.wall-radius", "1.5")
    assert rc == 0, err[-2000:]
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    sps = dict(scalars(run_dir, "charts/SPS"))
    driven = dict(scalars(run_dir, "charts/driven_SPS"))
    resets = scalars(run_dir, "charts/reset_steps")
    assert sps.keys() == driven.keys() and len(sps) == 6
    assert sum(n for _, n in resets) > 0  # some episodes ended in the wall: resets drove
    for s in sps:
        before = sum(n for step, n in resets if step < s)
        assert driven[s] / sps[s] == pytest.approx((s + before) / s, rel=1e-4)
    for m in re.finditer(r"SPS (\d+) driven_SPS (\d+)", out):
        assert int(m.group(2)) >= int(m.group(1))


# ---------------------------------------------------------------------- help and video
def test_help_matches_behaviour():
    for script in SCRIPTS:
        text = help_text(script)
        assert "{None}" not in text, script  # no odd metavars
        assert re.search(r"--video-every INT with --capture-video: record episodes 1, 1 \+ N",
                         text), script
        assert ("--env.residual-scale" in text) == (script != "mppi.py"), script
        if script != "mppi.py":
            assert "--resume PATH" in text and "--eval-checkpoint PATH" in text
    emulate = help_text("hardware.emulate")
    assert emulate.startswith("usage: python -m hardware.emulate ")


def test_video_every_sets_the_interval(tmp_path):
    rc, out, err = run("mppi.py", tmp_path, "--total-episodes", "3", "--capture-video",
                       "--video-every", "2", *TINY["mppi.py"])
    assert rc == 0, err[-2000:]
    folder, what = output_folder(out)
    assert "videos/" in what
    videos = sorted(os.path.basename(p) for p in glob.glob(str(tmp_path / folder / "videos" / "*.mp4")))
    assert videos == ["rl-video-episode-0.mp4", "rl-video-episode-2.mp4"]  # episodes 1 and 3
