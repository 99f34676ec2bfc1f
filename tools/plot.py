"""Figures and the results table of a sweep (tools/sweep.py), from its TensorBoard logs.

    python tools/plot.py runs/sweep_sim runs/sweep_gap --out docs/figures

Per sweep NAME (the folder's name): NAME_returns.png (Fig. 3: episode return against episode,
mean and std over seeds, MPPI as a horizontal line), NAME_paths_METHOD.png (Fig. 1: driving
paths at the start, middle and end of training, seed of the first run), NAME_eval_METHOD.png
(Fig. 5: the paths of a --eval-checkpoint run against MPPI's, where the sweep has one) and
NAME_table.md (mean return over the last 20 episodes), NAME_inference.md (Fig. 5 in numbers:
return, wall contacts and distance from the wall at inference) and NAME_stats.md (per method the
interquartile mean of the seeds' last-20 returns with a stratified-bootstrap 95% confidence
interval, and the probability of improvement over the MPPI baseline with its interval, both by
rliable, the statistics library of Agarwal et al., 2021, made for few-seed RL results); with
two or more sweeps also NAME1_vs_NAME2[_vs_...]_comparison.png (last-20 return per method, side
by side).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys
import warnings
from dataclasses import dataclass, field

import numpy as np

LAST = 20  # episodes averaged in the table (the paper's last-20 mean)
STUCK = 1000  # envs.EnvConfig.max_reset_steps (default): a reset that gave up
EPISODE_STEPS = 500  # envs.EnvConfig.max_episode_steps (default): an episode's time limit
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
    seconds: float  # wall-clock of the run, over all its attempts (event_seconds)
    stuck_resets: int  # resets that hit the reset policy's step cap (the car never got free)
    longest_reset: int = 0  # steps of the run's longest reset (mppi.MPPIConfig.stall_solves)
    eval_folders: list[str] = field(default_factory=list)
    # per episode, where the run logged them (envs.mdp episode_stats; empty in older logs)
    mean_speed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slow_share: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sign_changes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lengths: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # driven steps (episodes and the resets between them) before each episode starts
    driven_before: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # the code each part of the run ran (its software texts): short commit, "+" if modified
    commits: list[str] = field(default_factory=list)


def accumulate(folder: str):
    """One TensorBoard folder read whole (every scalar and text), with tensorboard's own
    EventAccumulator."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(folder, size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def scalars(folder: str, acc=None) -> dict[str, list]:
    """All scalar series of one TensorBoard folder (or of its accumulator ``acc``)."""
    acc = acc or accumulate(folder)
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
        acc = accumulate(tb[-1])
        s = scalars(tb[-1], acc)
        ret = s.get("charts/episodic_return", [])
        if not ret:
            continue
        done = os.path.join(sweep, key, "done.json")
        if not partial and not os.path.isfile(done):  # still running or interrupted
            continue
        seconds = None
        if os.path.isfile(done):
            seconds = json.load(open(done)).get("seconds")
        # the sweep's count misses the attempts that a hard kill ended before it could write;
        # each attempt's event file spans that attempt's driving and updates
        seconds = max(seconds or 0.0, event_seconds(tb[-1]))
        coll = s.get("charts/collisions", [])
        resets = [(e.step, e.value) for e in s.get("charts/reset_steps", [])]
        steps = np.array([e.step for e in ret])
        per_ep = {name: np.array([e.value for e in s.get(tag, [])]) for name, tag in (
            ("mean_speed", "charts/mean_speed"), ("slow_share", "charts/slow_share"),
            ("sign_changes", "charts/speed_sign_changes"),
            ("lengths", "charts/episodic_length"))}
        runs.append(Run(method, int(seed), tb[-1], np.array([e.value for e in ret]),
                        steps, int(coll[-1].value) if coll else 0,
                        float(seconds), sum(v >= STUCK for _, v in resets),
                        int(max((v for _, v in resets), default=0)),
                        [d for d in sorted(glob.glob(
                            os.path.join(sweep, key, "runs", "*_eval"))) if os.path.isdir(d)],
                        driven_before=driven_before(steps, per_ep["lengths"], resets),
                        commits=run_commits(acc), **per_ep))
    return runs


def run_commits(acc) -> list[str]:
    """The commit each part of a run ran, from its software texts (envs.software_table, one
    per attempt) in the accumulator ``acc``, in order and without repeats: 7 hex digits, "+"
    where tracked files differed from it, "unknown" outside a checkout; empty for a run
    logged before the texts existed."""
    tag = "software/text_summary"
    out: list[str] = []
    for e in acc.Tensors(tag) if tag in acc.Tags()["tensors"] else []:
        m = re.search(r"^\|commit\|([^|]*)\|", e.tensor_proto.string_val[0].decode(), re.M)
        c = "unknown" if m is None or m.group(1).startswith("unknown") else \
            m.group(1)[:7] + ("+" if "uncommitted" in m.group(1) else "")
        if c not in out:
            out.append(c)
    return out


def event_seconds(folder: str) -> float:
    """Wall-clock of a run from its TensorBoard files: the sum over its event files (one per
    attempt, a resumed run has several) of first to last summary, so the time between an
    interrupted attempt and its resumption does not count."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    total = 0.0
    for f in glob.glob(os.path.join(folder, "events.out.tfevents.*")):
        # not the file-version record: a run writes its config at the start of each attempt
        times = [e.wall_time for e in EventFileLoader(f).Load() if e.HasField("summary")]
        total += max(times) - min(times) if times else 0.0
    return total


def driven_before(steps: np.ndarray, lengths: np.ndarray, resets: list) -> np.ndarray:
    """Driven steps before each episode starts: the episodes before it and every reset logged
    with them (a script logs the reset that follows an episode at that episode's step)."""
    if len(lengths) != len(steps):
        return np.zeros(0)
    at = np.array([st for st, _ in resets])
    val = np.array([v for _, v in resets])
    out = np.empty(len(steps))
    for i, st in enumerate(steps):
        out[i] = st - lengths[i] + (val[at < st].sum() if len(at) else 0.0)
    return out


def by_method(runs: list[Run]) -> dict[str, list[Run]]:
    out: dict[str, list[Run]] = {}
    for r in runs:
        out.setdefault(r.method, []).append(r)
    return out


def table(runs: list[Run], title: str) -> str:
    rows = [f"### {title}", "",
            f"| method | seeds | episodes | return, last {LAST} episodes (mean ± std over seeds) "
            f"| collisions (mean over seeds) | stuck resets (sum) | longest reset, steps "
            f"| wall-clock per run, min | commit |",
            "|---|---|---|---|---|---|---|---|---|"]
    for m, rs in by_method(runs).items():
        last = [r.returns[-LAST:].mean() for r in rs]
        eps = sorted({len(r.returns) for r in rs})
        rows.append(f"| {m} | {','.join(str(r.seed) for r in rs)} | "
                    f"{'/'.join(map(str, eps))} | {np.mean(last):.1f} ± {np.std(last):.1f} | "
                    f"{np.mean([r.collisions for r in rs]):.1f} | "
                    f"{sum(r.stuck_resets for r in rs)} | "
                    f"{max(r.longest_reset for r in rs)} | "
                    f"{np.mean([r.seconds for r in rs]) / 60:.1f} | "
                    f"{', '.join(dict.fromkeys(c for r in rs for c in r.commits)) or '-'} |")
    return "\n".join(rows) + "\n"


def boot(data: dict, func, reps: int, seed: int):
    """rliable's stratified-bootstrap point estimates and 95% CIs, the same for the same seed.
    rliable 1.2 draws its resamples from numpy's global RNG (np.random.choice) and never reads
    random_state: seed that, and put it back after."""
    from rliable import library as rly
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState will be replaced
            warnings.simplefilter("ignore", FutureWarning)
            return rly.get_interval_estimates(data, func, reps=reps,
                                              random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(state)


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

    iqm, iqm_ci = boot(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
    poi, poi_ci = {}, {}
    if "mppi" in scores:
        pairs = {m: [x, scores["mppi"]] for m, x in scores.items() if m != "mppi"}
        if pairs:
            poi, poi_ci = boot(pairs, lambda x, y: np.array(
                [metrics.probability_of_improvement(x, y)]), reps, seed)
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


def last_mean(x: np.ndarray) -> float:
    return float(np.mean(x[-LAST:])) if len(x) else float("nan")


def driving_table(runs: list[Run], title: str) -> str:
    """The measures of the paper's real-world failure modes (Sec. IV-D: SAC "conservative,
    barely moving or oscillating") next to the return, over each run's last LAST episodes,
    mean ± std over seeds."""
    rows = [f"### {title}: how the methods drive (last {LAST} episodes)", "",
            "| method | seeds | return | mean speed (m/s) | steps below 0.3 m/s "
            "| speed-command sign changes per episode | per 100 steps |",
            "|---|---|---|---|---|---|---|"]

    def ms(vals, fmt):
        v = [x for x in vals if np.isfinite(x)]
        return f"{np.mean(v):{fmt}} ± {np.std(v):{fmt}}" if v else "-"

    for m, rs in by_method(runs).items():
        per100 = [100 * r.sign_changes[-LAST:].sum() / r.lengths[-LAST:].sum()
                  if len(r.sign_changes) and len(r.lengths) else float("nan") for r in rs]
        rows.append(f"| {m} | {','.join(str(r.seed) for r in rs)} | "
                    f"{ms([last_mean(r.returns) for r in rs], '.0f')} | "
                    f"{ms([last_mean(r.mean_speed) for r in rs], '.2f')} | "
                    f"{ms([100 * last_mean(r.slow_share) for r in rs], '.0f')}% | "
                    f"{ms([last_mean(r.sign_changes) for r in rs], '.1f')} | "
                    f"{ms(per100, '.1f')} |")
    return "\n".join(rows) + "\n"


def eval_episodes(folder: str) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of an inference run's episodes (its eval/ scalars)."""
    ev = scalars(folder)
    return tuple(np.array([e.value for e in ev.get(f"eval/episodic_{k}", [])])
                 for k in ("return", "length"))


def wall_distance(files: list[str], radius: float) -> float:
    """Mean distance from the wall over every step of the given paths (x, y from the arena's
    centre), in m: how close to the boundary a method drives (the paper's Fig. 5: TD-MPC2
    "along the inside of the track", MPPI "occasionally contacts the track boundaries")."""
    d = [radius - np.hypot(p[:, 0], p[:, 1]) for p in (np.load(f) for f in files) if len(p)]
    return float(np.mean(np.concatenate(d))) if d else float("nan")


def inference_table(runs: list[Run], title: str, radius: float, n: int = 10) -> str:
    """Fig. 5 in numbers, descriptive (no verdict): each learner run's inference episodes (its
    last --eval-checkpoint run) and, for MPPI, which does not learn, its run's last ``n``
    episodes: mean return, episodes that ended in a wall contact, mean distance from the wall."""
    rows = [f"### {title}: at inference (learners: the trained policy, deterministic; MPPI: its "
            f"last {n} episodes)", "",
            "| method | seeds | episodes per seed | return | ended in a wall contact "
            "| distance from the wall (m) |", "|---|---|---|---|---|---|"]
    for m, rs in by_method(runs).items():
        got = []  # (seed, returns, lengths, path files)
        for r in rs:
            if m == "mppi":
                files = path_files(r.folder)[-n:]
                eps = [episode_number(f) - 1 for f in files]
                got.append((r.seed, r.returns[eps], r.lengths, files))  # by episode number
            elif r.eval_folders:
                rets, lens = eval_episodes(r.eval_folders[-1])
                got.append((r.seed, rets, lens, path_files(r.eval_folders[-1])))
        if not got:
            continue
        ret = [g[1].mean() for g in got]
        per = sorted({len(g[3]) for g in got})
        hits = sum(sum(contacts_of(files, lens)) for _, _, lens, files in got)
        dist = [wall_distance(g[3], radius) for g in got]
        rows.append(f"| {m} | {','.join(str(g[0]) for g in got)} | "
                    f"{'/'.join(map(str, per))} | {np.mean(ret):.0f} ± {np.std(ret):.0f} | "
                    f"{hits} of {sum(len(g[3]) for g in got)} | "
                    f"{np.nanmean(dist):.2f} ± {np.nanstd(dist):.2f} |")
    return "\n".join(rows) + "\n"


# The decision rules of the claim table, fixed before the study on the calibrated arena had
# any learner result (commit of 2026-12-17). "Beats" uses rliable's probability of improvement
# P(X > Y) over the seeds' last-20 returns with its stratified-bootstrap 95% CI: beats when the
# CI's lower end is above 0.5, loses when its upper end is below 0.5, undecided otherwise.
SURPASS_WINDOW = (50, 150)   # "after about 100 episodes": the crossing lies in this range
SMOOTH_CROSS = 10            # episodes of the moving average that must exceed MPPI's mean
SLOW_SHARE = 0.25            # "barely moving": over a quarter of the steps below 0.3 m/s
FLIPS_PER_100 = 5.0          # "oscillating": 5 or more speed-command sign changes per 100 steps
# The study's seeds per method (5; TD-MPC2's variants 3, its reduction's budget): a verdict that
# rests on a method with fewer finished runs says so, "provisional", with the counts.
STUDY_SEEDS, STUDY_SEEDS_TDMPC2 = 5, 3


def study_seeds(method: str) -> int:
    return STUDY_SEEDS_TDMPC2 if method.startswith("tdmpc2") else STUDY_SEEDS


def poi(x: list[Run], y: list[Run], reps: int = 2000, seed: int = 0):
    """rliable's P(X > Y) over the runs' last-20 returns and its 95% CI."""
    from rliable import metrics
    a = np.array([[r.returns[-LAST:].mean()] for r in x])
    b = np.array([[r.returns[-LAST:].mean()] for r in y])
    p, ci = boot({"x": [a, b]}, lambda u, v: np.array([metrics.probability_of_improvement(u, v)]),
                 reps, seed)
    return float(p["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def beats(x, y, reps: int = 2000) -> tuple[int, str]:
    """+1 (x beats y), -1 (y beats x) or 0 (undecided), and the figure that decides it."""
    p, lo, hi = poi(x, y, reps)
    return (1 if lo > 0.5 else -1 if hi < 0.5 else 0), f"P = {p:.2f} [{lo:.2f}, {hi:.2f}]"


def crossing(rs: list[Run], level: float) -> int | None:
    """First episode at which the seed-mean return, averaged over SMOOTH_CROSS episodes, is
    above ``level`` (None: never)."""
    n = min(len(r.returns) for r in rs)
    if n < SMOOTH_CROSS:
        return None
    y = np.convolve(np.mean([r.returns[:n] for r in rs], axis=0),
                    np.ones(SMOOTH_CROSS) / SMOOTH_CROSS, mode="valid")
    above = np.flatnonzero(y > level)
    return int(above[0] + SMOOTH_CROSS) if above.size else None


def variability(r: Run) -> float:
    """Episode-to-episode variation of the second half of a run: the std of the differences
    of consecutive returns, relative to that half's mean return (so that a method that never
    gets going does not count as stable)."""
    x = r.returns[len(r.returns) // 2:]
    if len(x) <= 2 or x.mean() <= 0:
        return float("nan") if len(x) <= 2 else float("inf")
    return float(np.std(np.diff(x)) / x.mean())


def claims_table(sim: list[Run], gap: list[Run] | None = None, reps: int = 2000) -> str:
    """The paper's claims of Sec. IV-C and IV-D, each decided by the rule written beside it
    (see the constants above); a claim whose methods have no runs is "not measured"."""
    g, gg = by_method(sim), by_method(gap or [])
    out = ["| claim (paper) | rule | verdict | the figures that decide it |", "|---|---|---|---|"]

    def row(claim, rule, verdict, figures, uses=()):
        """uses: (groups, methods) pairs the verdict rests on, checked for the study's seeds."""
        short = [f"{m} {len(gr[m])} of {study_seeds(m)}" for gr, ms in uses for m in ms
                 if m in gr and len(gr[m]) < study_seeds(m)]
        if short and verdict != "not measured":
            verdict += f" (provisional: {', '.join(dict.fromkeys(short))} seeds)"
        out.append(f"| {claim} | {rule} | {verdict} | {figures} |")

    def missing(groups, *ms):
        return [m for m in ms if m not in groups]

    verdicts = {2: "reproduced", 1: "partly", 0: "not reproduced"}
    # 1. PPO improves little, with or without residual
    rule = "PPO and PPO (Residual) do not beat MPPI, and gain under 150 from first to last 20"
    if miss := missing(g, "ppo", "ppo-residual", "mppi"):
        row("PPO improves little with or without residual", rule, "not measured",
            f"no runs of {', '.join(miss)}")
    else:
        ok, figs = 0, []
        for m in ("ppo", "ppo-residual"):
            b, f = beats(g[m], g["mppi"], reps)
            gain = np.mean([r.returns[-LAST:].mean() - r.returns[:LAST].mean() for r in g[m]])
            ok += b <= 0 and gain < 150
            figs.append(f"{m}: vs MPPI {f}, gain {gain:.0f}")
        row("PPO improves little with or without residual", rule,
            verdicts[ok], "; ".join(figs), [(g, ("ppo", "ppo-residual", "mppi"))])
    # 2. SAC and TD-MPC2 surpass MPPI after about 100 episodes
    rule = (f"beats MPPI at the end and the {SMOOTH_CROSS}-episode mean first exceeds MPPI's "
            f"mean return between episodes {SURPASS_WINDOW[0]} and {SURPASS_WINDOW[1]}")
    claim = "SAC and TD-MPC2 surpass MPPI after about 100 episodes"
    have = [m for m in ("sac", "tdmpc2") if m in g]
    if "mppi" not in g or not have:
        row(claim, rule, "not measured", "no runs of " + ", ".join(missing(g, "sac", "tdmpc2", "mppi")))
    else:
        level = np.mean([r.returns.mean() for r in g["mppi"]])
        ok, figs = 0, []
        for m in have:
            b, f = beats(g[m], g["mppi"], reps)
            c = crossing(g[m], level)
            ok += b > 0 and c is not None and SURPASS_WINDOW[0] <= c <= SURPASS_WINDOW[1]
            figs.append(f"{m}: vs MPPI {f}, crosses {level:.0f} "
                        + (f"at episode {c}" if c is not None else "at no episode"))
        verdict = verdicts[ok] if len(have) == 2 else (
            f"{'reproduced' if ok else 'not reproduced'} for {have[0]} "
            f"({missing(g, 'sac', 'tdmpc2')[0]} not measured)")
        row(claim, rule, verdict, "; ".join(figs), [(g, [*have, "mppi"])])
    # 3. SAC (Residual) is the most stable and the highest at the end
    learners = [m for m in g if m != "mppi"]
    claim, rule = ("SAC (Residual) is most stable and highest at the end",
                   "highest last-20 mean of the learners, and the least episode-to-episode "
                   "variation (std of consecutive differences over the mean, second half)")
    if "sac-residual" not in g or len(learners) < 2:
        row(claim, rule, "not measured", "no runs of sac-residual or of another learner")
    else:
        final = {m: np.mean([r.returns[-LAST:].mean() for r in g[m]]) for m in learners}
        var = {m: np.mean([variability(r) for r in g[m]]) for m in learners}
        ok = (max(final, key=final.get) == "sac-residual") + (min(var, key=var.get) == "sac-residual")
        row(claim, rule, verdicts[ok] + ("" if "tdmpc2" in g else " (without TD-MPC2)"),
            "last 20: " + ", ".join(f"{m} {v:.0f}" for m, v in final.items())
            + "; variation: " + ", ".join(f"{m} {v:.2f}" for m, v in var.items()),
            [(g, learners)])
    # 4. TD-MPC2 has higher peaks and larger episode-to-episode variance
    claim, rule = ("TD-MPC2 has higher peaks and larger episode-to-episode variance",
                   "highest per-seed peak return (mean over seeds) and the largest variation")
    if "tdmpc2" not in g or len(learners) < 2:
        row(claim, rule, "not measured", "no runs of tdmpc2")
    else:
        peak = {m: np.mean([r.returns.max() for r in g[m]]) for m in learners}
        var = {m: np.mean([variability(r) for r in g[m]]) for m in learners}
        ok = (max(peak, key=peak.get) == "tdmpc2") + (max(var, key=var.get) == "tdmpc2")
        row(claim, rule, verdicts[ok], "peak: " + ", ".join(f"{m} {v:.0f}" for m, v in peak.items())
            + "; variation: " + ", ".join(f"{m} {v:.2f}" for m, v in var.items()),
            [(g, learners)])
    # 5-7: the real world, proxied by the sim-to-real gap setting
    claim, rule = ("real world: only TD-MPC2 beats MPPI",
                   "in the gap setting TD-MPC2 beats MPPI and no other learner does")
    gl = [m for m in gg if m != "mppi"]
    res = {m: beats(gg[m], gg["mppi"], reps) for m in gl} if "mppi" in gg else {}
    if miss := missing(gg, "tdmpc2", "mppi"):
        figs = f"no gap runs of {', '.join(miss)}"
        if res:  # what is decided already: another learner beating MPPI caps it at partly
            won = [m for m, (b, _) in res.items() if b > 0]
            figs += "; the others: " + "; ".join(f"{m}: {f}" for m, (_, f) in res.items()) + (
                f" (at best partly: {', '.join(won)} already beat MPPI)" if won else "")
        row(claim, rule, "not measured", figs)
    else:
        ok = 2 if res["tdmpc2"][0] > 0 and all(res[m][0] <= 0 for m in gl if m != "tdmpc2") \
            else 1 if res["tdmpc2"][0] > 0 else 0
        row(claim, rule, verdicts[ok], "; ".join(f"{m}: {f}" for m, (_, f) in res.items()),
            [(gg, [*gl, "mppi"])])
    claim = "real world: SAC becomes conservative, barely moving or oscillating"
    rule = (f"in the gap setting over the last {LAST} episodes, SAC has more than "
            f"{SLOW_SHARE:.0%} of its steps below 0.3 m/s or {FLIPS_PER_100:.0f}+ speed-command "
            f"sign changes per 100 steps (partly: more of either than in the plain sim)")
    if "sac" not in gg:
        row(claim, rule, "not measured", "no gap runs of sac")
    else:
        def measures(rs):
            slow = np.mean([last_mean(r.slow_share) for r in rs])
            flips = np.mean([100 * r.sign_changes[-LAST:].sum() / max(r.lengths[-LAST:].sum(), 1)
                             if len(r.sign_changes) else np.nan for r in rs])
            return slow, flips
        slow, flips = measures(gg["sac"])
        ps, pf = measures(g["sac"]) if "sac" in g else (np.nan, np.nan)
        ok = 2 if slow > SLOW_SHARE or flips >= FLIPS_PER_100 else \
            1 if slow > ps or flips > pf else 0
        row(claim, rule, verdicts[ok], f"gap: {slow:.0%} slow, {flips:.1f} flips / 100 steps; "
            f"plain: {ps:.0%} slow, {pf:.1f} flips / 100 steps", [(gg, ["sac"]), (g, ["sac"])])
    claim, rule = ("real world: residual learning helps little",
                   "in the gap setting no residual variant beats its plain one")
    pairs = [m for m in ("ppo", "sac", "tdmpc2") if m in gg and f"{m}-residual" in gg]
    if not pairs:
        row(claim, rule, "not measured", "no gap runs of a method and its residual variant")
    else:
        res = {m: beats(gg[f"{m}-residual"], gg[m], reps) for m in pairs}
        helps = sum(b > 0 for b, _ in res.values())
        ok = 2 if helps == 0 else 1 if helps < len(pairs) else 0
        row(claim, rule, verdicts[ok] + ("" if len(pairs) == 3 else
                                         f" ({', '.join(pairs)} only)"),
            "; ".join(f"{m}-residual vs {m}: {f}" for m, (_, f) in res.items()),
            [(gg, [*pairs, *(f"{m}-residual" for m in pairs)])])
    return "\n".join(out) + "\n"


def save(fig, path: str) -> None:
    """Lay out, write (PNG, 110 dpi) and close a figure."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_returns(runs: list[Run], title: str, path: str, smooth: int = 5) -> None:
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(10, 4.5))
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
        seeds = f"{len(rs)} seed" + "s" * (len(rs) != 1)
        line, = ax.plot(x, y.mean(0), color=COLORS.get(m), label=f"{m} ({seeds})")
        ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=line.get_color(),
                        alpha=0.2)
    if "mppi" in groups:
        v = np.mean([r.returns.mean() for r in groups["mppi"]])
        ax.axhline(v, color="k", ls="--", label=f"MPPI baseline ({v:.0f})")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"episode return ({smooth}-episode moving average)")
    ax.set_title(f"{title}: return per episode, mean and std over seeds")
    ax.grid(alpha=0.3)
    # beside the axes: inside, any corner hides some method's band (six of them cross the plot)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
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


ENDS = "x = ended in a wall contact, o = reached the time limit"


def episode_number(file: str) -> int:
    """1-based episode of a paths/episode_NNNN.npy file."""
    return int(os.path.basename(file)[8:12])


def contacts_of(files: list[str], lengths) -> list[bool]:
    """Per path file: whether its episode ended in a wall contact, i.e. before the time limit
    (the sim ends an episode early for nothing else)."""
    index = [episode_number(f) - 1 for f in files]
    return [i < len(lengths) and lengths[i] < EPISODE_STEPS for i in index]


def draw_paths(ax, files: list[str], contacts: list[bool], color=None, label=None) -> None:
    """The paths, each end marked by how the episode ended (ENDS)."""
    for i, (f, hit) in enumerate(zip(files, contacts)):
        p = np.load(f)
        ax.plot(p[:, 0], p[:, 1], lw=1, color=color, alpha=0.8, label=label if i == 0 else None)
        if hit:
            ax.plot(p[-1, 0], p[-1, 1], "x", color="r", ms=7, mew=2)
        else:
            ax.plot(p[-1, 0], p[-1, 1], "o", mfc="none", color="k", ms=5)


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
        draw_paths(ax, fs, contacts_of(fs, run.lengths))
        eps = [episode_number(f) for f in fs]
        rets = [run.returns[e - 1] for e in eps if e - 1 < len(run.returns)]
        ax.set_title(f"{name}: episodes {eps[0]}-{eps[-1]}\nreturn {np.mean(rets):.0f}", fontsize=9)
    fig.suptitle(f"{title}: {run.method}, seed {run.seed} ({ENDS})")
    save(fig, path)
    return True


CONTROL_DT = 0.02  # s per step (envs.sim.CONTROL_DT, the paper's 20 ms)
FIG1_METHODS = ("ppo", "sac", "tdmpc2")  # the paper's Fig. 1: without residual


def episodes_after(r: Run, minutes: float, n: int) -> np.ndarray:
    """Indices of the first ``n`` episodes that start after ``minutes`` of driving."""
    return np.flatnonzero(r.driven_before * CONTROL_DT / 60 >= minutes)[:n]


def fig1_episodes(r: Run, minutes: float, n: int) -> tuple[np.ndarray, bool]:
    """The episodes of one Fig. 1 panel and whether the run reached the mark: the first ``n``
    that start after ``minutes`` of driving, else (200 episodes of 10 s drive 33 min at most,
    less the shorter the early episodes) the run's last ``n``, to show how it ends."""
    eps = episodes_after(r, minutes, n)
    if len(eps):
        return eps, True
    return np.arange(max(len(r.returns) - n, 0), len(r.returns)), False


def plot_paths_by_time(groups: dict[str, list[Run]], title: str, path: str, radius: float,
                       minutes=(0, 15, 30), per_panel: int = 3) -> bool:
    """Fig. 1: the driving paths of PPO, SAC and TD-MPC2 (the first seed of each) at the start
    and after 15 and 30 minutes of driving time (episodes and resets, 20 ms a step): the
    ``per_panel`` episodes that start first at or after each mark; a run that never reaches a
    mark shows its last ``per_panel`` episodes there, titled so."""
    import matplotlib.pyplot as plt
    rows = [(m, min(groups[m], key=lambda r: r.seed)) for m in FIG1_METHODS if m in groups]
    rows = [(m, r) for m, r in rows if path_files(r.folder) and len(r.driven_before)]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), len(minutes), figsize=(3.6 * len(minutes),
                                                                3.6 * len(rows)), squeeze=False)
    for (m, r), line in zip(rows, axes):
        t_min = r.driven_before * CONTROL_DT / 60
        for ax, mark in zip(line, minutes):
            arena(ax, radius)
            eps, reached = fig1_episodes(r, mark, per_panel)
            head = f"{m}, seed {r.seed}: after {mark} min"
            if not reached:
                head = (f"{m}, seed {r.seed}: {mark} min not reached;\nits last episodes, "
                        f"from {t_min[eps[0]]:.1f} min,")
            files = [f for f in (os.path.join(r.folder, "paths", f"episode_{i + 1:04d}.npy")
                                 for i in eps) if os.path.isfile(f)]
            if not files:
                ax.set_title(f"{head}\nno paths", fontsize=9)
                continue
            eps = [episode_number(f) - 1 for f in files]
            draw_paths(ax, files, contacts_of(files, r.lengths))
            ax.set_title(f"{head}\nepisodes {eps[0] + 1}-{eps[-1] + 1}, return "
                         f"{r.returns[eps].mean():.0f}", fontsize=9)
    fig.suptitle(f"{title}: driving paths by driving time ({ENDS})")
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
    rets, lens = (list(x) for x in eval_episodes(ev))
    # the figures of the episodes drawn: the first n of the evaluation, the last n of MPPI's run
    panels = [(f"{run.method}, seed {run.seed} (trained, deterministic)", files[:n], rets, lens)]
    if mppi is not None:
        panels.append((f"MPPI baseline, seed {mppi.seed}", path_files(mppi.folder)[-n:], list(mppi.returns),
                       list(mppi.lengths)))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    for ax, (name, fs, r, lengths) in zip(axes[0], panels):
        arena(ax, radius)
        hits = contacts_of(fs, lengths)
        draw_paths(ax, fs, hits)
        eps = [episode_number(f) - 1 for f in fs if episode_number(f) - 1 < len(r)]
        ax.set_title(f"{name}\nepisodes {eps[0] + 1}-{eps[-1] + 1}: mean return "
                     f"{np.mean([r[i] for i in eps]):.0f}\n{sum(hits)} of {len(fs)} ended in "
                     f"a wall contact" if eps else name, fontsize=9)
    fig.suptitle(f"{title}: inference ({ENDS})")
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


def write_blocks(path: str, blocks: dict[str, str], stamp: str = "") -> int:
    """Replace the text between '<!-- plot:NAME -->' and '<!-- /plot:NAME -->' in a file by
    blocks[NAME] (so the README's numbers come from this tool, not from typing), each followed
    by ``stamp`` (where and when they were written)."""
    text = open(path).read()
    n = 0
    for name, body in blocks.items():
        start, end = f"<!-- plot:{name} -->", f"<!-- /plot:{name} -->"
        i, j = text.find(start), text.find(end)
        if i < 0 or j < i:
            continue
        body = body.rstrip("\n") + (f"\n\n{stamp}" if stamp else "")
        text = text[:i + len(start)] + "\n" + body + "\n" + text[j:]
        n += 1
    with open(path, "w") as f:
        f.write(text)
    return n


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
    p.add_argument("--claims", action="store_true",
                   help="also claims.md: the paper's claims decided from the first sweep (the "
                        "plain sim) and the second (the sim-to-real gap setting), if given")
    p.add_argument("--readme", default=None, metavar="FILE",
                   help="also write the tables into FILE between its '<!-- plot:NAME -->' and "
                        "'<!-- /plot:NAME -->' markers (NAME: stats_SWEEP, driving_SWEEP, "
                        "inference_SWEEP, claims); markers it lacks are left alone")
    a = p.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import envs
    if a.wall_radius is None:
        a.wall_radius = envs.EnvConfig().wall_radius
    if a.bootstrap_reps < 1 or a.smooth < 1:
        sys.exit("error: --bootstrap-reps and --smooth must be >= 1")
    if a.readme and not os.path.isfile(a.readme):
        sys.exit(f"error: --readme {a.readme}: no such file")
    for s in a.sweeps:
        if not os.path.isdir(s):
            sys.exit(f"error: {s} is not a folder")
    # the commit the stamp names, read before this run writes anything: the figures it rewrites
    # are tracked files, so reading it afterwards would mark every rebuild "-dirty"
    head = envs.git_commit(os.path.dirname(os.path.abspath(a.readme))) if a.readme else None
    import matplotlib
    matplotlib.use("Agg")
    os.makedirs(a.out, exist_ok=True)
    loaded, blocks = {}, {}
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
        dr = driving_table(runs, name)
        print(dr)
        with open(os.path.join(a.out, f"{name}_driving.md"), "w") as f:
            f.write(dr)
        inf = inference_table(runs, name, a.wall_radius)
        print(inf)
        with open(os.path.join(a.out, f"{name}_inference.md"), "w") as f:
            f.write(inf)
        blocks[f"stats_{name}"], blocks[f"driving_{name}"] = st, dr
        blocks[f"inference_{name}"] = inf
        plot_returns(runs, name, os.path.join(a.out, f"{name}_returns.png"), a.smooth)
        groups = by_method(runs)
        plot_paths_by_time(groups, name, os.path.join(a.out, f"{name}_fig1_paths.png"),
                           a.wall_radius)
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
        plot_comparison(loaded, os.path.join(a.out, "_vs_".join(loaded) + "_comparison.png"))
    if a.claims:
        sweeps = list(loaded.values())
        cl = (f"Claims decided from {' and '.join(loaded)} (the rules: tools/plot.py, "
              f"claims_table)\n\n" + claims_table(sweeps[0], sweeps[1] if len(sweeps) > 1 else None,
                                               min(a.bootstrap_reps, 2000)))
        print(cl)
        with open(os.path.join(a.out, "claims.md"), "w") as f:
            f.write(cl)
        blocks["claims"] = cl
    if a.readme:
        import time
        commit = f"{head[0][:7]}{'-dirty' if head[1] else ''}" if head else ""
        stamp = (f"(written by tools/plot.py at {commit or 'an unknown commit'} on "
                 f"{time.strftime('%Y-%m-%d')} from {', '.join(a.sweeps)})")
        n = write_blocks(a.readme, blocks, stamp)
        print(f"{a.readme}: {n} marked block(s) rewritten")
    print(f"wrote {len(os.listdir(a.out))} files to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
