"""Control steps per second of the simulated car and of the full reset-free env, without the
MPPI base policy (a constant stand-in) and with it. One process, one core.

    python benchmarks/bench_env.py [--steps 20000]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
from envs.sim import SimCar  # noqa: E402


class Constant:
    def __call__(self, reading):
        return np.array([1.5, 0.1])

    def seed(self, seed):
        pass


def rate(fn, steps):
    t0 = time.perf_counter()
    fn(steps)
    return steps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    actions = np.stack([rng.uniform(-1, 3, 4096), rng.uniform(-0.4, 0.4, 4096)], axis=1)

    car = SimCar(envs.EnvConfig())

    def car_steps(n):
        car.start(0)
        for k in range(n):
            if k % 50 == 0:
                car.start(k)  # keep it off the walls: contact handling is a rarer path
            car.step(*actions[k % 4096])

    def env_steps(env):
        def run(n):  # episodes restart from the initial pose (a seeded reset), so that the
            env.reset(seed=0)  # count is of driving steps, not of reset-policy steps
            for k in range(n):
                _, _, term, trunc, _ = env.step(actions[k % 4096])
                if term or trunc:
                    env.reset(seed=k)
        return run

    plain = envs.make(envs.EnvConfig(), base=Constant())
    full = envs.make(envs.EnvConfig())
    print(f"simulated car alone (dynamics + 1081-beam scan): "
          f"{rate(car_steps, args.steps):8.0f} control steps/s")
    print(f"env, constant stand-in base policy:              "
          f"{rate(env_steps(plain), args.steps):8.0f} control steps/s")
    print(f"env, MPPI base policy (1024 x 10):               "
          f"{rate(env_steps(full), max(args.steps // 10, 200)):8.0f} control steps/s")


if __name__ == "__main__":
    main()
