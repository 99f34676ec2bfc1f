"""What the run log (envs/ticklog.py) costs: per tick on the control thread, per tick on the
writer thread, the effect on a paced 20 ms loop, and the size of a minute of driving.

    python benchmarks/bench_ticklog.py [--ticks 3000] [--paced 500]

1. control thread: the time of TickLog.record (what the MDP's hook adds to a tick);
2. writer thread: encode + write + compress per tick, timed by running the writer's work inline;
3. a paced loop: ticks every 20 ms (sleep to the deadline, then one sim step with the MPPI base
   policy, as the real car's loop), without and with the log: how late each tick wakes up;
4. size: bytes per minute of driving (50 ticks a second, the full 1081-beam scan with the sim's
   1 cm range noise: a noisy float scan compresses little; a real mm-quantised one a bit more).
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
from envs import EnvConfig, ticklog  # noqa: E402


class Constant:
    def __call__(self, reading):
        return np.array([1.5, 0.3])

    def seed(self, seed):
        pass


def drive(env, ticks, paced=False):
    """Step ``env`` ``ticks`` times (paced: every 20 ms); returns the wake-up lateness, s."""
    late = []
    env.reset(seed=0)
    deadline = time.monotonic()
    for i in range(ticks):
        if paced:
            deadline += 0.02
            while (d := deadline - time.monotonic()) > 0:
                time.sleep(d)
            late.append(time.monotonic() - deadline)
        env.step(np.array([1.5, 0.25 + 0.1 * np.sin(i / 25)]))
    return np.array(late)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=3000, help="ticks for the cost and the size")
    p.add_argument("--paced", type=int, default=500, help="ticks of each paced 20 ms loop")
    args = p.parse_args()
    folder = tempfile.mkdtemp(prefix="bench_ticklog_")
    cfg = EnvConfig(wall_radius=8.0, max_episode_steps=10**9)

    # 1 + 4: the hook's cost on the control thread, and the file size
    env = envs.make(cfg, base=Constant())
    log = envs.log_ticks(env, folder)
    spent = []
    record = log.record

    def timed(*a, **k):
        t, c = time.perf_counter(), time.thread_time()
        record(*a, **k)
        spent.append((time.perf_counter() - t, time.thread_time() - c))

    log.record = timed
    drive(env, args.ticks)
    env.close()
    size = os.path.getsize(log.path)
    wall, cpu = np.array(spent).T
    print(f"control thread, TickLog.record: median {1e6 * np.median(wall):.0f} us, p99 "
          f"{1e6 * np.percentile(wall, 99):.0f} us, max {1e6 * wall.max():.0f} us per tick "
          f"(wall clock: includes waiting for the GIL and the CPU); its own CPU time: mean "
          f"{1e6 * cpu.mean():.0f} us")
    minutes = args.ticks * 0.02 / 60
    print(f"size: {size / len(ticklog.read_log(log.path)) / 1e3:.2f} kB per tick, "
          f"{size / minutes / 1e6:.1f} MB per minute of driving ({args.ticks} ticks)")

    # 2: the writer's work per tick, inline (the thread does the same, off the control loop)
    env = envs.make(cfg, base=Constant())
    log = envs.log_ticks(env, folder)
    log._put = lambda item: items.append(item)
    items = []
    drive(env, args.ticks)
    log._put = lambda item: None
    t = time.perf_counter()
    for item in items:
        if item[0] == "tick":
            log._write_tick(*item[1:])
    log._writer.finish()
    log._sync()
    writer = (time.perf_counter() - t) / args.ticks
    log._queue.put(("close",))
    log._thread.join()
    print(f"writer thread: {1e6 * writer:.0f} us per tick (encode, compress, write, fsync per "
          f"chunk), {100 * writer / 0.02:.1f} % of a 20 ms period")

    # 3: a paced 20 ms loop with the real base policy (MPPI), without and with the log, twice
    for logged in (False, True, False, True):  # alternated: the machine's load drifts
        env = envs.make(cfg)
        if logged:
            envs.log_ticks(env, folder)
        late = drive(env, args.paced, paced=True)
        env.close()
        print(f"paced 20 ms loop with MPPI, {'with   ' if logged else 'without'} the log: "
              f"wake-up late by mean {1e3 * late.mean():.2f} ms, p99 "
              f"{1e3 * np.percentile(late, 99):.2f} ms, max {1e3 * late.max():.2f} ms; ticks "
              f"over 20 ms late: {(late > 0.02).sum()}")


if __name__ == "__main__":
    main()
