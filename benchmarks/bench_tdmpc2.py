"""Speed of tdmpc2.py: planning latency, update time and the deadline mode, per model preset
and precision (fp32, --bf16), against the plain matmul throughput of the same machine.

    python benchmarks/bench_tdmpc2.py                    # 1M and 5M presets, fp32 and bf16
    python benchmarks/bench_tdmpc2.py --sizes 1 --threads 2 --precisions fp32

Per preset it prints: the learnable parameters; one planning call (official settings: horizon
3, 6 iterations, 512 samples) as GFLOP (counted by torch's FlopCounterMode), wall-clock median
and 99th percentile, CPU time, and the achieved GFLOP/s as a fraction of a plain fp32 torch
matmul; one update (batch 256) likewise; and the deadline mode at the real-car setting
(--plan-deadline-ms 15): latency median / p99, misses (calls over the budget) and the mean
MPPI iterations that fit, with 512 samples and with fewer. Then, per preset, the bf16 speed-up
and the projected wall-clock of a run of --episodes episodes of --episode-length steps
(update-to-data ratio 1: one update per step; one planning call per step after the random
warm-up; the env's own time left out). bf16 is measured on a CPU only where it has bf16 matrix
units (printed as detected). The weights are the untrained initial ones: the cost of a call
does not depend on them. On a shared machine wall-clock figures are noisy; the CPU time
(thread time) is the steadier one.
"""
from __future__ import annotations

import copy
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
    precisions: list[str] = field(default_factory=lambda: ["fp32", "bf16"])
    """fp32 and/or bf16 (tdmpc2.py --bf16)"""
    episodes: int = 200
    """episodes of the projected run (the paper's budget)"""
    episode_length: int = 400
    """mean episode length of the projected run, in steps"""
    set: list[str] = field(default_factory=list)
    """tdmpc2.py settings for the planning, update and projected-run figures, as FIELD=VALUE
    (e.g. --set batch_size=64 num_samples=128 num_elites=16 num_pi_trajs=6): the cost of a
    reduced configuration"""
    track_updates: int = 0
    """also: this many fp32 and bf16 updates from the same initialisation on the same fixed
    batches (the 1st --sizes preset), and how far the bf16 losses stray from the fp32 ones"""


def preset(args, size: int) -> "tdmpc2.Args":
    """tdmpc2.py's Args at one model preset with the --set overrides, validated."""
    from envs.config import parse_overrides
    try:
        kw = parse_overrides(tdmpc2.Args, args.set, "--set")
    except ValueError as e:
        sys.exit(f"error: {e}")
    a = tdmpc2.Args(model_size=size, **kw)
    tdmpc2.validate(a)
    return a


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


def matmul_gflops(device, n: int, k: int, m: int, dtype, reps: int = 20) -> tuple[float, float]:
    """GFLOP/s of a plain (n x k) @ (k x m) in dtype, by wall-clock and by CPU time."""
    a = torch.randn(n, k, device=device, dtype=dtype)
    b = torch.randn(k, m, device=device, dtype=dtype)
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
    if min(args.plan_calls, args.update_calls, args.deadline_calls, args.episodes,
           args.episode_length) < 1:
        sys.exit("error: the call counts, --episodes and --episode-length must be >= 1")
    if not args.precisions or set(args.precisions) - {"fp32", "bf16"}:
        sys.exit(f"error: --precisions must be among fp32, bf16, got {args.precisions}")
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
    units = tdmpc2.cpu_bf16_units()
    print("bf16 matrix units: " + (("supported by the GPU" if torch.cuda.is_bf16_supported()
                                     else "none on the GPU") if args.cuda
                                    else (", ".join(units) if units else "none detected")))
    precisions = list(args.precisions)
    if "bf16" in precisions and not (torch.cuda.is_bf16_supported() if args.cuda else units):
        print("bf16 left out: no bf16 matrix units (tdmpc2.py refuses --bf16 here)")
        precisions.remove("bf16")
    if not precisions:
        sys.exit("error: nothing left to measure")
    peaks = {}  # precision -> the best plain matmul's GFLOP/s (wall, CPU time)
    for prec in precisions:
        dtype = torch.bfloat16 if prec == "bf16" else torch.float32
        mm = {f"{n}x{k}x{m}": matmul_gflops(device, n, k, m, dtype)
              for n, k, m in ((512, 514, 512), (512, 130, 384), (2048, 2048, 2048))}
        peaks[prec] = max(w for w, _ in mm.values()), max(c for _, c in mm.values())
        print(f"plain {prec} matmul GFLOP/s (wall / CPU time): "
              + ", ".join(f"{s} {w:.0f} / {c:.0f}" for s, (w, c) in mm.items()))

    def rate(f, wall, cpu, prec) -> str:
        w, c = f / np.median(wall) / 1e9, f / np.median(cpu) / 1e9
        return (f"{w:.0f} GFLOP/s wall ({w / peaks[prec][0]:.0%} of the best {prec} matmul), "
                f"{c:.0f} by CPU time ({c / peaks[prec][1]:.0%})")

    if args.track_updates > 0:
        if "bf16" not in precisions:
            sys.exit("error: --track-updates needs bf16")
        track(args.sizes[0], args.track_updates, device)
    obs = np.random.rand(OBS_DIM).astype(np.float32)
    for size in args.sizes:
        times, weights = {}, None  # precision -> (plan, update) median CPU seconds
        for prec in precisions:
            times[prec], weights = measure(args, size, prec, device, obs, weights, rate)
        a = preset(args, size)
        steps = args.episodes * args.episode_length
        plans = max(steps - a.seed_steps, 0)  # the warm-up drives randomly
        print(f"  projected {args.episodes} episodes x {args.episode_length} steps = {steps:,} "
              f"steps ({steps:,} updates, {plans:,} planning calls after the {a.seed_steps} "
              f"warm-up steps), by CPU time, env not counted:")
        for prec, (p, u) in times.items():
            print(f"    {prec}: {(plans * p + steps * u) / 3600:.1f} h ({plans * p / 3600:.1f} h "
                  f"planning + {steps * u / 3600:.1f} h updates)")
        if len(times) == 2:
            (p32, u32), (p16, u16) = times["fp32"], times["bf16"]
            print(f"  bf16 speed-up (CPU time): planning {p32 / p16:.2f}x, update {u32 / u16:.2f}x")


def track(size: int, n: int, device) -> None:
    """n updates in fp32 and in bf16 from the same initialisation, on the same 8 fixed batches
    in turn: the largest relative difference of each loss, over all updates and over the last
    tenth."""
    a = tdmpc2.Args(model_size=size)
    tdmpc2.validate(a)
    buf = filled_buffer(a.horizon)
    np.random.seed(1)
    batches = [buf.sample(a.batch_size, device) for _ in range(8)]
    losses = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        a.bf16 = bf16
        agent = tdmpc2.TDMPC2(OBS_DIM, ACT_DIM, a, device)
        out = [agent.update(batches[i % 8]) for i in range(n)]
        losses[bf16] = {k: torch.stack([m[k] for m in out]).cpu().numpy() for k in out[0]}
    print(f"\n--model-size {size}: bf16 against fp32 over {n} updates on 8 fixed batches "
          f"(same initialisation), |bf16 - fp32| / |fp32|, max over all / over the last tenth:")
    for k in ("consistency_loss", "reward_loss", "value_loss", "termination_loss", "total_loss",
              "pi_loss", "grad_norm"):
        f, b = losses[False][k], losses[True][k]
        rel = np.abs(b - f) / np.maximum(np.abs(f), 1e-8)
        print(f"  {k:17s} {rel.max():8.2%} / {rel[-max(n // 10, 1):].max():8.2%}   "
              f"(fp32 {f[-1]:.4g}, bf16 {b[-1]:.4g} at the end)")


def measure(args, size, prec, device, obs, weights, rate):
    """One preset at one precision: planning, update and the deadline mode. Returns the median
    CPU seconds of (planning, update) and the weights used (shared by the next precision)."""
    bf16 = prec == "bf16"
    a = preset(args, size)
    a.bf16 = bf16  # set after validate: the units were checked above
    agent = tdmpc2.TDMPC2(OBS_DIM, ACT_DIM, a, device)
    if weights is not None:
        agent.model.load_state_dict(weights)
    weights = copy.deepcopy(agent.model.state_dict())
    n_params = sum(p.numel() for p in agent.model.parameters() if p.requires_grad)
    print(f"\n--model-size {size}, {prec}: {n_params / 1e6:.2f}M learnable parameters "
          f"(enc {a.enc_dim}, mlp {a.mlp_dim}, latent {a.latent_dim}, {a.num_q} Qs)"
          + (f", --set {' '.join(args.set)}" if args.set else ""))

    def plan():
        agent.plan(obs, t0=False, eval_mode=False)

    for _ in range(3):
        plan()
    f = flops(plan)
    wall, cpu = timed(plan, args.plan_calls, device)
    plan_cpu = np.median(cpu)
    print(f"  planning ({a.iterations} it x {a.num_samples} samples x horizon {a.horizon}): "
          f"{f / 1e9:.1f} GFLOP/call\n    {ms(wall)}, CPU {plan_cpu * 1e3:.1f} ms\n"
          f"    {rate(f, wall, cpu, prec)}")

    buf = filled_buffer(a.horizon)

    def update():
        agent.update(buf.sample(a.batch_size, device))

    for _ in range(2):
        update()
    f = flops(update)
    wall, cpu = timed(update, args.update_calls, device)
    update_cpu = np.median(cpu)
    print(f"  update (batch {a.batch_size}): {f / 1e9:.1f} GFLOP\n    {ms(wall)}, CPU "
          f"{update_cpu * 1e3:.1f} ms\n    {rate(f, wall, cpu, prec)}")

    for samples in args.deadline_samples:
        d = tdmpc2.Args(model_size=size, plan_deadline_ms=args.deadline_ms,
                        num_samples=samples, num_elites=min(64, samples),
                        num_pi_trajs=min(24, samples // 4))
        tdmpc2.validate(d)
        d.bf16 = bf16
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
    return (plan_cpu, update_cpu), weights

if __name__ == "__main__":
    main()
