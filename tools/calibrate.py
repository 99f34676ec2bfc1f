"""Calibrate the arena from the MPPI baseline alone: wall radii x tyre models x seeds.

    python tools/calibrate.py --out runs/calibration                     # the full grid
    python tools/calibrate.py --out runs/calibration --radii 3.0 --setting gap
    python tools/calibrate.py --out runs/calibration --report            # table + figure only
    python tools/calibrate.py --out runs/ablation/cost__w_clear_0 --radii 3.0 --mppi w_clear=0
    python tools/calibrate.py --ablation-table runs/ablation    # one row per switched-off addition

Each cell (setting, radius, tyre model, seed) drives ``python mppi.py``'s baseline (the same
planner and episode loop, mppi.baseline_planner / mppi.drive_episode) for --episodes episodes and
writes one JSON of per-episode records (return, length, mean speed, collision, the reset that
followed: steps and whether it hit the cap). A cell with its JSON is never redone, so an
interrupted calibration continues where it stopped. The report (a markdown table and one
figure) aggregates per (setting, radius, tyre) over seeds; ``criterion`` checks the README's
criterion for the default arena, written down before the grid was run.

No learner is involved anywhere here: the arena is chosen from the baseline alone.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

PARKED_SPEED = 0.3  # m/s: an episode whose mean speed is below this parked
# the sim-to-real gap setting of tools/sweep.py --gap, as EnvConfig fields
GAP = {"obs_delay": 1, "action_delay": 1, "lidar_noise": 0.03, "imu_noise": 0.05,
       "tyre_model": "saturating"}

# The README's criterion for the default arena (linear tyres, plain setting), fixed before the
# grid was run. Every bound holds on every seed unless it says "mean".
CRITERION = {
    "mean_speed_min": 2.0,      # m/s over all episode steps: MPPI laps at speed
    "collision_share": (0.05, 0.40),  # episodes ending in a wall contact: occasional, not never
    "mean_return_max": 1350.0,  # mean over seeds: headroom below the 1500 of a perfect lap
    "parked_share_max": 0.01,   # episodes with mean speed < 0.3 m/s: it must not park
    "capped_resets": 0,         # resets that hit max_reset_steps, over all seeds
}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/calibration", help="calibration folder")
    p.add_argument("--radii", nargs="+", type=float, default=[2.0, 2.5, 3.0, 3.5, 4.0],
                   help="wall radii, m")
    p.add_argument("--tyres", nargs="+", default=["linear", "saturating"],
                   choices=["linear", "saturating"], help="tyre models (plain setting)")
    p.add_argument("--setting", choices=["plain", "gap"], default="plain",
                   help="gap: tools/sweep.py's sim-to-real gap settings (saturating tyres)")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--episodes", type=int, default=200, help="episodes per cell")
    p.add_argument("--workers", type=int, default=2, help="cells run in parallel")
    p.add_argument("--mppi", action="append", default=[], metavar="FIELD=VALUE",
                   help="an MPPIConfig field for both the baseline and the base / reset policy, "
                        "e.g. --mppi w_clear=0 (repeatable)")
    p.add_argument("--env", action="append", default=[], metavar="FIELD=VALUE",
                   help="an EnvConfig field for every cell, e.g. --env mu=0.3 (repeatable)")
    p.add_argument("--driver", choices=["mppi", "random"], default="mppi",
                   help="who drives the episodes: the MPPI baseline, or uniform random commands "
                        "held for 10 steps (a learner's warm-up: many varied crashes, each "
                        "followed by a reset, to measure the reset policy)")
    p.add_argument("--report", action="store_true", help="only write the table and figure")
    p.add_argument("--trace", type=int, default=None, metavar="EPISODE",
                   help="print the reset after this episode (1-based) of one cell (one radius, "
                        "tyre and seed) tick by tick, and exit; the cell's records hold "
                        "episode N at index N - 1")
    p.add_argument("--trace-every", type=int, default=1, metavar="N",
                   help="with --trace: print every N-th tick")
    a = p.parse_args(argv)
    if a.trace is not None:
        if a.trace < 1 or a.trace_every < 1:
            p.error("--trace and --trace-every must be >= 1")
        if len(a.radii) != 1 or len(a.seeds) != 1 or (a.setting == "plain" and len(a.tyres) != 1):
            p.error("--trace replays one cell: give one --radii, one --tyres and one --seeds")
    if a.episodes < 1 or a.workers < 1:
        p.error("--episodes and --workers must be >= 1")
    a.mppi = _fields(p, "--mppi", a.mppi, "mppi", "MPPIConfig")
    a.env = _fields(p, "--env", a.env, "envs", "EnvConfig")
    if a.setting == "gap":
        a.tyres = ["saturating"]
    a.out = os.path.abspath(a.out)
    return a


def _fields(p, flag, items, module, cls) -> dict:
    """FIELD=VALUE strings -> a dict, with each value parsed as the field's type."""
    import importlib

    from envs.config import parse_overrides
    try:
        return parse_overrides(getattr(importlib.import_module(module), cls), items, flag)
    except ValueError as e:
        p.error(str(e))


def cell_name(setting: str, radius: float, tyre: str, seed: int) -> str:
    return f"{setting}__R{radius:.2f}__{tyre}__s{seed}"


def random_commands(env, rng, hold: int = 10):
    """A policy of uniform random commands, each held for ``hold`` steps (for
    mppi.drive_episode)."""
    low, high = env.unwrapped.cmd_low, env.unwrapped.cmd_high
    state = {"step": 0, "action": None}

    def policy(reading):
        if state["step"] % hold == 0:
            state["action"] = rng.uniform(low, high)
        state["step"] += 1
        return state["action"]
    return policy


def cell_env(setting: str, radius: float, tyre: str, seed: int, mppi_overrides: dict,
             env_overrides: dict):
    """The env, the baseline planner and the random commands' generator of one cell, reset."""
    import envs
    import mppi
    fields = dict(env_overrides, wall_radius=radius, tyre_model=tyre)
    if setting == "gap":
        fields.update(GAP)
    cfg = envs.EnvConfig(**fields)
    env = envs.make(cfg, base=envs.base_policy(cfg, **mppi_overrides))
    planner = mppi.baseline_planner(cfg, seed=seed, **mppi_overrides)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    return env, planner, rng


def run_cell(setting: str, radius: float, tyre: str, seed: int, episodes: int,
             mppi_overrides: dict, env_overrides: dict, driver: str = "mppi") -> dict:
    """Drive ``episodes`` episodes in one arena (the baseline, or random commands); records."""
    import mppi
    env, planner, rng = cell_env(setting, radius, tyre, seed, mppi_overrides, env_overrides)
    records, t0, driven = [], time.time(), 0
    for _ in range(episodes):
        # random commands start a new hold with each episode
        ep = mppi.drive_episode(env, planner if driver == "mppi" else random_commands(env, rng))
        _, info = env.reset()  # reset-free: the base policy drives to a restartable state
        driven += ep["length"] + info["reset_steps"]
        records.append({"return": round(ep["return"], 3), "length": ep["length"],
                        "mean_speed": round(ep["mean_speed"], 4), "collision": ep["collision"],
                        "reset_steps": info["reset_steps"],
                        "reset_capped": bool(info["reset_timeout"])})
    env.close()
    return {"setting": setting, "radius": radius, "tyre": tyre, "seed": seed,
            "episodes": episodes, "driver": driver, "mppi": mppi_overrides, "env": env_overrides,
            "seconds": round(time.time() - t0, 1), "driven_steps": driven,
            "commit": _commit(), "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
            "records": records}


def trace_reset(setting: str, radius: float, tyre: str, seed: int, episode: int,
                mppi_overrides: dict, env_overrides: dict, driver: str = "mppi",
                every: int = 1) -> list[dict]:
    """Replay one cell up to its ``episode``-th episode (1-based, as run_cell drives it) and
    record the reset after it tick by tick: the car's pose, its measured speed and steering,
    I(d), whether the state is restartable, the reset policy's command and the nearest
    return. For finding out why a reset is long or capped."""
    import mppi
    env, planner, rng = cell_env(setting, radius, tyre, seed, mppi_overrides, env_overrides)
    u = env.unwrapped
    ticks: list[dict] = []

    class Tracer:  # on the env's one logging hook (ResetFreeEnv.tick_log), as a TickLog sits
        def record(self, phase, reading, collision, *args, **kwargs):
            if phase == "reset" and len(ticks) % every:
                ticks.append(None)  # counted, not kept
            elif phase in ("resume", "reset"):
                x, y, yaw = u.car.info().get("pose", (np.nan,) * 3)
                with np.errstate(invalid="ignore"):
                    near = float(np.nanmin(reading.scan))
                ticks.append({"tick": len(ticks), "x": round(x, 4), "y": round(y, 4),
                              "yaw_deg": round(float(np.degrees(yaw)) % 360, 2),
                              "speed": round(reading.speed, 3),
                              "steering": round(reading.steering, 3), "collision": collision,
                              "restartable": u.restartable(),
                              "command": [round(float(c), 3) for c in u.base_action],
                              "nearest": round(near, 3)})

        def event(self, *args, **kwargs):
            pass

        def close(self):
            pass

    for k in range(1, episode + 1):
        mppi.drive_episode(env, planner if driver == "mppi" else random_commands(env, rng))
        if k == episode:
            u.tick_log = Tracer()
        env.reset()
    env.close()
    return [t for t in ticks if t is not None]


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _run_and_save(a_dict: dict, setting, radius, tyre, seed) -> str:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    result = run_cell(setting, radius, tyre, seed, a_dict["episodes"], a_dict["mppi"],
                      a_dict["env"], a_dict["driver"])
    path = os.path.join(a_dict["out"], "cells", cell_name(setting, radius, tyre, seed) + ".json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f)
    os.replace(tmp, path)  # a cell file is complete or absent
    return path


def load_cells(out: str) -> list[dict]:
    folder = os.path.join(out, "cells")
    if not os.path.isdir(folder):
        return []
    cells = []
    for name in sorted(os.listdir(folder)):
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                cells.append(json.load(f))
    return cells


def summarise(cells: list[dict]) -> list[dict]:
    """One row per (setting, radius, tyre): the measures over all seeds, plus per-seed values."""
    groups: dict = {}
    for c in cells:
        groups.setdefault((c["setting"], c["radius"], c["tyre"]), []).append(c)
    rows = []
    for (setting, radius, tyre), group in sorted(groups.items()):
        group.sort(key=lambda c: c["seed"])
        per_seed = []
        for c in group:
            rec = c["records"]
            lengths = np.array([r["length"] for r in rec])
            speeds = np.array([r["mean_speed"] for r in rec])
            per_seed.append({
                "seed": c["seed"],
                "collision_share": float(np.mean([r["collision"] for r in rec])),
                "mean_speed": float(np.sum(speeds * lengths) / np.sum(lengths)),
                "mean_return": float(np.mean([r["return"] for r in rec])),
                "parked_share": float(np.mean(speeds < PARKED_SPEED)),
            })
        rec = [r for c in group for r in c["records"]]
        lengths = np.array([r["length"] for r in rec])
        resets = np.array([r["reset_steps"] for r in rec])
        rows.append({
            "setting": setting, "radius": radius, "tyre": tyre,
            "driver": group[0].get("driver", "mppi"),
            "seeds": [s["seed"] for s in per_seed], "episodes": len(rec),
            "per_seed": per_seed,
            "collision_share": float(np.mean([r["collision"] for r in rec])),
            "mean_speed": float(np.sum([r["mean_speed"] * r["length"] for r in rec])
                                / lengths.sum()),
            "mean_return": float(np.mean([r["return"] for r in rec])),
            "lengths": lengths, "returns": np.array([r["return"] for r in rec]),
            "length_median": float(np.median(lengths)),
            "length_p10": float(np.percentile(lengths, 10)),
            "length_p90": float(np.percentile(lengths, 90)),
            "reset_median": float(np.median(resets)),
            "reset_p95": float(np.percentile(resets, 95)), "resets": resets,
            "reset_capped": int(sum(r["reset_capped"] for r in rec)),
            "parked": int(sum(r["mean_speed"] < PARKED_SPEED for r in rec)),
            "seconds": float(sum(c["seconds"] for c in group)),
            "commits": sorted({c["commit"] for c in group}),
        })
    return rows


def criterion(row: dict) -> list[str]:
    """The criterion's failed clauses for one row (empty: the row meets it)."""
    c, failed = CRITERION, []
    lo, hi = c["collision_share"]
    for s in row["per_seed"]:
        if s["mean_speed"] < c["mean_speed_min"]:
            failed.append(f"seed {s['seed']} mean speed {s['mean_speed']:.2f} m/s")
        if not lo <= s["collision_share"] <= hi:
            failed.append(f"seed {s['seed']} collisions {s['collision_share']:.0%}")
        if s["parked_share"] > c["parked_share_max"]:
            failed.append(f"seed {s['seed']} parked {s['parked_share']:.0%}")
    if row["mean_return"] > c["mean_return_max"]:
        failed.append(f"mean return {row['mean_return']:.0f}")
    if row["reset_capped"] > c["capped_resets"]:
        failed.append(f"{row['reset_capped']} capped resets")
    return failed


def table(rows: list[dict]) -> str:
    head = ("| setting | wall radius (m) | tyres | seeds x episodes | collision share (per seed) "
            "| mean speed (m/s) | mean return | episode length median [p10, p90] "
            "| reset steps median / p95 / capped | parked episodes | criterion |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        shares = "/".join(f"{s['collision_share']:.0%}" for s in r["per_seed"])
        verdict = ("- (random driver)" if r["driver"] != "mppi" else "meets it"
                   if not criterion(r) else "no: " + "; ".join(criterion(r)[:3]))
        lines.append(
            f"| {r['setting']} | {r['radius']:.2f} | {r['tyre']} | {len(r['seeds'])} x "
            f"{r['episodes'] // max(len(r['seeds']), 1)} | {r['collision_share']:.0%} ({shares}) "
            f"| {r['mean_speed']:.2f} | {r['mean_return']:.0f} | {r['length_median']:.0f} "
            f"[{r['length_p10']:.0f}, {r['length_p90']:.0f}] | {r['reset_median']:.0f} / "
            f"{r['reset_p95']:.0f} / {r['reset_capped']} | {r['parked']} | {verdict} |")
    return "\n".join(lines)


def pick(rows: list[dict]) -> dict | None:
    """The default arena: the smallest radius whose plain, linear-tyre row meets the
    criterion (the tightest track that still lets MPPI lap leaves the most to learn)."""
    ok = [r for r in rows if r["setting"] == "plain" and r["tyre"] == "linear"
          and len(r["seeds"]) >= 3 and not criterion(r)]
    return min(ok, key=lambda r: r["radius"]) if ok else None


def figure(rows: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    colours = {("plain", "linear"): "tab:blue", ("plain", "saturating"): "tab:orange",
               ("gap", "saturating"): "tab:red"}
    series: dict = {}
    for r in rows:
        series.setdefault((r["setting"], r["tyre"]), []).append(r)
    panels = [("collision_share", "episodes ending in a collision", 100, "%"),
              ("mean_speed", "mean speed", 1, "m/s"), ("mean_return", "mean return", 1, "")]
    for ax, (key, title, scale, unit) in zip(axes[0], panels):
        for k, rs in series.items():
            rs = sorted(rs, key=lambda r: r["radius"])
            x = [r["radius"] for r in rs]
            ax.plot(x, [r[key] * scale for r in rs], "o-", color=colours.get(k), label=" / ".join(k))
            for r in rs:  # one dot per seed
                ax.scatter([r["radius"]] * len(r["per_seed"]),
                           [s[key] * scale for s in r["per_seed"]], s=10, color=colours.get(k),
                           alpha=0.5)
        ax.set_title(title)
        ax.set_xlabel("wall radius (m)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0][0].axhspan(CRITERION["collision_share"][0] * 100, CRITERION["collision_share"][1] * 100,
                       color="green", alpha=0.08, label="criterion")
    axes[0][1].axhline(CRITERION["mean_speed_min"], color="green", ls=":", label="criterion")
    axes[0][2].axhline(1500, color="k", ls="--", lw=0.8, label="perfect lap (1500)")
    axes[0][2].axhline(CRITERION["mean_return_max"], color="green", ls=":", label="criterion")
    for ax in axes[0]:
        ax.legend(fontsize=8)
    # episode lengths and reset steps as box plots, one box per (radius, setting/tyre)
    for ax, key, title in ((axes[1][0], "lengths", "episode length (steps)"),
                           (axes[1][1], "resets", "reset steps after each episode")):
        data, pos, cols, labels = [], [], [], []
        keys = list(series)
        for r in rows:
            i = keys.index((r["setting"], r["tyre"]))
            data.append(r[key])
            pos.append(r["radius"] + (i - (len(keys) - 1) / 2) * 0.12)
            cols.append(colours.get((r["setting"], r["tyre"])))
        if data:
            b = ax.boxplot(data, positions=pos, widths=0.1, patch_artist=True, showfliers=False)
            for patch, col in zip(b["boxes"], cols):
                patch.set_facecolor(col)
                patch.set_alpha(0.5)
        radii = sorted({r["radius"] for r in rows})
        ax.set_xticks(radii, [f"{x:.1f}" for x in radii])
        ax.set_xlabel("wall radius (m)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    ax = axes[1][2]
    for k, rs in series.items():
        rs = sorted(rs, key=lambda r: r["radius"])
        ax.plot([r["radius"] for r in rs], [100 * r["parked"] / r["episodes"] for r in rs], "o-",
                color=colours.get(k), label=" / ".join(k) + " parked")
        ax.plot([r["radius"] for r in rs], [r["reset_capped"] for r in rs], "x:",
                color=colours.get(k), label=" / ".join(k) + " capped resets")
    ax.set_title("parked episodes (%) and capped resets (count)")
    ax.set_xlabel("wall radius (m)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle("MPPI baseline (temperature 0.1) by wall radius: mean over seeds, dots per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(out: str) -> str:
    rows = summarise(load_cells(out))
    if not rows:
        return f"no finished cells in {out}"
    cells = load_cells(out)
    commits = sorted({c for r in rows for c in r["commits"]})
    drivers = sorted({c.get("driver", "mppi") for c in cells})
    overrides = sorted({json.dumps(c.get("mppi", {})) for c in cells})
    best = pick(rows) if drivers == ["mppi"] else None
    who = "MPPI baseline" if drivers == ["mppi"] else "random commands (resets by MPPI)"
    text = (f"{who}, MPPI overrides {', '.join(overrides)}, "
            f"{sum(r['episodes'] for r in rows)} episodes, "
            f"commit(s) {', '.join(commits)}, written {time.strftime('%Y-%m-%d')} by "
            f"tools/calibrate.py\n\n" + table(rows) + "\n\n"
            + (f"Pick (smallest plain linear-tyre radius meeting the criterion): "
               f"{best['radius']:.2f} m" if best else "No radius meets the criterion.") + "\n")
    with open(os.path.join(out, "calibration.md"), "w") as f:
        f.write(text)
    figure(rows, os.path.join(out, "calibration.png"))
    return text


def ablation_table(folder: str) -> str:
    """One row per (sub-folder, setting/tyre) of an ablation folder, each sub-folder one
    calibration with an addition switched off (``NAME__FIELD_VALUE``, ``NAME__all_on`` the
    reference), with the change against its reference in brackets."""
    rows, ref = [], {}
    for sub in sorted(os.listdir(folder)):
        for r in summarise(load_cells(os.path.join(folder, sub))):
            group, _, what = sub.partition("__")
            r["group"], r["what"] = group, what
            rows.append(r)
            if what == "all_on":
                ref[(group, r["setting"], r["tyre"], r["radius"])] = r
    # the per-seed returns show whether a change is larger than the seed-to-seed spread
    head = ("| switched off | setting | seeds x episodes | collision share | mean return "
            "| mean return per seed | mean speed (m/s) | reset steps median / p95 / max "
            "| capped resets | commit |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in sorted(rows, key=lambda r: (r["group"], r["what"] != "all_on", r["what"],
                                         r["setting"], r["tyre"])):
        base = ref.get((r["group"], r["setting"], r["tyre"], r["radius"]))

        def d(key, fmt):
            if base is None or r is base:
                return format(r[key], fmt)
            return f"{format(r[key], fmt)} ({r[key] - base[key]:+{fmt}})"
        lines.append(
            f"| {r['what'] if r['what'] != 'all_on' else 'nothing (reference)'} "
            f"| {r['setting']} {r['tyre']} | {len(r['seeds'])} x "
            f"{r['episodes'] // max(len(r['seeds']), 1)} | {d('collision_share', '.0%')} "
            f"| {d('mean_return', '.0f')} "
            f"| {' / '.join(format(x['mean_return'], '.0f') for x in r['per_seed'])} "
            f"| {d('mean_speed', '.2f')} "
            f"| {d('reset_median', '.0f')} / {d('reset_p95', '.0f')} / "
            f"{int(r['resets'].max()) if len(r['resets']) else 0} | {r['reset_capped']} "
            f"| {', '.join(r['commits'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] == ["--ablation-table"]:
        argv = sys.argv[1:]
    if argv and argv[0] == "--ablation-table":  # python tools/calibrate.py --ablation-table DIR
        text = ablation_table(argv[1])
        with open(os.path.join(argv[1], "ablation.md"), "w") as f:
            f.write(text + "\n")
        print(text)
        return 0
    a = parse(argv)
    if a.trace is not None:
        ticks = trace_reset(a.setting, a.radii[0], a.tyres[0], a.seeds[0], a.trace, a.mppi,
                            a.env, a.driver, a.trace_every)
        for t in ticks:
            print(json.dumps(t))
        return 0
    os.makedirs(os.path.join(a.out, "cells"), exist_ok=True)
    if not a.report:
        cells = [(a.setting, r, t, s) for s in a.seeds for t in a.tyres for r in a.radii]
        todo = [c for c in cells if not os.path.isfile(
            os.path.join(a.out, "cells", cell_name(*c) + ".json"))]
        print(f"calibration {a.out}: {len(cells)} cells, {len(cells) - len(todo)} already done, "
              f"{len(todo)} to run on {a.workers} workers", flush=True)
        shared = {"episodes": a.episodes, "mppi": a.mppi, "env": a.env, "out": a.out,
                  "driver": a.driver}
        t0 = time.time()
        with ProcessPoolExecutor(a.workers) as pool:
            futures = {pool.submit(_run_and_save, shared, *c): c for c in todo}
            for fut in as_completed(futures):
                fut.result()
                print(f"{cell_name(*futures[fut])}: done ({(time.time() - t0) / 60:.1f} min)",
                      flush=True)
    print(report(a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
