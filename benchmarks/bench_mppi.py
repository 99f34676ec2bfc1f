"""MPPI solve time at the default sizes (1024 samples x 10 steps), the scan-to-cost-map time
included, on scans recorded while the MPPI baseline drives the simulated car on the default
arena (wall approaches, contacts and resets included). Prints median and p99 in ms, over all
scans and split by whether any return lies within the cost map's extent (near a wall: the
cost map's FFT runs) or none does (open space: it is skipped).

    python benchmarks/bench_mppi.py [--samples 1024] [--solves 1000]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
import mppi  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--solves", type=int, default=1000)
    args = p.parse_args()
    # record readings of the baseline's drive (collisions and resets included)
    cfg = envs.EnvConfig()
    env = envs.make(cfg, residual=False)
    driver = mppi.baseline_planner(cfg, seed=0)
    env.reset(seed=0)
    readings = []
    while len(readings) < 400:
        _, _, term, trunc, _ = env.step(driver(env.unwrapped.reading))
        readings.append(env.unwrapped.reading)
        if term or trunc:
            env.reset()
    planner = mppi.MPPI(mppi.MPPIConfig(num_samples=args.samples), seed=0)
    extent = planner.cfg.extent
    near = np.array([bool(((np.abs(r.scan * mppi.SCAN_COS) < extent)
                           & (np.abs(r.scan * mppi.SCAN_SIN) < extent)).any()) for r in readings])
    print(f"{len(readings)} scans, {near.sum()} with returns within the cost map's "
          f"+-{extent} m")
    for name, fn in [("cost map build", lambda r: planner.costmap.build(r.scan)),
                     ("collision indicator", lambda r: mppi.collision_indicator(r.scan)),
                     ("full solve", lambda r: planner.solve(r.scan, r.speed, r.steering))]:
        times, where = [], []
        for k in range(args.solves + 10):
            r = readings[k % len(readings)]
            t0 = time.perf_counter()
            fn(r)
            times.append(time.perf_counter() - t0)
            where.append(near[k % len(readings)])
        t, w = np.array(times[10:]) * 1e3, np.array(where[10:])
        parts = [("all", t), ("near a wall", t[w]), ("open space", t[~w])]
        print(f"{name:20s} {args.samples} x {planner.cfg.horizon}: " + ", ".join(
            f"{label} median {np.median(x):.3f} ms p99 {np.percentile(x, 99):.3f} ms"
            for label, x in parts if x.size))


if __name__ == "__main__":
    main()
