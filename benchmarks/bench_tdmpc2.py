"""Speed of tdmpc2.py: planning latency, update time and the deadline mode, per model preset,
against the plain matmul throughput of the same machine.

    python benchmarks/bench_tdmpc2.py                    # 1M and 5M presets, 1 CPU thread
    python benchmarks/bench_tdmpc2.py --sizes 1 --threads 2

Per preset it prints: the learnable parameters; one planning call (official settings: horizon
3, 6 iterations, 512 samples) as GFLOP (counted by torch's FlopCounterMode), wall-clock median
and 99th percentile, CPU time, and the achieved GFLOP/s as a fraction of a plain fp32 torch
matmul; one update (batch 256) likewise; and the deadline mode at the real-car setting
(--plan-deadline-ms 15): latency median / p99, misses (calls over the budget) and the mean
MPPI iterations that fit, with 512 samples and with fewer. The weights are the untrained
initial ones: the cost of a call does not depend on them. On a shared machine wall-clock
figures are noisy; the CPU time (thread time) is the steadier one.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import tyro
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import tdmpc2  # noqa: E402

OBS_DIM, ACT_DIM = 75, 2  # the env's default observation and action sizes


@dataclass
class Args:
    sizes: list[int] = field(default_factory=lambda: [1, 5])
    """model presets to measure (tdmpc2.py --model-size)"""
    threads: int = 1
    """torch CPU threads"""
    cuda: bool = False
    """measure on CUDA instead"""
    plan_calls: int = 20
    """timed planning calls per preset (after 3 warm-up calls)"""
    update_calls: int = 5
    """timed updates per preset (after 2 warm-up updates)"""
    deadline_ms: float = tdmpc2.REAL_DEADLINE_MS
    """planning budget of the deadline mode (--real's default)"""
    deadline_calls: int = 200
    """timed planning calls in the deadline mode"""
    deadline_samples: list[int] = field(default_factory=lambda: [512, 64])
    """--num-samples settings of the deadline mode (512: official)"""


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, n: int, device) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and CPU (thread) seconds of n calls."""
    wall, cpu = [], []
    for _ in range(n):
        t, c = time.perf_counter(), time.thread_time()
        fn()
        sync(device)
        wall.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
    return np.array(wall), np.array(cpu)


def flops(fn) -> float:
    with FlopCounterMode(display=False) as fc:
        fn()
    return float(fc.get_total_flops())


def matmul_gflops(device, n: int, k: int, m: int, reps: int = 20) -> tuple[float, float]:
    """GFLOP/s of a plain fp32 (n x k) @ (k x m), by wall-clock and by CPU time."""
    a, b = torch.randn(n, k, device=device), torch.randn(k, m, device=device)
    for _ in range(3):
        a @ b
    wall, cpu = timed(lambda: a @ b, reps, device)
    return 2 * n * k * m / np.median(wall) / 1e9, 2 * n * k * m / np.median(cpu) / 1e9


def filled_buffer(horizon: int) -> tdmpc2.EpisodeBuffer:
    buf = tdmpc2.EpisodeBuffer(10**6, horizon, OBS_DIM, ACT_DIM)
    rng = np.random.default_rng(0)
    for T in (500, 120, 300, 45):
        buf.add(rng.random((T + 1, OBS_DIM)), rng.uniform(-1, 1, (T, ACT_DIM)), rng.random(T),
                np.r_[np.zeros(T - 1), 1.0])
    return buf


def ms(x) -> str:
    return f"median {np.median(x) * 1e3:7.1f} ms  p99 {np.percentile(x, 99) * 1e3:7.1f} ms"


def main() -> None:
    args = tyro.cli(Args)
    if args.cuda and not torch.cuda.is_available():
        sys.exit("error: --cuda was given but CUDA is not available")
    if min(args.plan_calls, args.update_calls, args.deadline_calls) < 1:
        sys.exit("error: the call counts must be >= 1")
    bad = [s for s in args.sizes if s not in tdmpc2.MODEL_SIZES]
    if bad:
        sys.exit(f"error: --sizes must be among {sorted(tdmpc2.MODEL_SIZES)}, got {bad}")
    device = torch.device("cuda" if args.cuda else "cpu")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    np.random.seed(0)
    where = torch.cuda.get_device_name() if args.cuda else f"CPU, {args.threads} thread(s)"
    print(f"tdmpc2.py speed on {where}, torch {torch.__version__}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    mm = {f"{n}x{k}x{m}": matmul_gflops(device, n, k, m)
          for n, k, m in ((512, 514, 512), (512, 130, 384), (2048, 2048, 2048))}
    peak_wall, peak_cpu = max(w for w, _ in mm.values()), max(c for _, c in mm.values())
    print("plain fp32 matmul GFLOP/s (wall / CPU time): "
          + ", ".join(f"{s} {w:.0f} / {c:.0f}" for s, (w, c) in mm.items()))

    def rate(f, wall, cpu) -> str:
        w, c = f / np.median(wall) / 1e9, f / np.median(cpu) / 1e9
        return (f"{w:.0f} GFLOP/s wall ({w / peak_wall:.0%} of the best matmul), {c:.0f} by CPU "
                f"time ({c / peak_cpu:.0%})")

    obs = np.random.rand(OBS_DIM).astype(np.float32)
    for size in args.sizes:
        a = tdmpc2.Args(model_size=size)
        tdmpc2.validate(a)
        agent = tdmpc2.TDMPC2(OBS_DIM, ACT_DIM, a, device)
        n_params = sum(p.numel() for p in agent.model.parameters() if p.requires_grad)
        print(f"\n--model-size {size}: {n_params / 1e6:.2f}M learnable parameters "
              f"(enc {a.enc_dim}, mlp {a.mlp_dim}, latent {a.latent_dim}, {a.num_q} Qs)")

        def plan():
            agent.plan(obs, t0=False, eval_mode=False)

        for _ in range(3):
            plan()
        f = flops(plan)
        wall, cpu = timed(plan, args.plan_calls, device)
        print(f"  planning ({a.iterations} it x {a.num_samples} samples x horizon {a.horizon}): "
              f"{f / 1e9:.1f} GFLOP/call\n    {ms(wall)}, CPU {np.median(cpu) * 1e3:.1f} ms\n"
              f"    {rate(f, wall, cpu)}")

        buf = filled_buffer(a.horizon)

        def update():
            agent.update(buf.sample(a.batch_size, device))

        for _ in range(2):
            update()
        f = flops(update)
        wall, cpu = timed(update, args.update_calls, device)
        print(f"  update (batch {a.batch_size}): {f / 1e9:.1f} GFLOP\n    {ms(wall)}, CPU "
              f"{np.median(cpu) * 1e3:.1f} ms\n    {rate(f, wall, cpu)}")

        for samples in args.deadline_samples:
            d = tdmpc2.Args(model_size=size, plan_deadline_ms=args.deadline_ms,
                            num_samples=samples, num_elites=min(64, samples),
                            num_pi_trajs=min(24, samples // 4))
            tdmpc2.validate(d)
            agent_d = tdmpc2.TDMPC2(OBS_DIM, ACT_DIM, d, device)
            agent_d.model.load_state_dict(agent.model.state_dict())
            iters = []

            def plan_d():
                iters.append(agent_d.plan(obs, t0=False, eval_mode=False)[1])

            for _ in range(5):
                plan_d()
            iters.clear()
            wall, cpu = timed(plan_d, args.deadline_calls, device)
            # what one iteration costs: all 6 without a deadline, less the prior-only call
            d.plan_deadline_ms = None
            _, full = timed(plan_d, 3, device)
            d.plan_deadline_ms = args.deadline_ms
            per_iter = (np.median(full) - np.median(cpu)) / d.iterations
            print(f"  deadline {args.deadline_ms:g} ms, {samples} samples: {ms(wall)}, CPU "
                  f"{np.median(cpu) * 1e3:.1f} ms\n    misses {np.mean(wall * 1e3 > args.deadline_ms):.1%}"
                  f", MPPI iterations {np.mean(iters[:args.deadline_calls]):.2f} of "
                  f"{d.iterations} per call (0: the policy prior's action); one iteration costs "
                  f"{per_iter * 1e3:.1f} ms CPU")


if __name__ == "__main__":
    main()
