"""Figures and the results table of a sweep (tools/sweep.py), from its TensorBoard logs.

    python tools/plot.py runs/sweep_sim runs/sweep_gap --out docs/figures

Per sweep NAME (the folder's name): NAME_returns.png (Fig. 3: episode return against episode,
mean and std over seeds, MPPI as a horizontal line), NAME_paths_METHOD.png (Fig. 1: driving
paths at the start, middle and end of training, seed of the first run), NAME_eval_METHOD.png
(Fig. 5: the paths of a --eval-checkpoint run against MPPI's, where the sweep has one) and
NAME_table.md (mean return over the last 20 episodes) and NAME_stats.md (per method the
interquartile mean of the seeds' last-20 returns with a stratified-bootstrap 95% confidence
interval, and the probability of improvement over the MPPI baseline with its interval, both by
rliable, the statistics library of Agarwal et al., 2021, made for few-seed RL results); with
two or more sweeps also gap_comparison.png (last-20 return per method, side by side).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import warnings
from dataclasses import dataclass, field

import numpy as np

LAST = 20  # episodes averaged in the table (the paper's last-20 mean)
STUCK = 1000  # envs.EnvConfig.max_reset_steps (default): a reset that gave up
COLORS = {"ppo": "tab:blue", "ppo-residual": "tab:cyan", "sac": "tab:red",
          "sac-residual": "tab:orange", "tdmpc2": "tab:green", "tdmpc2-residual": "tab:olive"}


@dataclass
class Run:
    method: str
    seed: int
    folder: str  # the TensorBoard folder of the training run
    returns: np.ndarray  # per episode
    steps: np.ndarray  # global env step at each episode's end
    collisions: int  # cumulative terminated episodes at the end
    seconds: float  # wall-clock of the run
    stuck_resets: int  # resets that hit the reset policy's step cap (the car never got free)
    eval_folders: list[str] = field(default_factory=list)


def scalars(folder: str) -> dict[str, list]:
    """All scalar series of one TensorBoard folder, via tensorboard's own EventAccumulator."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(folder, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


def load_sweep(sweep: str, partial: bool = False) -> list[Run]:
    """Every finished or partial run of a sweep folder (OUT/{method}__s{seed}/runs/{run_name})."""
    runs = []
    for key in sorted(os.listdir(sweep)):
        method, sep, seed = key.rpartition("__s")
        if not sep or not seed.isdigit():
            continue
        tb = [d for d in sorted(glob.glob(os.path.join(sweep, key, "runs", "*")))
              if os.path.isdir(d) and not d.endswith("_eval")]
        if not tb:
            continue
        s = scalars(tb[-1])
        ret = s.get("charts/episodic_return", [])
        if not ret:
            continue
        done = os.path.join(sweep, key, "done.json")
        if not partial and not os.path.isfile(done):  # still running or interrupted
            continue
        seconds = None
        if os.path.isfile(done):
            seconds = json.load(open(done)).get("seconds")
        if seconds is None:  # from the event times (first to last scalar)
            seconds = ret[-1].wall_time - min(v[0].wall_time for v in s.values())
        coll = s.get("charts/collisions", [])
        resets = [e.value for e in s.get("charts/reset_steps", [])]
        runs.append(Run(method, int(seed), tb[-1], np.array([e.value for e in ret]),
                        np.array([e.step for e in ret]), int(coll[-1].value) if coll else 0,
                        float(seconds), sum(r >= STUCK for r in resets), [d for d in sorted(glob.glob(
                            os.path.join(sweep, key, "runs", "*_eval"))) if os.path.isdir(d)]))
    return runs


def by_method(runs: list[Run]) -> dict[str, list[Run]]:
    out: dict[str, list[Run]] = {}
    for r in runs:
        out.setdefault(r.method, []).append(r)
    return out


def table(runs: list[Run], title: str) -> str:
    rows = [f"### {title}", "",
            f"| method | seeds | episodes | return, last {LAST} episodes (mean ± std over seeds) "
            f"| collisions (mean over seeds) | stuck resets (sum) | wall-clock per run, min |",
            "|---|---|---|---|---|---|---|"]
    for m, rs in by_method(runs).items():
        last = [r.returns[-LAST:].mean() for r in rs]
        eps = sorted({len(r.returns) for r in rs})
        rows.append(f"| {m} | {','.join(str(r.seed) for r in rs)} | "
                    f"{'/'.join(map(str, eps))} | {np.mean(last):.1f} ± {np.std(last):.1f} | "
                    f"{np.mean([r.collisions for r in rs]):.1f} | "
                    f"{sum(r.stuck_resets for r in rs)} | "
                    f"{np.mean([r.seconds for r in rs]) / 60:.1f} |")
    return "\n".join(rows) + "\n"


def stats_table(runs: list[Run], title: str, reps: int = 10000, seed: int = 0) -> str:
    """Per method: every seed's mean return over its last LAST episodes, their interquartile
    mean (IQM) with a stratified-bootstrap 95% CI, and the probability of improvement over the
    MPPI baseline (P(a seed of the method beats a seed of MPPI), Mann-Whitney) with its CI;
    rliable computes both (one task: the bootstrap resamples seeds). Seeds are all listed,
    none dropped; ``seed`` fixes the bootstrap's draws."""
    from rliable import library as rly
    from rliable import metrics
    groups = by_method(runs)
    scores = {m: np.array([[r.returns[-LAST:].mean()] for r in rs]) for m, rs in groups.items()}

    def boot(data, func):
        with warnings.catch_warnings():  # arch's notice that RandomState will be replaced
            warnings.simplefilter("ignore", FutureWarning)
            return rly.get_interval_estimates(data, func, reps=reps,
                                              random_state=np.random.RandomState(seed))

    iqm, iqm_ci = boot(scores, lambda x: np.array([metrics.aggregate_iqm(x)]))
    poi, poi_ci = {}, {}
    if "mppi" in scores:
        pairs = {m: [x, scores["mppi"]] for m, x in scores.items() if m != "mppi"}
        if pairs:
            poi, poi_ci = boot(pairs, lambda x, y: np.array(
                [metrics.probability_of_improvement(x, y)]))
    rows = [f"### {title}: interquartile mean and probability of improvement over MPPI", "",
            f"Per seed: the mean return of its last {LAST} episodes. 95% CIs: stratified "
            f"bootstrap over seeds ({reps} resamples, rliable).", "",
            "| method | seeds | last-20 return per seed | IQM [95% CI] "
            "| P(improvement over MPPI) [95% CI] |", "|---|---|---|---|---|"]
    for m, rs in groups.items():
        per_seed = ", ".join(f"{r.seed}: {x:.0f}" for r, x in zip(rs, scores[m][:, 0]))
        lo, hi = iqm_ci[m][:, 0]
        p = (f"{poi[m][0]:.2f} [{poi_ci[m][0, 0]:.2f}, {poi_ci[m][1, 0]:.2f}]"
             if m in poi else "-")
        rows.append(f"| {m} | {len(rs)} | {per_seed} | {iqm[m][0]:.1f} [{lo:.1f}, {hi:.1f}] "
                    f"| {p} |")
    return "\n".join(rows) + "\n"


def save(fig, path: str) -> None:
    """Lay out, write (PNG, 110 dpi) and close a figure."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_returns(runs: list[Run], title: str, path: str, smooth: int = 5) -> None:
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    groups = by_method(runs)
    for m, rs in groups.items():
        if m == "mppi":
            continue
        n = min(len(r.returns) for r in rs)
        y = np.stack([r.returns[:n] for r in rs])
        if smooth > 1 and n >= smooth:  # moving average, for readability
            k = np.ones(smooth) / smooth
            y = np.stack([np.convolve(row, k, mode="valid") for row in y])
        x = np.arange(1, y.shape[1] + 1) + (smooth - 1 if smooth > 1 and n >= smooth else 0)
        line, = ax.plot(x, y.mean(0), color=COLORS.get(m), label=f"{m} ({len(rs)} seeds)")
        ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=line.get_color(),
                        alpha=0.2)
    if "mppi" in groups:
        v = np.mean([r.returns.mean() for r in groups["mppi"]])
        ax.axhline(v, color="k", ls="--", label=f"MPPI baseline ({v:.0f})")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"episode return ({smooth}-episode moving average)")
    ax.set_title(f"{title}: return per episode, mean and std over seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    save(fig, path)


def arena(ax, radius: float) -> None:
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(radius * np.cos(t), radius * np.sin(t), "k-", lw=2)
    ax.set_aspect("equal")
    ax.set_xlim(-radius * 1.1, radius * 1.1)
    ax.set_ylim(-radius * 1.1, radius * 1.1)
    ax.set_xticks([])
    ax.set_yticks([])


def path_files(folder: str) -> list[str]:
    return sorted(glob.glob(os.path.join(folder, "paths", "episode_*.npy")))


def draw_paths(ax, files: list[str], color=None, label=None) -> None:
    for i, f in enumerate(files):
        p = np.load(f)
        ax.plot(p[:, 0], p[:, 1], lw=1, color=color, alpha=0.8, label=label if i == 0 else None)
        ax.plot(p[-1, 0], p[-1, 1], "x", color=color or "r", ms=5)


def plot_paths(run: Run, title: str, path: str, radius: float, per_panel: int = 3) -> bool:
    """Fig. 1: paths of the first, middle and last episodes of one run."""
    import matplotlib.pyplot as plt
    files = path_files(run.folder)
    if not files:
        return False
    n = len(files)
    picks = {"start": files[:per_panel], "middle": files[n // 2 - per_panel // 2:][:per_panel],
             "end": files[-per_panel:]}
    fig, axes = plt.subplots(1, 3, figsize=(11, 4))
    for ax, (name, fs) in zip(axes, picks.items()):
        arena(ax, radius)
        draw_paths(ax, fs)
        eps = [int(os.path.basename(f)[8:12]) for f in fs]
        rets = [run.returns[e - 1] for e in eps if e - 1 < len(run.returns)]
        ax.set_title(f"{name}: episodes {eps[0]}-{eps[-1]}\nreturn {np.mean(rets):.0f}", fontsize=9)
    fig.suptitle(f"{title}: {run.method}, seed {run.seed} (x = end of episode)")
    save(fig, path)
    return True


def plot_eval(run: Run, mppi: Run | None, title: str, path: str, radius: float,
              n: int = 5) -> bool:
    """Fig. 5: a trained policy at inference (--eval-checkpoint) against the MPPI baseline."""
    import matplotlib.pyplot as plt
    ev = run.eval_folders[-1]
    files = path_files(ev)
    if not files:
        return False
    rets = [e.value for e in scalars(ev).get("eval/episodic_return", [])]
    panels = [(f"{run.method} (trained, deterministic)", files[:n], rets)]
    if mppi is not None:
        panels.append(("MPPI baseline", path_files(mppi.folder)[-n:], list(mppi.returns[-n:])))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    for ax, (name, fs, r) in zip(axes[0], panels):
        arena(ax, radius)
        draw_paths(ax, fs)
        ax.set_title(f"{name}\nmean return {np.mean(r):.0f} over {len(r)} episodes", fontsize=9)
    fig.suptitle(f"{title}: inference, {len(files[:n])} episodes each")
    save(fig, path)
    return True


def plot_comparison(sweeps: dict[str, list[Run]], path: str) -> None:
    """Last-20 return per method in each sweep (e.g. the plain sim and the sim-to-real gap)."""
    import matplotlib.pyplot as plt
    methods = []
    for rs in sweeps.values():
        methods += [m for m in by_method(rs) if m not in methods]
    fig, ax = plt.subplots(figsize=(9, 4))
    w = 0.8 / len(sweeps)
    for i, (name, rs) in enumerate(sweeps.items()):
        g = by_method(rs)
        vals = [[r.returns[-LAST:].mean() for r in g.get(m, [])] for m in methods]
        x = np.arange(len(methods)) + i * w
        ax.bar(x, [np.mean(v) if v else 0 for v in vals], w, label=name,
               yerr=[np.std(v) if v else 0 for v in vals], capsize=3)
    ax.set_xticks(np.arange(len(methods)) + w * (len(sweeps) - 1) / 2)
    ax.set_xticklabels(methods, rotation=20, fontsize=8)
    ax.set_ylabel(f"return, last {LAST} episodes")
    ax.set_title("mean ± std over seeds, per sweep")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    save(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sweeps", nargs="+", help="sweep folders written by tools/sweep.py")
    p.add_argument("--out", default="docs/figures", help="folder for the PNGs and tables")
    p.add_argument("--wall-radius", type=float, default=None,
                   help="arena radius (--env.wall-radius; default: the env's default arena)")
    p.add_argument("--partial", action="store_true",
                   help="include runs without done.json (unfinished)")
    p.add_argument("--smooth", type=int, default=5, help="moving-average window of Fig. 3")
    p.add_argument("--bootstrap-reps", type=int, default=10000,
                   help="bootstrap resamples of the confidence intervals (NAME_stats.md)")
    a = p.parse_args(argv)
    if a.wall_radius is None:
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        from envs.config import EnvConfig
        a.wall_radius = EnvConfig().wall_radius
    if a.bootstrap_reps < 1 or a.smooth < 1:
        sys.exit("error: --bootstrap-reps and --smooth must be >= 1")
    for s in a.sweeps:
        if not os.path.isdir(s):
            sys.exit(f"error: {s} is not a folder")
    import matplotlib
    matplotlib.use("Agg")
    os.makedirs(a.out, exist_ok=True)
    loaded = {}
    for s in a.sweeps:
        name = os.path.basename(os.path.normpath(s))
        runs = load_sweep(s, a.partial)
        if not runs:
            sys.exit(f"error: no TensorBoard runs with charts/episodic_return under {s}")
        loaded[name] = runs
        md = table(runs, name)
        print(md)
        with open(os.path.join(a.out, f"{name}_table.md"), "w") as f:
            f.write(md)
        st = stats_table(runs, name, a.bootstrap_reps)
        print(st)
        with open(os.path.join(a.out, f"{name}_stats.md"), "w") as f:
            f.write(st)
        plot_returns(runs, name, os.path.join(a.out, f"{name}_returns.png"), a.smooth)
        groups = by_method(runs)
        mppi = groups.get("mppi", [None])[0]
        for m, rs in groups.items():
            first = min(rs, key=lambda r: r.seed)
            plot_paths(first, name, os.path.join(a.out, f"{name}_paths_{m}.png"), a.wall_radius)
            for r in rs:
                if r.eval_folders and m != "mppi":
                    plot_eval(r, mppi, name, os.path.join(a.out, f"{name}_eval_{m}.png"),
                              a.wall_radius)
                    break
    if len(loaded) > 1:
        plot_comparison(loaded, os.path.join(a.out, "gap_comparison.png"))
    print(f"wrote {len(os.listdir(a.out))} files to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
