"""MPPI solve time at the default sizes (1024 samples x 10 steps), the scan-to-cost-map time
included, on scans recorded while the simulated car drives. Prints median and p99 in ms.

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
    # record readings of a base-policy drive (collisions and resets included)
    env = envs.make(envs.EnvConfig())
    env.reset(seed=0)
    readings = []
    while len(readings) < 200:
        _, _, term, trunc, _ = env.step(np.zeros(2))
        readings.append(env.unwrapped.reading)
        if term or trunc:
            env.reset()
    planner = mppi.MPPI(mppi.MPPIConfig(num_samples=args.samples), seed=0)
    for name, fn in [("cost map build", lambda r: planner.costmap.build(r.scan)),
                     ("collision indicator", lambda r: mppi.collision_indicator(r.scan)),
                     ("full solve", lambda r: planner.solve(r.scan, r.speed, r.steering))]:
        times = []
        for k in range(args.solves):
            r = readings[k % len(readings)]
            t0 = time.perf_counter()
            fn(r)
            times.append(time.perf_counter() - t0)
        t = np.array(times[10:]) * 1e3
        print(f"{name:20s} {args.samples} x {planner.cfg.horizon}: median {np.median(t):.3f} ms, "
              f"p99 {np.percentile(t, 99):.3f} ms")


if __name__ == "__main__":
    main()
