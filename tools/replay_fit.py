"""Replay a run log in the simulator and fit the simulator's settings to the floor it was driven on.

    python tools/replay_fit.py runs/<run>/ticks-000.mcap                 # fit, print the flags
    python tools/replay_fit.py runs/<run>/ticks-000.mcap --png fit.png --max-delay 3

The simulated car (envs/sim.py's SimCar) is driven with the recorded commands, one segment of
continuous driving at a time, from each segment's recorded first reading (speed, steering, yaw
rate; a reading has no slip angle: SimCar.place takes the kinematic one below 0.5 m/s, else 0).
Its speed, yaw rate and the two accelerations are compared tick by tick with the recorded ones:
the signals the car measures, so no localisation is needed. Least squares on those four traces
(each divided by the recorded signal's standard deviation) over:

- the tyre model and the delay, a small grid;
- friction mu (and, for the saturating tyres, the cornering-stiffness scale), a bounded search
  with scipy.optimize (minimize_scalar, then Nelder-Mead with bounds).

What the traces can tell apart, and so what is printed:
- only the sum of observation and action delay shows in command-to-reading traces (a reading
  k ticks late of a car that acts a ticks late looks like one that acts k + a ticks late), so the
  delay is printed as --env.action-delay with --env.obs-delay 0;
- with the linear tyres only mu x cornering_stiffness shows; the scale is printed as 1.

Segments: a start, a resume after a pause that changed the car (a held real car), a jump in the
car's clock and every reading with the collision indicator set (a wall contact is not in the
replay's open floor) end one and start the next. The PNG overlays the recorded traces, the
replay with the default settings and the replay with the fitted ones.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from envs.config import EnvConfig  # noqa: E402
from envs.sim import CONTROL_DT, SimCar  # noqa: E402
from envs.ticklog import PHASES, LogError, read_log  # noqa: E402

SIGNALS = ("speed", "yaw_rate", "accel_x", "accel_y")
FLOORS = (0.1, 0.1, 0.5, 0.5)  # smallest scale of each signal (m/s, rad/s, m/s^2, m/s^2)
MIN_SEGMENT = 10               # ticks: shorter segments are not replayed
MU_BOUNDS = (0.05, 1.5)
K_BOUNDS = (0.2, 5.0)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("log", help="a run log (runs/<run>/ticks-NNN.mcap)")
    p.add_argument("--png", default=None, help="overlay figure (default: beside the log)")
    p.add_argument("--max-delay", type=int, default=3, help="largest delay tried, control steps")
    p.add_argument("--tyres", nargs="+", default=["linear", "saturating"],
                   choices=["linear", "saturating"], help="tyre models tried")
    p.add_argument("--max-ticks", type=int, default=6000,
                   help="fit on at most this many ticks (the first ones), for speed")
    a = p.parse_args(argv)
    if a.max_delay < 0:
        p.error(f"--max-delay must be >= 0, got {a.max_delay}")
    if a.max_ticks < MIN_SEGMENT:
        p.error(f"--max-ticks must be >= {MIN_SEGMENT}, got {a.max_ticks}")
    return a


# --------------------------------------------------------------------------------- segments
def segments(run, max_ticks: int) -> list[tuple[int, int]]:
    """(first, last) rows of continuous driving: row ``first`` is the initial reading, rows
    first+1 .. last each hold the command that led to their reading."""
    n = min(len(run), max_ticks)
    out, first = [], None
    for i in range(n):
        commanded = not np.isnan(run.applied[i, 0])
        same_as_before = i > 0 and all(getattr(run, s)[i] == getattr(run, s)[i - 1]
                                       for s in ("speed", "steering", "yaw_rate", "car_stamp"))
        continuous = (first is not None and run.tick[i] == run.tick[i - 1] + 1
                      and run.car_stamp[i] - run.car_stamp[i - 1] < 1.5 * CONTROL_DT)
        if not commanded and PHASES[run.phase[i]] == "resume" and same_as_before:
            continue  # a pause that changed nothing (the sim): the drive goes on
        if run.collision[i] or not commanded or not continuous:
            if first is not None and i - 1 - first >= MIN_SEGMENT:
                out.append((first, i - 1))
            first = None if run.collision[i] else i
            continue
    if first is not None and n - 1 - first >= MIN_SEGMENT:
        out.append((first, n - 1))
    return out


def _previous_commands(run, first: int, count: int) -> list:
    """The ``count`` commands sent before row ``first``'s reading took effect (oldest first):
    rows first-count+1 .. first where they hold a command, else a stop at the reading's
    steering."""
    out = []
    for j in range(first - count + 1, first + 1):
        if 0 <= j and not np.isnan(run.applied[j, 0]):
            out.append(tuple(run.applied[j]))
        else:
            out.append((0.0, float(run.steering[first])))
    return out


# ----------------------------------------------------------------------------------- replay
def replay(run, segs, cfg: EnvConfig) -> np.ndarray:
    """The simulated (speed, yaw rate, accel x, accel y) at every replayed row: (n, 4), NaN
    where nothing was replayed."""
    out = np.full((len(run), 4), np.nan)
    car = SimCar(cfg)
    for first, last in segs:
        car.start(0)
        pending = _previous_commands(run, first, cfg.action_delay + 1)
        car.place(run.speed[first], run.steering[first], run.yaw_rate[first],
                  pending=pending[1:], servo=pending[0][1])
        for i in range(first + 1, last + 1):
            if np.isnan(run.applied[i, 0]):
                continue  # a pause that changed nothing: no command, no time
            r = car.step(*run.applied[i])
            out[i] = (r.speed, r.yaw_rate, r.accel_x, r.accel_y)
    return out


def replay_config(base: EnvConfig, mu: float, k: float, tyre: str, delay: int) -> EnvConfig:
    """The sim for replay: an open floor (no walls within reach), no sensor noise."""
    return dataclasses.replace(base, mu=float(mu), cornering_stiffness=float(k),
                               tyre_model=tyre, action_delay=int(delay), obs_delay=0,
                               lidar_noise=0.0, imu_noise=0.0, wall_radius=1e4,
                               inner_radius=0.0, pause_brake=False).validate()


class Fit:
    def __init__(self, run, segs):
        self.run, self.segs = run, segs
        rec = np.stack([getattr(run, s) for s in SIGNALS], axis=1)
        self.mask = np.zeros(len(run), dtype=bool)
        for first, last in segs:
            self.mask[first + 1:last + 1] = True
        self.mask &= np.all(np.isfinite(rec), axis=1) & ~np.isnan(run.applied[:, 0])
        self.rec = rec
        self.scale = np.maximum(np.nanstd(rec[self.mask], axis=0), FLOORS)
        self.evals = 0

    def residuals(self, sim: np.ndarray) -> np.ndarray:
        return ((sim - self.rec) / self.scale)[self.mask]

    def cost(self, cfg: EnvConfig) -> float:
        self.evals += 1
        r = self.residuals(replay(self.run, self.segs, cfg))
        r = np.where(np.isfinite(r), r, 1e3)  # a replay that blew up is a bad fit
        return float(np.mean(r * r))

    def rms(self, cfg: EnvConfig) -> np.ndarray:
        """Per-signal RMS error in the signals' units."""
        d = (replay(self.run, self.segs, cfg) - self.rec)[self.mask]
        return np.sqrt(np.mean(d * d, axis=0))


def fit(run, segs, base: EnvConfig, max_delay: int, tyres) -> dict:
    """The least-squares settings: a grid over tyre model x delay, a bounded search for mu (and
    the cornering-stiffness scale of the saturating tyres)."""
    from scipy.optimize import minimize, minimize_scalar

    f = Fit(run, segs)
    results = []
    for tyre in tyres:
        for delay in range(max_delay + 1):
            res = minimize_scalar(lambda mu: f.cost(replay_config(base, mu, 1.0, tyre, delay)),
                                  bounds=MU_BOUNDS, method="bounded", options={"xatol": 2e-3})
            results.append({"tyre": tyre, "delay": delay, "mu": float(res.x), "k": 1.0,
                            "cost": float(res.fun)})
    sat = [r for r in results if r["tyre"] == "saturating"]
    if sat:  # the saturating tyres separate mu (the limit) from the scale (the slope)
        b = min(sat, key=lambda r: r["cost"])
        res = minimize(lambda x: f.cost(replay_config(base, x[0], x[1], "saturating",
                                                      b["delay"])),
                       x0=[b["mu"], 1.0], method="Nelder-Mead", bounds=[MU_BOUNDS, K_BOUNDS],
                       options={"xatol": 2e-3, "fatol": 1e-6, "maxfev": 80})
        if res.fun < b["cost"]:
            b.update(mu=float(res.x[0]), k=float(res.x[1]), cost=float(res.fun))
    best = min(results, key=lambda r: r["cost"])
    return {"best": best, "table": results, "fit": f, "evals": f.evals}


def flags(best: dict) -> str:
    return (f"--env.mu {best['mu']:.3f} --env.cornering-stiffness {best['k']:.3f} "
            f"--env.tyre-model {best['tyre']} --env.obs-delay 0 "
            f"--env.action-delay {best['delay']}")


def figure(run, f: Fit, default_sim, fitted_sim, path: str, label: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (run.tick - run.tick[0]) * CONTROL_DT
    units = ("speed (m/s)", "yaw rate (rad/s)", "accel x (m/s²)", "accel y (m/s²)")
    fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    for j, ax in enumerate(axes):
        rec = np.where(f.mask, f.rec[:, j], np.nan)
        ax.plot(t, rec, color="k", lw=1.2, label="recorded")
        ax.plot(t, np.where(f.mask, default_sim[:, j], np.nan), color="tab:blue", lw=0.8,
                alpha=0.7, label="sim, default settings")
        ax.plot(t, np.where(f.mask, fitted_sim[:, j], np.nan), color="tab:red", lw=0.9,
                label=f"sim, fitted ({label})")
        ax.set_ylabel(units[j])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since the log's first tick (s); gaps: not replayed")
    axes[0].set_title(os.path.basename(run.path))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    a = parse(argv)
    try:
        run = read_log(a.log)
    except LogError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if run.problem:
        print(f"note: {run.problem}; fitting on the {len(run)} ticks read", file=sys.stderr)
    segs = segments(run, a.max_ticks)
    replayed = sum(last - first for first, last in segs)
    if replayed < MIN_SEGMENT:
        print(f"error: {a.log}: too little continuous driving to replay ({replayed} ticks; "
              f"each segment needs {MIN_SEGMENT})", file=sys.stderr)
        return 2
    import json
    try:
        base = EnvConfig(**json.loads(run.metadata.get("env_config", "{}")))
    except (TypeError, ValueError):
        base = EnvConfig()  # a log of another version: the defaults
    out = fit(run, segs, base, a.max_delay, a.tyres)
    best, f = out["best"], out["fit"]
    default = replay_config(EnvConfig(), EnvConfig().mu, 1.0, EnvConfig().tyre_model, 0)
    fitted = replay_config(base, best["mu"], best["k"], best["tyre"], best["delay"])
    print(f"replayed {replayed} ticks in {len(segs)} segments ({out['evals']} replays)")
    print("tyre        delay   mu      scale   cost")
    for r in sorted(out["table"], key=lambda r: r["cost"]):
        print(f"{r['tyre']:<11} {r['delay']:<7} {r['mu']:<7.3f} {r['k']:<7.3f} {r['cost']:.4f}")
    names = ", ".join(f"{s} {v:.3f}" for s, v in zip(SIGNALS, f.rms(default)))
    print(f"rms error, default settings: {names}")
    names = ", ".join(f"{s} {v:.3f}" for s, v in zip(SIGNALS, f.rms(fitted)))
    print(f"rms error, fitted settings:  {names}")
    if best["tyre"] == "linear":
        print("note: with the linear tyres only mu x cornering-stiffness shows; the scale is 1")
    print("note: the delay is obs + action delay (only the sum shows in the traces)")
    png = a.png or os.path.splitext(a.log)[0] + "_fit.png"
    figure(run, f, replay(run, segs, default), replay(run, segs, fitted), png,
           f"{best['tyre']}, mu {best['mu']:.2f}, delay {best['delay']}")
    print(f"figure: {png}")
    print(f"flags: {flags(best)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
