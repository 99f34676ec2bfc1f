"""TD-MPC2 (Hansen, Su & Wang, ICLR 2024) for the reset-free racing car, in one file.

The paper's model-based learner. Read top to bottom: Args and the official model presets, the
helpers (symlog, two-hot, SimNorm, layers), the world model, the agent (update and latent MPPI
planning with a deadline), the replay buffer of whole episodes, checkpoints, and the loop.
Defaults are the official ones (5M preset, 101 bins, horizon 3, 512 samples, 6 iterations...).

Where the paper and the official code differ, the code is followed: the policy prior's entropy
bonus is the code's "scaled entropy" (see WorldModel.pi), and the policy's gradients are cleared
after its step, so that the world model's gradient norm and clip count only its own.

Differences from the official code, all forced by this task or made for the CPU:
- Schedule as in the paper: no gradient step while the car drives. The first episodes use
  uniform random actions until --seed-steps (2500) steps are collected; after that episode one
  burst of updates (as many as steps collected), then after every episode as many updates as it
  had steps (update-to-data ratio 1, as the official one update per env step).
- Episodic mode (the official termination head) is on: a collision is a termination (no
  bootstrap, planning stops adding reward after a predicted termination); a time-limit
  truncation is not (its last observation is stored and bootstrapped from).
- The Q ensemble is one module of stacked weights evaluated by one batched matmul per layer;
  where only the two random heads are used (TD target, policy loss, planning) only those two are
  computed (the same numbers: the other heads' outputs are discarded by the official code).
- --plan-deadline-ms: the MPPI iterations stop when the next one would exceed the budget
  (per-iteration time measured online); an action is always returned, at worst the policy
  prior's. --real uses it by default (15 ms of the 20 ms control period). Calls over the budget
  are counted (charts/deadline_misses) with the latency (charts/plan_ms_median, _p99).
- --bf16 (off by default): the matrix work of updates and planning in bf16 (autocast; the
  planner uses a bf16 copy of the weights, refreshed after updates), weights, optimiser state,
  losses and the two-hot / symlog arithmetic in fp32. Refused on a CPU without bf16 matrix units
  (AMX / AVX512-BF16), where bf16 would only be emulated.
- For the CPU: Mish and SimNorm are written out (the same functions; aten::mish and a softmax
  over groups of 8 are 2-5x slower there); acting runs in inference mode with no host
  sync but the returned action.
- Actions live in [-1, 1]^2 and are mapped affinely onto the env's box (a_env = centre + half*a):
  the full command [-1, 3] m/s x [-0.4189, 0.4189] rad, or the residual box with --residual
  (a = 0: the base action, Eq. 3).

  python tdmpc2.py                                     # 5M preset, simulated car
  python tdmpc2.py --model-size 1 --plan-deadline-ms 15
  python tdmpc2.py --eval-checkpoint runs/<run>/checkpoint.pt
  python tdmpc2.py --total-episodes 10 --seed-steps 100 --model-size 1   # the smallest run that
                                                       # updates (the default warm-up of 2500
                                                       # random steps takes 60-130 episodes)
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import random
import signal
import sys
import time
import zipfile
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import envs

ALGO = "tdmpc2"

# official presets: model size (M parameters) -> encoder/MLP/latent widths, encoder depth, Qs
MODEL_SIZES = {
    1: dict(enc_dim=256, mlp_dim=384, latent_dim=128, num_enc_layers=2, num_q=2),
    5: dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    19: dict(enc_dim=1024, mlp_dim=1024, latent_dim=768, num_enc_layers=3, num_q=5),
    48: dict(enc_dim=1792, mlp_dim=1792, latent_dim=768, num_enc_layers=4, num_q=5),
    317: dict(enc_dim=4096, mlp_dim=4096, latent_dim=1376, num_enc_layers=5, num_q=8),
}
SMALLEST_RUN = "python tdmpc2.py --total-episodes 10 --seed-steps 100 --model-size 1"
REAL_DEADLINE_MS = 15.0  # --real's default planning budget: fits the 20 ms control period


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """sets torch.backends.cudnn.deterministic"""
    cuda: bool = False
    """use CUDA (an error if it is not available)"""
    total_episodes: int = 200
    """episodes to run (the paper's budget); with --resume, the run's new total. The smallest run
    that updates: --total-episodes 10 --seed-steps 100 --model-size 1"""
    residual: bool = False
    """residual learning (w_b = 1, Eq. 3): the learner's action is a correction added to the MPPI
    base action"""
    real: bool = False
    """drive the physical car instead of the simulator (plans with --plan-deadline-ms 15 unless
    given)"""
    log_ticks: bool = False
    """record every control tick to runs/{run_name}/ticks-NNN.mcap (MCAP, ROS 2 types; a resume
    starts a new file); always on with --real"""
    capture_video: bool = False
    """record every --video-every-th episode of the simulated car (runs/{run_name}/videos)"""
    video_every: int = 25
    """with --capture-video: record episodes 1, 1 + N, 1 + 2N, ..."""
    save_model: bool = True
    """write runs/{run_name}/checkpoint.pt after every episode (needed for --resume)"""
    resume: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """continue the run of this checkpoint (same run folder, counters, replay buffer); its
    settings, except the budget, the machine and the devices (--real-car.*), which follow the
    command line (a note names any other flag given)"""
    eval_checkpoint: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """evaluate this checkpoint's planner deterministically (no exploration noise, no learning) and
    exit"""
    eval_episodes: int = 10
    """episodes of --eval-checkpoint"""
    threads: int = 1
    """torch CPU threads (torch.set_num_threads; 0 = torch's default)"""
    env: envs.EnvConfig = field(default_factory=envs.EnvConfig)
    """the environment"""
    real_car: envs.RealCarConfig = field(default_factory=envs.RealCarConfig)
    """the real car's devices (with --real)"""

    # Algorithm specific arguments
    model_size: int = 5
    """official preset: 1, 5, 19, 48 or 317 (M parameters); the five fields below override it"""
    enc_dim: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """encoder hidden width (None: the preset's)"""
    mlp_dim: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """hidden width of dynamics, reward, termination, policy and Q networks (None: the preset's)"""
    latent_dim: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """latent state size, a multiple of --simnorm-dim (None: the preset's)"""
    num_enc_layers: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """encoder layers (None: the preset's)"""
    num_q: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """Q-functions in the ensemble, >= 2 (None: the preset's)"""
    simnorm_dim: int = 8
    """SimNorm group size: the latent is split into groups of this many, each a softmax"""
    dropout: float = 0.01
    """dropout after the first layer of every Q-function"""
    num_bins: int = 101
    """bins of the discrete regression of reward and value (two-hot over symlog values)"""
    vmin: float = -10.0
    """lowest bin, in symlog space"""
    vmax: float = 10.0
    """highest bin, in symlog space"""
    log_std_min: float = -10.0
    """policy prior: lowest log std"""
    log_std_max: float = 2.0
    """policy prior: highest log std"""
    entropy_coef: float = 1e-4
    """policy prior: entropy bonus coefficient"""
    batch_size: int = 256
    """sub-trajectories per update"""
    buffer_size: int = 1_000_000
    """replay capacity in steps (oldest whole episodes are dropped beyond it)"""
    lr: float = 3e-4
    """Adam learning rate of the world model and the policy prior"""
    enc_lr_scale: float = 0.3
    """the encoder learns at lr * enc_lr_scale"""
    grad_clip_norm: float = 20.0
    """gradient-norm clip of the world model and of the policy prior"""
    tau: float = 0.01
    """Polyak rate of the target Q-functions and of the policy loss's Q scale"""
    rho: float = 0.5
    """temporal weight: the loss of rollout step t is weighted by rho^t"""
    consistency_coef: float = 20.0
    """weight of the latent consistency loss"""
    reward_coef: float = 0.1
    """weight of the reward loss"""
    value_coef: float = 0.1
    """weight of the value loss"""
    termination_coef: float = 1.0
    """weight of the termination loss"""
    discount: Annotated[float | None, tyro.conf.arg(metavar="FLOAT")] = None
    """discount factor (None: the official rule from the episode length, 0.99 at 500 steps)"""
    seed_steps: Annotated[int | None, tyro.conf.arg(metavar="INT")] = None
    """random warm-up steps before the first update (None: max(1000, 5 * episode length))"""
    horizon: int = 3
    """planning horizon and length of the training sub-trajectories"""
    iterations: int = 6
    """MPPI iterations per planning call"""
    num_samples: int = 512
    """action sequences per MPPI iteration (including the policy prior's)"""
    num_pi_trajs: int = 24
    """of those, sequences from the policy prior"""
    num_elites: int = 64
    """elite sequences that update the sampling distribution"""
    min_std: float = 0.05
    """lowest sampling std"""
    max_std: float = 2.0
    """highest (and initial) sampling std"""
    temperature: float = 0.5
    """MPPI temperature: elite score = exp(temperature * (value - max value))"""
    mpc: bool = True
    """act by latent planning (--no-mpc: by the policy prior alone)"""
    plan_deadline_ms: Annotated[float | None, tyro.conf.arg(metavar="FLOAT")] = None
    """planning budget per action in ms: stop iterating before it is exceeded (None: run all
    iterations; with --real the default is 15 ms)"""
    bf16: bool = False
    """mixed precision: the matrix work of updates and planning in bf16 (autocast); weights,
    optimiser state, losses and the two-hot / symlog arithmetic stay fp32. On a CPU it needs bf16
    matrix units (AMX or AVX512-BF16; refused without them, where bf16 is only emulated)"""


def obs_dim_of(cfg: envs.EnvConfig) -> int:
    """The env's observation size (Eq. 1): L steps x (5 readings + beams + base action (2))."""
    return cfg.history * (5 + cfg.num_beams + 2)


ACT_DIM = 2  # [speed, steering]


def cpu_bf16_units() -> list[str]:
    """The CPU's bf16 matrix instructions as /proc/cpuinfo names them (x86: amx_bf16,
    avx512_bf16; Arm: bf16); empty where there are none or the file cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    have = set(line.split(":", 1)[1].split())
                    return [u for u in ("amx_bf16", "avx512_bf16", "bf16") if u in have]
    except OSError:
        pass
    return []


def resolve(args: Args) -> None:
    """Fill the fields left to a preset or to the official rules (in place)."""
    for k, v in MODEL_SIZES[args.model_size].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    T = args.env.max_episode_steps
    if args.seed_steps is None:
        args.seed_steps = max(1000, 5 * T)
    if args.discount is None:  # official: frac = T / 5, gamma = clip((frac - 1) / frac, .95, .995)
        frac = T / 5
        args.discount = float(min(max((frac - 1) / frac, 0.95), 0.995))
    if args.real and args.plan_deadline_ms is None:
        args.plan_deadline_ms = REAL_DEADLINE_MS


# ---------------------------------------------------------------------------------------------
# helpers: symlog, discrete regression (two-hot), SimNorm, layers
# ---------------------------------------------------------------------------------------------
def symlog(x):
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x):
    return torch.sign(x) * torch.expm1(x.abs())


def two_hot(x, bins):
    """Scalars (..., 1) -> (..., num_bins): symlog(x) split between its two nearest bins."""
    vmin, vmax, n = bins[0], bins[-1], bins.numel()
    pos = (symlog(x).clamp(vmin, vmax) - vmin) / ((vmax - vmin) / (n - 1))
    lo = pos.floor().clamp(max=n - 1)
    frac = pos - lo
    lo = lo.long()
    out = torch.zeros(*x.shape[:-1], n, device=x.device, dtype=x.dtype)
    out.scatter_(-1, lo, 1 - frac)
    return out.scatter_add(-1, (lo + 1).clamp(max=n - 1), frac)


def two_hot_inv(logits, bins):
    """Logits (..., num_bins) -> scalars (..., 1): symexp of the expected bin."""
    return symexp((F.softmax(logits, dim=-1) * bins).sum(-1, keepdim=True))


def soft_ce(logits, target, bins):
    """Cross-entropy between predicted bins and the two-hot encoding of the target, (..., 1)."""
    return -(two_hot(target, bins) * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)


class SimNorm(nn.Module):
    """Simplicial normalisation: the latent, split into groups of `dim`, a softmax per group.
    (Written out: F.softmax over a last dim of 8 is several times slower on CPU.)"""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        x = x.unflatten(-1, (-1, self.dim))
        e = (x - x.amax(-1, keepdim=True)).exp()
        return (e / e.sum(-1, keepdim=True)).flatten(-2)


def tanh_softplus(x):
    """tanh(softplus(x)) = 2 / (1 + q^2) - 1 with q = sigmoid(-x) = 1 / (1 + e^x) (a new tensor)."""
    q = torch.sigmoid(-x)
    return q.mul_(q).add_(1).reciprocal_().mul_(2).sub_(1)


class MishFn(torch.autograd.Function):
    """Mish, x tanh(softplus(x)), with its derivative written out: the same function, 2-3x
    faster on CPU than aten::mish, whose loop is not vectorised."""

    @staticmethod
    def forward(ctx, x):
        t = tanh_softplus(x)
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    def backward(ctx, g):
        x, t = ctx.saved_tensors
        # d/dx x tanh(softplus(x)) = t + x (1 - t^2) sigmoid(x)
        return g * torch.addcmul(t, x * (1 - t * t), torch.sigmoid(x))


def mish(x):
    if torch.is_grad_enabled():
        return MishFn.apply(x)
    return tanh_softplus(x).mul_(x)  # acting: no autograd bookkeeping, in place


class Mish(nn.Module):
    def forward(self, x):
        return mish(x)


def mlp(in_dim: int, hidden: list[int], out_dim: int, out_act: nn.Module | None = None):
    """Hidden layers Linear -> LayerNorm -> Mish; the last layer plain Linear, or
    Linear -> LayerNorm -> out_act (SimNorm for the latent)."""
    dims, layers = [in_dim] + hidden, []
    for i, o in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(i, o), nn.LayerNorm(o), Mish()]
    if out_act is None:
        layers.append(nn.Linear(dims[-1], out_dim))
    else:
        layers += [nn.Linear(dims[-1], out_dim), nn.LayerNorm(out_dim), out_act]
    return nn.Sequential(*layers)


class QEnsemble(nn.Module):
    """num_q Q-functions [z, a] -> num_bins logits, each Linear -> Dropout (first layer) ->
    LayerNorm -> Mish, twice, then Linear. The heads' weights are stacked, (num_q, in, out),
    so one batched matmul per layer evaluates every head (or the chosen ones) at once."""

    def __init__(self, num_q: int, in_dim: int, hidden: int, out_dim: int, dropout: float):
        super().__init__()
        dims = [in_dim, hidden, hidden, out_dim]
        self.weight = nn.ParameterList(
            [nn.Parameter(nn.init.trunc_normal_(torch.empty(num_q, i, o), std=0.02))
             for i, o in zip(dims[:-1], dims[1:])])
        self.bias = nn.ParameterList([nn.Parameter(torch.zeros(num_q, 1, o)) for o in dims[1:]])
        self.ln_weight = nn.ParameterList([nn.Parameter(torch.ones(num_q, 1, hidden))
                                           for _ in range(2)])
        self.ln_bias = nn.ParameterList([nn.Parameter(torch.zeros(num_q, 1, hidden))
                                         for _ in range(2)])
        self.dropout = dropout

    def forward(self, x, heads=None, detach: bool = False):
        """x (N, in) -> (E, N, out) for all heads, or for `heads` (indices) only. detach: the
        weights as constants (the policy loss must not move the Q-functions)."""
        params = [self.weight, self.bias, self.ln_weight, self.ln_bias]
        params = [[p if heads is None else p[heads] for p in group] for group in params]
        if detach:
            params = [[p.detach() for p in group] for group in params]
        w, b, g, beta = params
        h = x.expand(w[0].shape[0], *x.shape)
        for i in range(3):
            h = torch.baddbmm(b[i], h, w[i])
            if i < 2:
                if i == 0 and self.dropout > 0:
                    h = F.dropout(h, self.dropout, self.training)
                # the affine part in h's dtype: under --bf16 the hidden layers stay bf16
                h = mish(torch.addcmul(beta[i].to(h.dtype), F.layer_norm(h, h.shape[-1:]),
                                       g[i].to(h.dtype)))
        return h


# ---------------------------------------------------------------------------------------------
# the world model: encoder, latent dynamics, reward, termination, policy prior, Q ensemble
# ---------------------------------------------------------------------------------------------
class WorldModel(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, a: Args):
        super().__init__()
        L, M = a.latent_dim, a.mlp_dim
        self.encoder = mlp(obs_dim, max(a.num_enc_layers - 1, 1) * [a.enc_dim], L,
                           SimNorm(a.simnorm_dim))
        self.dynamics = mlp(L + act_dim, [M, M], L, SimNorm(a.simnorm_dim))
        self.reward_head = mlp(L + act_dim, [M, M], a.num_bins)
        self.termination_head = mlp(L, [M, M], 1)
        self.pi_head = mlp(L, [M, M], 2 * act_dim)
        self.apply(self._init)  # before the ensemble: it initialises its own weights
        self.qs = QEnsemble(a.num_q, L + act_dim, M, a.num_bins, a.dropout)
        # zero-initialised last layers: reward and values start at exactly 0
        nn.init.zeros_(self.reward_head[-1].weight)
        nn.init.zeros_(self.qs.weight[-1])
        self.target_qs = copy.deepcopy(self.qs).requires_grad_(False)
        self.register_buffer("bins", torch.linspace(a.vmin, a.vmax, a.num_bins))
        self.log_std_min, self.log_std_max = a.log_std_min, a.log_std_max
        self.num_q = a.num_q

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)

    # Every network's output is returned in fp32 (.float(): a no-op in fp32), so that under
    # --bf16 only the networks' insides are bf16 and the latents, two-hot decoding, log-probs,
    # losses and the planner's arithmetic are fp32.
    def encode(self, obs):
        return self.encoder(obs).float()

    def next(self, z, a):
        return self.dynamics(torch.cat([z, a], -1)).float()

    def reward(self, z, a):
        """Reward logits (..., num_bins)."""
        return self.reward_head(torch.cat([z, a], -1)).float()

    def termination(self, z):
        """Termination logit (..., 1) of the latent state reached."""
        return self.termination_head(z).float()

    def pi(self, z):
        """Policy prior: (sampled action, mean action, entropy term), actions tanh-squashed.
        The entropy term is the official code's "scaled entropy": minus the action size times
        the Gaussian log-probability of the pre-squash sample, without the tanh correction
        (the paper's squashed log-probability is not what the official policy loss uses; the
        official code writes it as -log_prob * scaled / (log_prob + 1e-8), which differs from
        this by a relative 1e-8 / |log_prob|)."""
        mean, log_std = self.pi_head(z).float().chunk(2, -1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(log_std) + 1)  # smoothly into [log_std_min, log_std_max]
        eps = torch.randn_like(mean)
        gauss = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        action = torch.tanh(mean + eps * log_std.exp())
        return action, torch.tanh(mean), -mean.shape[-1] * gauss

    def q(self, z, a, kind: str = "all", target: bool = False, detach: bool = False):
        """kind 'all': logits of every head (num_q, ..., bins); 'min' / 'avg': the min / mean
        value (..., 1) of two heads drawn at random (only those two are computed)."""
        x = torch.cat([z, a], -1)
        lead = x.shape[:-1]
        net = self.target_qs if target else self.qs
        heads = None if kind == "all" or self.num_q == 2 else torch.randperm(
            self.num_q, device=x.device)[:2]
        out = net(x.reshape(-1, x.shape[-1]), heads, detach).float().unflatten(1, lead)
        if kind == "all":
            return out
        v = two_hot_inv(out, self.bins)
        return v.min(0).values if kind == "min" else v.mean(0)

    @torch.no_grad()
    def soft_update_target(self, tau: float):
        for tp, p in zip(self.target_qs.parameters(), self.qs.parameters()):
            tp.lerp_(p, tau)


class RunningScale:
    """Running 5th-95th percentile range of Q (at least 1), Polyak-averaged at rate tau; the
    policy loss divides Q by it so that its size does not depend on the reward scale."""

    def __init__(self, tau: float, device):
        self.value = torch.ones((), device=device)
        self.tau = tau

    @staticmethod
    def percentile(sorted_x, p: float):
        """Linear interpolation between order statistics (no host sync, unlike torch.quantile)."""
        pos = p * (len(sorted_x) - 1)
        i, w = int(pos), pos - int(pos)
        return sorted_x[i] * (1 - w) + sorted_x[min(i + 1, len(sorted_x) - 1)] * w

    def update(self, x):
        x = x.detach().flatten().float().sort().values
        spread = self.percentile(x, 0.95) - self.percentile(x, 0.05)
        self.value.lerp_(torch.clamp(spread, min=1.0), self.tau)


# ---------------------------------------------------------------------------------------------
# the agent: update and latent MPPI planning
# ---------------------------------------------------------------------------------------------
class TDMPC2:
    def __init__(self, obs_dim: int, act_dim: int, a: Args, device):
        self.a, self.device, self.act_dim = a, device, act_dim
        self.model = WorldModel(obs_dim, act_dim, a).to(device).eval()
        m = self.model
        self.optim = torch.optim.Adam([
            {"params": m.encoder.parameters(), "lr": a.lr * a.enc_lr_scale},
            {"params": [*m.dynamics.parameters(), *m.reward_head.parameters(),
                        *m.termination_head.parameters(), *m.qs.parameters()]},
        ], lr=a.lr)
        self.pi_optim = torch.optim.Adam(m.pi_head.parameters(), lr=a.lr, eps=1e-5)
        self.scale = RunningScale(a.tau, device)
        self.rho = a.rho ** torch.arange(a.horizon + 1, dtype=torch.float32, device=device)
        self.prev_mean = torch.zeros(a.horizon, act_dim, device=device)
        # deadline mode: running estimate of one MPPI iteration's time; when not even one fits,
        # one is still run ("probe") after probe_in more calls, to notice a freer CPU
        self.iter_seconds: float | None = None
        self.probe_every = self.probe_in = 8
        # --bf16: planning and acting use a bf16 copy of the weights, refreshed when they have
        # changed (under inference mode autocast would cast every weight at every use)
        self.version, self._bf16_model, self._bf16_version = 0, None, -1

    def acting_model(self) -> WorldModel:
        """The model that plans and acts: the model itself, or under --bf16 its bf16 copy (the
        bins stay fp32), refreshed after updates and loads."""
        if not self.a.bf16:
            return self.model
        if self._bf16_version != self.version:
            # ordinary tensors even when called from plan(): inference tensors cannot be
            # refreshed in place later
            with torch.inference_mode(False), torch.no_grad():
                if self._bf16_model is None:
                    self._bf16_model = copy.deepcopy(self.model).to(torch.bfloat16).eval()
                    for p in self._bf16_model.parameters():
                        p.grad = None
                        p.requires_grad_(False)
                for dst, src in zip(self._bf16_model.parameters(), self.model.parameters()):
                    dst.copy_(src)
                self._bf16_model.bins = self.model.bins
            self._bf16_version = self.version
        return self._bf16_model

    def autocast(self):
        """--bf16: the matrix work in bf16 (torch.autocast; a no-op context without it)."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.a.bf16)

    # --- learning: the update rules (each a method a test can run on a hand-made batch) ---
    def td_target(self, next_z, reward, terminated):
        """The value loss's target (official _td_target): r + gamma (1 - terminated) times the
        min of two random target Q heads at the policy prior's sampled action in the next
        latent. A collision (terminated) ends the MDP: its target is r alone; a time-limit
        truncation is stored as not terminated and bootstraps."""
        m = self.model
        with torch.no_grad():
            next_a = m.pi(next_z)[0]
            return reward + self.a.discount * (1 - terminated) * m.q(next_z, next_a, "min",
                                                                      target=True)

    def world_model_loss(self, batch):
        """The world model's loss on a batch of sub-trajectories: obs (H+1, B, D), action
        (H, B, A), reward and terminated (H, B, 1). Returns (total, its parts, the latent
        rollout (H+1, B, L)); leaves the model in training mode. Under --bf16 it runs inside
        self.autocast()."""
        a, m = self.a, self.model
        obs, action, reward, terminated = batch
        H = a.horizon
        with torch.no_grad():  # TD targets from the encoded next observations
            next_z = m.encode(obs[1:])
            td_target = self.td_target(next_z, reward, terminated)
        m.train()
        # latent rollout from the first observation; consistency with the encoded next ones
        zs = [m.encode(obs[0])]
        consistency = 0.0
        for t in range(H):
            zs.append(m.next(zs[-1], action[t]))
            consistency = consistency + self.rho[t] * F.mse_loss(zs[-1], next_z[t])
        zs = torch.stack(zs)
        rho = self.rho[:H]
        reward_loss = (soft_ce(m.reward(zs[:-1], action), reward, m.bins).mean((1, 2)) * rho).sum()
        q_logits = m.q(zs[:-1], action, "all")  # (num_q, H, B, bins)
        value_loss = (soft_ce(q_logits, td_target.expand_as(q_logits[..., :1]), m.bins)
                      .mean((2, 3)) * rho).sum()
        termination_loss = F.binary_cross_entropy_with_logits(m.termination(zs[1:]), terminated)
        parts = {"consistency_loss": consistency / H, "reward_loss": reward_loss / H,
                 "value_loss": value_loss / (H * a.num_q), "termination_loss": termination_loss}
        total = (a.consistency_coef * parts["consistency_loss"]
                 + a.reward_coef * parts["reward_loss"] + a.value_coef * parts["value_loss"]
                 + a.termination_coef * termination_loss)
        return total, parts, zs

    def policy_loss(self, zs):
        """The policy prior's loss on (detached) latents (H+1, B, L): minus the scaled Q (mean
        of two heads, held fixed) and the entropy bonus, weighted by rho^t. Returns (loss,
        entropy term)."""
        m = self.model
        pi_action, _, entropy = m.pi(zs)
        q = m.q(zs, pi_action, "avg", detach=True)
        self.scale.update(q[0])
        q = q / self.scale.value
        return (-(self.a.entropy_coef * entropy + q).mean((1, 2)) * self.rho).mean(), entropy

    def update(self, batch) -> dict:
        """One gradient step of the world model and one of the policy prior on a batch of
        sub-trajectories (see world_model_loss)."""
        a, m = self.a, self.model
        with self.autocast():  # the backward passes run outside, as autocast wants
            total, parts, zs = self.world_model_loss(batch)
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = nn.utils.clip_grad_norm_(m.parameters(), a.grad_clip_norm)
        self.optim.step()

        with self.autocast():
            pi_loss, entropy = self.policy_loss(zs.detach())
        pi_loss.backward()
        nn.utils.clip_grad_norm_(m.pi_head.parameters(), a.grad_clip_norm)
        self.pi_optim.step()
        # cleared here, as in the official code: the next update's world-model gradient norm
        # and clip (over all of the model's parameters) must see only the world model's own
        self.pi_optim.zero_grad(set_to_none=True)
        m.soft_update_target(a.tau)
        m.eval()
        self.version += 1
        return {**{k: v.detach() for k, v in parts.items()}, "total_loss": total.detach(),
                "pi_loss": pi_loss.detach(), "grad_norm": grad_norm.detach(),
                "pi_scale": self.scale.value.clone(), "entropy": entropy.detach().mean()}

    # --- planning ---
    def estimate_value(self, z, actions):
        """Return of each action sequence (N samples) in the model: discounted predicted rewards
        until a predicted termination, then the value of the policy prior (two Q heads)."""
        a, m = self.a, self.acting_model()
        G, discount = 0.0, 1.0
        alive = torch.ones(z.shape[0], 1, device=z.device)
        for t in range(a.horizon):
            r = two_hot_inv(m.reward(z, actions[t]), m.bins)
            z = m.next(z, actions[t])
            G = G + discount * alive * r
            discount *= a.discount
            alive = alive * (m.termination(z) <= 0).float()  # p(termination) > 0.5: stop
        return G + discount * alive * m.q(z, m.pi(z)[0], "avg")

    @torch.inference_mode()
    def plan(self, obs: np.ndarray, t0: bool, eval_mode: bool) -> tuple[np.ndarray, int]:
        """MPPI in latent space (official: elites, temperature, warm start from the previous
        mean shifted by one step). Returns the action in [-1, 1] and the iterations run."""
        a, m = self.a, self.acting_model()
        start = time.perf_counter()
        deadline = None if a.plan_deadline_ms is None else a.plan_deadline_ms / 1000.0
        H, S, P, A = a.horizon, a.num_samples, a.num_pi_trajs, self.act_dim
        with self.autocast():  # under --bf16: casts the inputs (the weights are bf16 already)
            z = m.encode(torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0))
            actions = torch.empty(H, S, A, device=self.device)
            if P > 0:  # sequences of the policy prior, rolled out in the model
                zp = z.expand(P, -1)
                for t in range(H):
                    actions[t, :P] = m.pi(zp)[0]
                    if t < H - 1:
                        zp = m.next(zp, actions[t, :P])
            mean = torch.zeros(H, A, device=self.device)
            std = torch.full((H, A), a.max_std, device=self.device)
            if not t0:
                mean[:-1] = self.prev_mean[1:]  # warm start
            z = z.expand(S, -1)
            done, probe = 0, False
            for _ in range(a.iterations):
                if deadline is not None and self.iter_seconds is not None and (
                        time.perf_counter() - start + self.iter_seconds > deadline):
                    if done > 0 or self.probe_in > 0:  # the next iteration would be late: stop
                        self.probe_in -= done == 0
                        break
                    probe = True  # none has fit for a while: run one to re-measure (see below)
                t_iter = time.perf_counter()
                noise = torch.randn(H, S - P, A, device=self.device)
                actions[:, P:] = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
                value = self.estimate_value(z, actions).nan_to_num(0)
                elite = torch.topk(value.squeeze(1), a.num_elites).indices
                elite_value, elite_actions = value[elite], actions[:, elite]
                score = torch.exp(a.temperature * (elite_value - elite_value.max()))
                score = score / score.sum()
                mean = (score.unsqueeze(0) * elite_actions).sum(1)
                std = ((score.unsqueeze(0) * (elite_actions - mean.unsqueeze(1)) ** 2).sum(1)
                       .sqrt().clamp(a.min_std, a.max_std))
                done += 1
                if deadline is not None:  # measure the iteration (CUDA: wait for it to finish)
                    if self.device.type == "cuda":
                        torch.cuda.synchronize()
                    dt = time.perf_counter() - t_iter  # estimate: up at once, down slowly
                    self.iter_seconds = dt if self.iter_seconds is None else max(
                        dt, 0.9 * self.iter_seconds + 0.1 * dt)
            if done == 0:  # no iteration fits the budget: the policy prior's action
                sample, prior_mean, _ = m.pi(z[:1])
                action = prior_mean[0] if eval_mode else sample[0]
            else:  # one elite sequence drawn by score; its first action
                pick = torch.multinomial(score.squeeze(1), 1)
                action = elite_actions[0, pick[0]]
                if not eval_mode:  # exploration noise of the final std
                    action = (action + std[0] * torch.randn(A, device=self.device)).clamp(-1, 1)
        self.prev_mean.copy_(mean)
        action = action.cpu().numpy()  # the one host sync
        if probe:  # a probe that was late doubles the wait for the next one (at most 1024 calls)
            late = time.perf_counter() - start > deadline
            self.probe_every = min(2 * self.probe_every, 1024) if late else 8
            self.probe_in = self.probe_every
        return action, done

    @torch.inference_mode()
    def act_prior(self, obs: np.ndarray, eval_mode: bool) -> np.ndarray:
        """--no-mpc: the policy prior alone (its mean when evaluating)."""
        m = self.acting_model()
        with self.autocast():
            z = m.encode(torch.as_tensor(obs, dtype=torch.float32, device=self.device)
                         .unsqueeze(0))
            sample, mean, _ = m.pi(z)
        return (mean if eval_mode else sample)[0].cpu().numpy()

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "optim": self.optim.state_dict(),
                "pi_optim": self.pi_optim.state_dict(), "scale": self.scale.value.clone()}

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["model"])
        self.optim.load_state_dict(d["optim"])
        self.pi_optim.load_state_dict(d["pi_optim"])
        self.scale.value.copy_(d["scale"])
        self.version += 1


# ---------------------------------------------------------------------------------------------
# replay buffer of whole episodes
# ---------------------------------------------------------------------------------------------
class EpisodeBuffer:
    """Episodes stored back to back. Entry i of an episode holds obs_i and the action, reward
    and termination flag of the transition that led to it (entry 0: zeros, never used). A
    sample is horizon + 1 consecutive entries of ONE episode: it never crosses a boundary."""

    def __init__(self, capacity: int, horizon: int, obs_dim: int, act_dim: int):
        self.capacity, self.horizon = capacity, horizon
        self.obs = np.zeros((0, obs_dim), np.float32)
        self.action = np.zeros((0, act_dim), np.float32)
        self.reward = np.zeros((0, 1), np.float32)
        self.terminated = np.zeros((0, 1), np.float32)
        self.lengths: list[int] = []  # entries (= transitions + 1) per episode
        self.starts = np.zeros(0, np.int64)

    @property
    def steps(self) -> int:
        return len(self.obs) - len(self.lengths)

    def add(self, obs, action, reward, terminated) -> None:
        """One episode: obs (T+1, D), action (T, A), reward (T,), terminated (T,)."""
        pad = lambda x: np.concatenate([np.zeros((1, *x.shape[1:]), np.float32), x])
        self.obs = np.concatenate([self.obs, np.asarray(obs, np.float32)])
        self.action = np.concatenate([self.action, pad(np.asarray(action, np.float32))])
        self.reward = np.concatenate([self.reward, pad(np.asarray(reward, np.float32)[:, None])])
        self.terminated = np.concatenate(
            [self.terminated, pad(np.asarray(terminated, np.float32)[:, None])])
        self.lengths.append(len(obs))
        while self.steps > self.capacity and len(self.lengths) > 1:  # drop the oldest episode
            n = self.lengths.pop(0)
            self.obs, self.action = self.obs[n:], self.action[n:]
            self.reward, self.terminated = self.reward[n:], self.terminated[n:]
        self._index()

    def _index(self) -> None:
        offsets = np.cumsum([0] + self.lengths[:-1])
        self.starts = np.concatenate([np.arange(o, o + n - self.horizon) for o, n in
                                      zip(offsets, self.lengths) if n > self.horizon]
                                     or [np.zeros(0, np.int64)]).astype(np.int64)

    def sample(self, batch_size: int, device):
        idx = self.starts[np.random.randint(len(self.starts), size=batch_size)]
        idx = idx[None, :] + np.arange(self.horizon + 1)[:, None]  # (H+1, B)
        t = lambda x: torch.as_tensor(x, device=device)
        return (t(self.obs[idx]), t(self.action[idx[1:]]), t(self.reward[idx[1:]]),
                t(self.terminated[idx[1:]]))

    def state_dict(self) -> dict:
        return {"obs": torch.from_numpy(self.obs), "action": torch.from_numpy(self.action),
                "reward": torch.from_numpy(self.reward),
                "terminated": torch.from_numpy(self.terminated), "lengths": list(self.lengths)}

    def load_state_dict(self, d: dict) -> None:
        self.obs, self.action = d["obs"].numpy(), d["action"].numpy()
        self.reward, self.terminated = d["reward"].numpy(), d["terminated"].numpy()
        self.lengths = list(d["lengths"])
        self._index()


# ---------------------------------------------------------------------------------------------
# checkpoints (weights_only-safe: tensors, numbers, strings, lists, dicts)
# ---------------------------------------------------------------------------------------------
def rng_state() -> dict:
    np_state = np.random.get_state(legacy=False)
    return {"random": random.getstate(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state() if torch.cuda.is_available() else None,
            "numpy": {"key": torch.as_tensor(np_state["state"]["key"].astype(np.int64)),
                      "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                      "gauss": float(np_state["gauss"])}}


def set_rng_state(s: dict) -> None:
    random.setstate((s["random"][0], tuple(s["random"][1]), s["random"][2]))
    torch.set_rng_state(s["torch"].cpu())
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state(s["cuda"].cpu())
    n = s["numpy"]
    np.random.set_state({"bit_generator": "MT19937", "has_gauss": n["has_gauss"], "gauss": n["gauss"],
                         "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]}})


def dataclass_from(cls, d: dict):
    """Rebuild a (nested) config dataclass from a checkpoint's dict, ignoring unknown keys."""
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            if isinstance(v, dict) and dataclasses.is_dataclass(f.default_factory):
                v = dataclass_from(f.default_factory, v)  # the nested --env / --real-car
            kw[f.name] = v
    return cls(**kw)


def unreadable(path: str) -> str:
    """Why torch.load failed on ``path``, in the user's terms (not torch's internals)."""
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        return f"{path} is empty, not a checkpoint"
    if head == b"PK\x03\x04" and not zipfile.is_zipfile(path):  # torch.save writes a zip
        return f"{path} is truncated (an interrupted copy or a full disk?), not a whole checkpoint"
    return f"{path} is not a checkpoint of this project"


def load_checkpoint(path: str, device) -> dict:
    """Load one of this script's checkpoints; raise ValueError (one line) for anything else."""
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception:  # not a torch file, truncated, foreign pickle...
        raise ValueError(unreadable(path)) from None
    if not isinstance(ckpt, dict) or "algo" not in ckpt:
        raise ValueError(f"{path} is not a checkpoint of this project")
    if ckpt["algo"] != ALGO:
        raise ValueError(f"{path} is a {ckpt['algo']} checkpoint, not a {ALGO} one")
    missing = {"agent", "buffer", "args", "obs_dim", "act_dim"} - set(ckpt)
    if missing:
        raise ValueError(f"{path} is not a complete {ALGO} checkpoint (it lacks "
                         f"{', '.join(sorted(missing))})")
    return ckpt


def save_checkpoint(path: str, state: dict) -> None:
    tmp = f"{path}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-write keeps the previous checkpoint


# ---------------------------------------------------------------------------------------------
# the script
# ---------------------------------------------------------------------------------------------
def validate(args: Args) -> None:
    """Refuse settings that make no sense, with one line, before any env or device is built."""
    if args.model_size not in MODEL_SIZES:
        raise ValueError(f"--model-size must be one of {sorted(MODEL_SIZES)}, got {args.model_size}")
    resolve(args)
    for name in ("total_episodes", "eval_episodes", "enc_dim", "mlp_dim", "latent_dim",
                 "num_enc_layers", "simnorm_dim", "batch_size", "horizon", "iterations",
                 "num_samples", "num_elites", "seed_steps", "video_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("lr", "enc_lr_scale", "grad_clip_norm", "tau", "rho", "min_std", "max_std",
                 "temperature"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    for name in ("consistency_coef", "reward_coef", "value_coef", "termination_coef",
                 "entropy_coef"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
    if args.num_q < 2:
        raise ValueError(f"--num-q must be >= 2 (targets use two random heads), got {args.num_q}")
    if args.latent_dim % args.simnorm_dim:
        raise ValueError(f"--latent-dim ({args.latent_dim}) must be a multiple of --simnorm-dim "
                         f"({args.simnorm_dim})")
    if args.num_bins < 2 or not args.vmin < args.vmax:
        raise ValueError(f"need --num-bins >= 2 and --vmin < --vmax, got {args.num_bins}, "
                         f"{args.vmin}, {args.vmax}")
    if not 0 <= args.dropout < 1:
        raise ValueError(f"--dropout must be in [0, 1), got {args.dropout}")
    if not args.log_std_min < args.log_std_max:
        raise ValueError(f"--log-std-min ({args.log_std_min}) must be below --log-std-max")
    if not (0 < args.discount <= 1 and args.tau <= 1 and args.rho <= 1):
        raise ValueError(f"--discount, --tau and --rho must be in (0, 1], got {args.discount}, "
                         f"{args.tau}, {args.rho}")
    if args.min_std > args.max_std:
        raise ValueError(f"--min-std ({args.min_std}) must not exceed --max-std ({args.max_std})")
    if not 0 <= args.num_pi_trajs < args.num_samples:
        raise ValueError(f"--num-pi-trajs must be in [0, --num-samples), got {args.num_pi_trajs}")
    if args.num_elites > args.num_samples:
        raise ValueError(f"--num-elites ({args.num_elites}) must not exceed --num-samples "
                         f"({args.num_samples})")
    if args.buffer_size < args.env.max_episode_steps:
        raise ValueError(f"--buffer-size ({args.buffer_size}) must hold at least one episode "
                         f"({args.env.max_episode_steps} steps)")
    if args.plan_deadline_ms is not None and not (np.isfinite(args.plan_deadline_ms)
                                                  and args.plan_deadline_ms > 0):
        raise ValueError(f"--plan-deadline-ms must be > 0, got {args.plan_deadline_ms}")
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0, got {args.threads}")
    if args.resume and args.eval_checkpoint:
        raise ValueError("--resume and --eval-checkpoint exclude each other")
    if args.cuda and not torch.cuda.is_available():
        raise ValueError("--cuda was given but CUDA is not available")
    if args.bf16 and args.cuda and not torch.cuda.is_bf16_supported():
        raise ValueError("--bf16: this GPU does not support bf16; drop --bf16")
    if args.bf16 and not args.cuda and not cpu_bf16_units():
        raise ValueError("--bf16: this CPU has no bf16 matrix units (no amx_bf16, avx512_bf16 "
                         "or bf16 in /proc/cpuinfo), so bf16 would only be emulated; drop --bf16")
    args.env.validate()


def check_dims(ckpt: dict, args: Args, path: str) -> None:
    if (ckpt["obs_dim"], ckpt["act_dim"]) != (obs_dim_of(args.env), ACT_DIM):
        raise ValueError(f"{path} has observation/action size {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                         f"the env has {obs_dim_of(args.env)}/{ACT_DIM} (check --env.history, "
                         f"--env.num-beams)")


def make_env(args: Args):
    return envs.make(args.env, residual=args.residual, real=args.real, real_car=args.real_car,
                     render_mode="rgb_array" if args.capture_video else None)


def action_map(env):
    """centre and half width of the env's action box: a_env = centre + half * a."""
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    return (high + low) / 2, (high - low) / 2


class PlanStats:
    """Planning latency, iterations and deadline misses of one episode."""

    def __init__(self):
        self.ms, self.iters = [], []

    def __call__(self, agent: TDMPC2, obs, t0: bool, eval_mode: bool) -> np.ndarray:
        start = time.perf_counter()
        if agent.a.mpc:
            action, iters = agent.plan(obs, t0, eval_mode)
        else:
            action, iters = agent.act_prior(obs, eval_mode), 0
        self.ms.append((time.perf_counter() - start) * 1000)
        self.iters.append(iters)
        return action

    def misses(self, deadline_ms: float | None) -> int:
        return 0 if deadline_ms is None else int(np.sum(np.asarray(self.ms) > deadline_ms))

    def log(self, writer, step: int, misses_total: int) -> None:
        if self.ms:
            writer.add_scalar("charts/plan_ms_median", float(np.median(self.ms)), step)
            writer.add_scalar("charts/plan_ms_p99", float(np.percentile(self.ms, 99)), step)
            writer.add_scalar("charts/plan_iterations", float(np.mean(self.iters)), step)
            writer.add_scalar("charts/deadline_misses", misses_total, step)


def evaluate(args: Args, device) -> None:
    ckpt = load_checkpoint(args.eval_checkpoint, device)
    saved = dataclass_from(Args, ckpt["args"])
    if saved.residual != args.residual:
        print(f"note: the checkpoint was trained with residual={saved.residual}; evaluating so",
              flush=True)
        args.residual = saved.residual
    check_dims(ckpt, args, args.eval_checkpoint)
    # the model and planner come from the checkpoint; the deadline and --bf16 follow the command
    # line
    saved.plan_deadline_ms, saved.mpc, saved.bf16 = args.plan_deadline_ms, args.mpc, args.bf16
    agent = TDMPC2(ckpt["obs_dim"], ckpt["act_dim"], saved, device)
    agent.model.load_state_dict(ckpt["agent"]["model"])
    env = make_env(args)
    run_name = f"{ckpt['run_name']}_eval"
    if args.capture_video:
        env = envs.record_video(env, f"runs/{run_name}/videos", args.video_every)
    if args.log_ticks or args.real:  # every tick, beside the run's checkpoint
        envs.log_ticks(env, f"runs/{run_name}", script=ALGO)
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(f"runs/{run_name}")
    writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table())
    centre, half = action_map(env)
    returns, collisions, misses = [], 0, 0
    os.makedirs(f"runs/{run_name}/paths", exist_ok=True)
    try:
        obs, _ = env.reset(seed=args.seed)
        for k in range(1, args.eval_episodes + 1):
            ep_return, ep_len, stats = 0.0, 0, PlanStats()
            while True:
                a = stats(agent, obs, t0=ep_len == 0, eval_mode=True)  # no exploration noise
                obs, reward, terminated, truncated, info = env.step(centre + half * a)
                ep_return += reward
                ep_len += 1
                if terminated or truncated:
                    break
            collisions += int(terminated)
            misses += stats.misses(args.plan_deadline_ms)
            returns.append(ep_return)
            if "episode_path" in info:  # the eval trajectories (Fig. 5)
                np.save(f"runs/{run_name}/paths/episode_{k:04d}.npy", info["episode_path"])
            writer.add_scalar("eval/episodic_return", ep_return, k)
            writer.add_scalar("eval/episodic_length", ep_len, k)
            stats.log(writer, k, misses)
            print(f"eval episode {k}/{args.eval_episodes} return {ep_return:.2f} length {ep_len} "
                  f"collisions {collisions} plan {np.median(stats.ms):.1f} ms", flush=True)
            if k < args.eval_episodes:
                obs, _ = env.reset()
    except KeyboardInterrupt:
        print("interrupted: stopping the car", file=sys.stderr)
    finally:
        env.close()
        writer.close()
    if returns:
        late = f", deadline misses {misses}" if args.plan_deadline_ms is not None else ""
        print(f"eval mean return {np.mean(returns):.2f} over {len(returns)} episodes, "
              f"collisions {collisions}{late}", flush=True)
    print(envs.output_line(f"runs/{run_name}", videos=args.capture_video), flush=True)


class GracefulStop:
    """The first Ctrl-C (or SIGTERM) only sets .requested, checked after every control step and
    every update, so that nothing is left half-done; a second one raises KeyboardInterrupt at
    once."""

    def __init__(self):
        self.requested = False
        signal.signal(signal.SIGINT, self._handler)
        signal.signal(signal.SIGTERM, self._handler)

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        what = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
        print(f"{what}: stopping after this step (again: at once)", file=sys.stderr, flush=True)


def main() -> None:
    args = tyro.cli(Args)
    try:
        validate(args)
        device = torch.device("cuda" if args.cuda else "cpu")
        if args.threads > 0:
            torch.set_num_threads(args.threads)
        if args.eval_checkpoint:
            random.seed(args.seed)
            np.random.seed(args.seed)
            torch.manual_seed(args.seed)
            return evaluate(args, device)
        ckpt = None
        if args.resume:
            ckpt = load_checkpoint(args.resume, device)
            # the run's own settings come from the checkpoint; only these and the devices
            # (--real-car.*) follow the command line
            keep = ("total_episodes", "threads", "cuda", "save_model", "capture_video", "resume",
                    "plan_deadline_ms", "bf16")
            args = envs.real.resume_settings(dataclass_from(Args, ckpt["args"]), args, keep)
            resolve(args)  # a --real run keeps its default deadline
            check_dims(ckpt, args, args.resume)
            if ckpt["episode"] >= args.total_episodes:
                raise ValueError(f"{args.resume} already holds {ckpt['episode']} episodes; raise "
                                 f"--total-episodes to continue")
        # seeding (restored below on --resume)
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        env = make_env(args)
    except (ValueError, envs.RealCarUnavailable) as e:
        sys.exit(f"error: {e}")

    obs_dim = obs_dim_of(args.env)
    assert env.observation_space.shape == (obs_dim,)
    agent = TDMPC2(obs_dim, ACT_DIM, args, device)
    buffer = EpisodeBuffer(args.buffer_size, args.horizon, obs_dim, ACT_DIM)
    global_step, episode, collisions, updates, misses = 0, 0, 0, 0, 0
    run_name = f"{envs.env_id(args.real)}__{args.exp_name}__{args.seed}__{int(time.time())}"
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        buffer.load_state_dict(ckpt["buffer"])
        global_step, episode, collisions = ckpt["global_step"], ckpt["episode"], ckpt["collisions"]
        updates, misses, run_name = ckpt["updates"], ckpt["deadline_misses"], ckpt["run_name"]
        set_rng_state(ckpt["rng"])
        print(f"resuming runs/{run_name} at episode {episode}, step {global_step}: "
              f"{buffer.steps} steps in the replay buffer, {updates} updates", flush=True)
    run_dir = f"runs/{run_name}"
    os.makedirs(f"{run_dir}/paths", exist_ok=True)
    ckpt_path = f"{run_dir}/checkpoint.pt"
    if args.capture_video:
        env = envs.record_video(env, f"{run_dir}/videos", args.video_every)
    if args.log_ticks or args.real:  # every tick, beside the checkpoint (a resume: a new file)
        envs.log_ticks(env, run_dir, script=ALGO)
    from torch.utils.tensorboard import SummaryWriter
    # on --resume, drop events logged after the checkpoint (an episode that was not saved)
    writer = SummaryWriter(run_dir, purge_step=global_step + 1 if ckpt is not None else None)
    if ckpt is None:
        writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table(), global_step)  # each part of a resumed run
    print(f"{run_name}: {sum(p.numel() for p in agent.model.parameters() if p.requires_grad):,} "
          f"learnable parameters, discount {args.discount:.3f}, {args.seed_steps} seed steps, "
          f"planning deadline {f'{args.plan_deadline_ms} ms' if args.plan_deadline_ms else 'none'}",
          f"{', bf16 matrix work' if args.bf16 else ''}", flush=True)

    def checkpoint() -> None:
        if not args.save_model:
            return
        save_checkpoint(ckpt_path, {
            "algo": ALGO, "obs_dim": obs_dim, "act_dim": ACT_DIM, "args": dataclasses.asdict(args),
            "agent": agent.state_dict(), "buffer": buffer.state_dict(), "global_step": global_step,
            "episode": episode, "collisions": collisions, "updates": updates,
            "deadline_misses": misses, "run_name": run_name, "rng": rng_state(),
            "env": env.unwrapped.snapshot()})  # the car where it stands (None: the real car)
        saved_episode[0] = episode

    saved_episode = [episode]  # the episode the checkpoint on disk ends with

    centre, half = action_map(env)
    start, start_step, ep_lengths = time.time(), global_step, []
    # SPS counts episode steps (CleanRL's meaning); driven_SPS adds the reset policy's driving
    reset_driven = 0
    # the ETA: remaining episodes x the mean wall time (drive, update, reset) of the last 20
    ep_seconds, last_print = deque(maxlen=20), start
    cannot_update = updates == 0 and args.seed_steps > args.total_episodes * args.env.max_episode_steps
    if cannot_update:
        print(f"warning: this run cannot update: the first update comes after "
              f"{args.seed_steps} random steps (--seed-steps), and {args.total_episodes} episodes "
              f"of at most {args.env.max_episode_steps} steps hold "
              f"{args.total_episodes * args.env.max_episode_steps}; the smallest run that "
              f"updates: {SMALLEST_RUN}", file=sys.stderr, flush=True)
    stop, hard_stop, device_error = GracefulStop(), False, ""
    try:
        if ckpt is not None and ckpt.get("env") is not None:  # the sim: on exactly where it was
            obs = env.unwrapped.restore(ckpt["env"])
            if env.unwrapped.episode_steps:  # saved at the run's end (or mid-episode, before 0a2e4ce)
                obs, _ = env.reset()
        else:  # a new run, or the real car (or an older checkpoint): the car starts afresh
            obs, _ = env.reset(seed=args.seed)
        while episode < args.total_episodes and not stop.requested:
            # --- drive one episode (no learning while the car moves) ---
            ep_obs, ep_act, ep_rew, ep_term = [obs], [], [], []
            ep_return, stats = 0.0, PlanStats()
            warmup = updates == 0  # uniform random actions until the first update
            while True:
                if warmup:
                    a = np.random.uniform(-1, 1, ACT_DIM).astype(np.float32)
                else:
                    a = stats(agent, obs, t0=len(ep_act) == 0, eval_mode=False)
                obs, reward, terminated, truncated, info = env.step(centre + half * a)
                ep_obs.append(obs)
                ep_act.append(a)
                ep_rew.append(reward)
                ep_term.append(float(terminated))  # a truncation is not a termination
                ep_return += reward
                if terminated or truncated or stop.requested:
                    break
            if not (terminated or truncated):  # Ctrl-C mid-episode: the episode is dropped
                break
            buffer.add(np.stack(ep_obs), np.stack(ep_act), np.asarray(ep_rew), np.asarray(ep_term))
            length = len(ep_act)
            global_step += length
            episode += 1
            collisions += int(terminated)
            ep_lengths.append(length)
            misses += stats.misses(args.plan_deadline_ms)

            # --- learn while paused: update-to-data ratio 1 once the warm-up is collected ---
            # (a Ctrl-C stops the updates; on the real car the ones left are made up after the
            # next episode)
            t_update, metrics = time.time(), []
            if global_step >= args.seed_steps and len(buffer.starts) > 0:
                if updates == 0:
                    print(f"warm-up done ({global_step} random steps): {global_step} updates",
                          flush=True)
                burst = global_step - updates  # progress of a long burst (the warm-up's)
                while updates < global_step and not stop.requested:
                    metrics.append(agent.update(buffer.sample(args.batch_size, device)))
                    updates += 1
                    done = burst - (global_step - updates)
                    if burst >= 100 and done % (burst // 10) == 0 and done < burst:
                        left = (time.time() - t_update) / done * (burst - done)
                        print(f"update {done}/{burst} of the burst, {left / 60:.1f} min left",
                              flush=True)
            update_seconds = time.time() - t_update
            if updates < global_step and stop.requested and not args.real:
                break  # the sim, stopped mid-burst: the last checkpoint stays (see below)

            now = time.time()
            sps = (global_step - start_step) / max(now - start, 1e-9)
            driven_sps = (global_step - start_step + reset_driven) / max(now - start, 1e-9)
            writer.add_scalar("charts/episodic_return", ep_return, global_step)
            writer.add_scalar("charts/episodic_length", length, global_step)
            writer.add_scalar("charts/collisions", collisions, global_step)
            drive = env.unwrapped.episode_stats()  # Sec. IV-D: slow, back and forth
            writer.add_scalar("charts/mean_speed", drive["mean_speed"], global_step)
            writer.add_scalar("charts/slow_share", drive["slow_share"], global_step)
            writer.add_scalar("charts/speed_sign_changes", drive["speed_sign_changes"], global_step)
            writer.add_scalar("charts/episode", episode, global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/driven_SPS", driven_sps, global_step)
            writer.add_scalar("charts/update_seconds", update_seconds, global_step)
            writer.add_scalar("charts/updates", updates, global_step)
            if "interventions" in info:  # the real car: operator takeovers, steps driven by hand
                writer.add_scalar("charts/interventions", info["interventions"], global_step)
                writer.add_scalar("charts/manual_steps", info["manual_steps"], global_step)
            stats.log(writer, global_step, misses)
            if metrics:  # means over this episode's updates (one host sync)
                means = torch.stack([torch.stack(list(m.values())) for m in metrics]).mean(0)
                for k, v in zip(metrics[0], means.tolist()):
                    writer.add_scalar(f"losses/{k}", v, global_step)
            if "episode_path" in info:
                np.save(f"{run_dir}/paths/episode_{episode:04d}.npy", info["episode_path"])
            if len(metrics) <= length or not ep_seconds:  # not the one-off warm-up burst
                ep_seconds.append(now - last_print)
            last_print = now
            left = (args.total_episodes - episode) * np.mean(ep_seconds)
            plan = f" plan {np.median(stats.ms):.0f} ms" if stats.ms else ""
            print(f"episode {episode}/{args.total_episodes} return {ep_return:.2f} "
                  f"length {length} collisions {collisions} SPS {sps:.0f} "
                  f"driven_SPS {driven_sps:.0f} ETA {left / 60:.1f} min{plan}" + (f" (held: {info['held']})" if info.get("held") else ""),
                  flush=True)
            if updates == 0 and len(ep_lengths) == 1 and not cannot_update:  # will it update?
                expect = global_step + (args.total_episodes - episode) * length
                if expect < args.seed_steps:
                    print(f"warning: at {length} steps per episode, the {args.total_episodes} "
                          f"episodes drive about {expect} steps, fewer than the "
                          f"{args.seed_steps} random steps before the first update "
                          f"(--seed-steps): this run will likely end without an update; the "
                          f"smallest run that updates: {SMALLEST_RUN}", file=sys.stderr,
                          flush=True)
            if episode < args.total_episodes and not stop.requested:
                obs, info = env.reset()
                reset_driven += info["reset_steps"]
                writer.add_scalar("charts/reset_steps", info["reset_steps"], global_step)
            checkpoint()
    except KeyboardInterrupt:  # the second Ctrl-C: the last checkpoint is kept as it is
        hard_stop = True
    except envs.RealCarUnavailable as e:  # a lost device mid-run (the car has braked)
        device_error = str(e)
    finally:
        try:
            env.close()  # stops the car
        except envs.RealCarUnavailable as e:
            device_error = device_error or str(e)
        # the real car: everything up to the last finished episode (and its updates); the sim
        # keeps the checkpoint of its last finished episode, so that the resume is exact (the
        # episode or update burst cut short is done again)
        if (stop.requested or device_error) and not hard_stop and args.real:
            checkpoint()
        writer.close()
    if stop.requested or device_error:
        why = f"error: lost the car ({device_error})" if device_error else "interrupted"
        if not args.save_model:
            what = "nothing saved (--no-save-model)"
        elif not os.path.exists(ckpt_path):
            what = "nothing saved yet (no episode had finished)"
        elif args.real:
            what = (f"kept the last {ckpt_path}" if hard_stop else f"saved {ckpt_path}")
            what += f"; continue with --resume {ckpt_path}"
        else:
            what = (f"kept the last {ckpt_path} (the sim resumes exactly from the end of episode "
                    f"{saved_episode[0]}); continue with --resume {ckpt_path}")
        print(f"{why} at episode {episode if args.real else saved_episode[0]}: car stopped, "
              f"{what}", file=sys.stderr)
        sys.exit(1 if device_error else 130)
    print(f"done: {episode} episodes, {global_step} steps, {collisions} collisions, "
          f"{updates} updates, {misses} deadline misses in {(time.time() - start) / 60:.1f} min",
          flush=True)
    print(envs.output_line(run_dir, checkpoint=args.save_model, videos=args.capture_video),
          flush=True)


if __name__ == "__main__":
    main()
