"""The committed study (results/, written by tools/archive.py) rebuilds from a clean clone: every
finished run's TensorBoard events and paths are there, are not git-ignored, and agree with the
run's own log.txt. (A runs/ ignore rule once kept every results/*/*/runs/ folder out of git, so a
clean clone held only the logs and tools/plot.py failed on it.)"""
import glob
import json
import os
import shutil
import subprocess
import sys

import pytest

from script_runs import REPO, episodes

sys.path.insert(0, os.path.join(REPO, "tools"))
import plot  # noqa: E402

SWEEPS = sorted(d for d in glob.glob(os.path.join(REPO, "results", "*")) if os.path.isdir(d))
FINISHED = sorted(os.path.dirname(f) for s in SWEEPS for f in glob.glob(f"{s}/*/done.json"))


def test_results_hold_finished_runs():
    assert FINISHED, "results/ holds no finished run"


@pytest.mark.parametrize("sweep", SWEEPS, ids=os.path.basename)
def test_each_finished_run_loads_with_the_episodes_its_log_printed(sweep):
    runs = {f"{r.method}__s{r.seed}": r for r in plot.load_sweep(sweep)}
    for folder in (f for f in FINISHED if os.path.dirname(f) == sweep):
        key = os.path.basename(folder)
        assert key in runs, f"{key}: no TensorBoard run under {folder}/runs"
        run, done = runs[key], json.load(open(os.path.join(folder, "done.json")))
        printed = {e: float(r) for e, r, _, _ in episodes(open(f"{folder}/log.txt").read())}
        assert sorted(printed) == list(range(1, done["total_episodes"] + 1)), key
        assert len(run.returns) == done["total_episodes"], key
        for e, ret in enumerate(run.returns, 1):  # the log prints 2 decimals, events are fp32
            assert abs(ret - printed[e]) <= 0.005 + 1e-6 * abs(ret), (key, e, ret, printed[e])
        assert len(plot.path_files(run.folder)) == done["total_episodes"], key
        if os.path.isfile(os.path.join(folder, "eval_log.txt")):
            assert run.eval_folders and all(plot.path_files(d) for d in run.eval_folders), key


@pytest.mark.skipif(not os.path.exists(os.path.join(REPO, ".git")) or not shutil.which("git"),
                    reason="not a git checkout")
def test_archived_events_and_paths_are_not_git_ignored():
    files = [f for folder in FINISHED for f in
             glob.glob(f"{folder}/runs/*/events.out.tfevents.*")[:1] +
             glob.glob(f"{folder}/runs/*/paths/episode_0001.npy")[:1]]
    assert files
    r = subprocess.run(["git", "-C", REPO, "check-ignore", "--no-index", *files],
                       capture_output=True, text=True)
    assert r.stdout == "", f"git ignores archived files:\n{r.stdout}"
