"""Keep a sweep's finished runs in a folder small enough to commit: their logs, not their weights.

    python tools/archive.py runs/study_sim runs/study_gap --to results
    python tools/plot.py results/study_sim results/study_gap --out docs/figures --claims

A sweep folder (tools/sweep.py) holds checkpoints of several MB per run (TD-MPC2's replay
buffer and models), so it is git-ignored, and it is lost with the machine it ran on. This copies
from every finished run (one with done.json) what tools/plot.py reads and the run's logs, and
nothing else: done.json, elapsed.txt, log.txt and eval_log.txt, and for the training run and its
inference runs (runs/*_eval) the TensorBoard event files and the per-episode paths
(paths/episode_*.npy). The copy keeps the sweep's layout, so tools/plot.py reads it as it reads
the sweep. Unfinished runs are skipped; running it again copies only what is new or changed, so
it can run while the sweep goes on, and removes from a finished run's copy what that run no
longer has (a run done again replaces its old copy; git keeps the old one).
"""
from __future__ import annotations

import argparse
import filecmp
import glob
import os
import shutil
import sys

from plot import path_files  # tools/plot.py: the per-episode paths it draws

RUN_FILES = ("done.json", "elapsed.txt", "log.txt", "eval_log.txt")  # a run folder's own


def kept_files(run: str) -> list[str]:
    """The files of one run folder that the archive keeps, relative to it."""
    rel = [f for f in RUN_FILES if os.path.isfile(os.path.join(run, f))]
    for tb in sorted(glob.glob(os.path.join(run, "runs", "*"))):
        if os.path.isdir(tb):
            files = sorted(glob.glob(os.path.join(tb, "events.out.tfevents.*"))) + path_files(tb)
            rel += [os.path.relpath(f, run) for f in files]
    return rel


def archive_sweep(sweep: str, dest: str) -> tuple[int, int, int]:
    """Copy the finished runs of one sweep folder into dest; (runs archived, files copied, stale
    files removed). A finished run's archived folder is made a copy of it: files there that the
    run no longer has (a run done again after its folder was deleted, under a new TensorBoard
    name, and its old inference runs) are removed, or plot would read old and new together."""
    runs = copied = removed = 0
    for key in sorted(os.listdir(sweep)):
        run = os.path.join(sweep, key)
        _, sep, seed = key.rpartition("__s")
        if not (sep and seed.isdigit() and os.path.isfile(os.path.join(run, "done.json"))):
            continue  # not a run folder, or still running / interrupted
        runs += 1
        kept = kept_files(run)
        for rel in kept:
            src, dst = os.path.join(run, rel), os.path.join(dest, key, rel)
            if os.path.isfile(dst) and filecmp.cmp(src, dst, shallow=False):
                continue
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            shutil.copy2(src, dst)
            copied += 1
        keep = set(kept)
        for dirpath, _, files in os.walk(os.path.join(dest, key), topdown=False):
            for f in files:
                path = os.path.join(dirpath, f)
                if os.path.relpath(path, os.path.join(dest, key)) not in keep:
                    os.remove(path)
                    removed += 1
            if dirpath != os.path.join(dest, key) and not os.listdir(dirpath):
                os.rmdir(dirpath)
    return runs, copied, removed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sweeps", nargs="+", help="sweep folders written by tools/sweep.py")
    p.add_argument("--to", default="results",
                   help="archive root: each sweep goes to TO/<its folder name> (default results)")
    a = p.parse_args(argv)
    for s in a.sweeps:
        if not os.path.isdir(s):
            sys.exit(f"error: {s} is not a folder")
        if os.path.abspath(os.path.join(a.to, os.path.basename(os.path.normpath(s)))) == \
                os.path.abspath(s):
            sys.exit(f"error: {s} is its own archive; give --to another folder")
    for s in a.sweeps:
        dest = os.path.join(a.to, os.path.basename(os.path.normpath(s)))
        runs, copied, removed = archive_sweep(s, dest)
        print(f"{s} -> {dest}: {runs} finished run(s), {copied} file(s) copied"
              + (f", {removed} file(s) the runs no longer have removed" if removed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
