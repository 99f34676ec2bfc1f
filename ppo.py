"""PPO (Schulman et al. 2017) for the reset-free racing car, CleanRL style, in one file.

    python ppo.py                      # PPO, the policy outputs the full command (w_b = 0)
    python ppo.py --residual           # PPO (Residual): corrections on top of MPPI (w_b = 1)
    python ppo.py --total-episodes 30 --num-steps 256   # the smallest run that updates

An update needs --num-steps (2048) steps of whole episodes; early episodes end in the wall after
20-40 steps, so the default rollout takes about 50-100 episodes to fill.

The paper's on-policy learner. Differences from CleanRL's ppo_continuous_action.py:
- Episodes are never cut: a rollout collects WHOLE episodes until it holds at least
  --num-steps transitions, then the learner updates while the car is paused (the paper's
  schedule). A truncated episode (500 steps) bootstraps from V(final next obs), taken before the
  reset; a terminated one (collision) does not.
- The policy acts in a normalised box [-1, 1]^2 that is mapped affinely onto the env's action
  space: a_env = centre + half * a. Without --residual that is the full command
  [-1, 3] m/s x [-0.4189, 0.4189] rad (an untrained policy, mean 0, asks for 1 m/s straight);
  with --residual it is the residual box [-2, 2] x [-0.4189, 0.4189] (mean 0 = the base action,
  Eq. 3). Actions are sampled from the Gaussian unclipped; the env clips what it applies.
- Budget in episodes (--total-episodes); learning-rate annealing follows the episode fraction.
- Observation / reward normaliser statistics live in the checkpoint and are restored by
  --resume and --eval-checkpoint (evaluation uses the saved observation normaliser, frozen).
- --num-envs N steps N simulated cars (separate env instances) in a Python loop; --real allows 1.
  The checkpoint holds the cars' episodes under way, so a resumed run drives them on exactly.
"""
from __future__ import annotations

import dataclasses
import os
import random
import signal
import sys
import time
import zipfile
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.distributions.normal import Normal

import envs

ALGO = "ppo"
SMALLEST_RUN = "python ppo.py --total-episodes 30 --num-steps 256"  # 4 updates at seed 1


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (car i of --num-envs gets seed + i)"""
    torch_deterministic: bool = True
    """sets torch.backends.cudnn.deterministic"""
    cuda: bool = False
    """use CUDA (an error if it is not available)"""
    total_episodes: int = 200
    """episodes to run (the paper's budget); with --resume, the run's new total. The smallest run
    that updates: --total-episodes 30 --num-steps 256"""
    residual: bool = False
    """residual learning (w_b = 1, Eq. 3): the learner's action is a correction added to the MPPI
    base action"""
    real: bool = False
    """drive the physical car instead of the simulator"""
    log_ticks: bool = False
    """record every control tick to runs/{run_name}/ticks-NNN.mcap (MCAP, ROS 2 types; a resume
    starts a new file); always on with --real"""
    capture_video: bool = False
    """record every --video-every-th episode of the first simulated car (runs/{run_name}/videos)"""
    video_every: int = 25
    """with --capture-video: record episodes 1, 1 + N, 1 + 2N, ..."""
    save_model: bool = True
    """write runs/{run_name}/checkpoint.pt after every episode (needed for --resume)"""
    resume: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """continue the run of this checkpoint (same run folder, counters, rollout, normalisers);
    its settings, except the budget, the machine and the devices (--real-car.*), which follow
    the command line (a note names any other flag given)"""
    eval_checkpoint: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """evaluate this checkpoint's policy deterministically (no exploration noise, no learning) and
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
    num_envs: int = 1
    """simulated cars stepped side by side (the paper's setting: 1; --real allows only 1)"""
    num_steps: int = 2048
    """a rollout collects whole episodes until it holds at least this many transitions"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0 over the episode budget (CleanRL's default)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    minibatch_size: int = 64
    """transitions per minibatch (the PPO paper's 64; the rollout is split into
    rollout // minibatch_size minibatches)"""
    update_epochs: int = 10
    """epochs over the rollout per update"""
    norm_adv: bool = True
    """normalise the advantages per minibatch"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clip the value loss as CleanRL does (value moves at most clip_coef from the old value)"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip"""
    target_kl: Annotated[float | None, tyro.conf.arg(metavar="FLOAT")] = None
    """stop an update's epochs early once the approximate KL exceeds this (None: never)"""
    norm_obs: bool = True
    """normalise observations by a running mean / variance (clipped to +-10)"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (clipped to +-10)"""
    hidden_dim: int = 64
    """width of the two tanh hidden layers of actor and critic"""


def obs_dim_of(cfg: envs.EnvConfig) -> int:
    """The env's observation size (Eq. 1): L steps x (5 readings + beams + base action (2))."""
    return cfg.history * (5 + cfg.num_beams + 2)


ACT_DIM = 2  # [speed, steering]


class RunningMeanStd:
    """Running mean / variance (parallel algorithm), as gymnasium's normalisation wrappers."""

    def __init__(self, shape=()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape((-1,) + self.mean.shape)
        b_mean, b_var, b_count = x.mean(0), x.var(0), x.shape[0]
        delta, total = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.mean, self.var, self.count = self.mean + delta * b_count / total, m2 / total, total

    def state_dict(self) -> dict:
        return {"mean": torch.as_tensor(self.mean), "var": torch.as_tensor(self.var),
                "count": float(self.count)}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var = d["mean"].numpy().astype(np.float64), d["var"].numpy().astype(np.float64)
        self.count = float(d["count"])


class ObsNormalizer:
    """(obs - mean) / sqrt(var + eps), clipped; the identity when disabled."""

    def __init__(self, dim: int, enabled: bool, clip: float = 10.0, eps: float = 1e-8):
        self.rms, self.enabled, self.clip, self.eps = RunningMeanStd((dim,)), enabled, clip, eps

    def __call__(self, obs: np.ndarray, update: bool) -> np.ndarray:
        if not self.enabled:
            return np.asarray(obs, np.float32)
        if update:
            self.rms.update(obs)
        z = (obs - self.rms.mean) / np.sqrt(self.rms.var + self.eps)
        return np.clip(z, -self.clip, self.clip).astype(np.float32)


class RewardScaler:
    """Divides rewards by the running std of each car's discounted return (gymnasium's
    NormalizeReward); the discounted return restarts with every episode."""

    def __init__(self, num_envs: int, gamma: float, enabled: bool, clip: float = 10.0,
                 eps: float = 1e-8):
        self.rms, self.enabled, self.gamma, self.clip, self.eps = RunningMeanStd(), enabled, gamma, clip, eps
        self.ret = np.zeros(num_envs)

    def __call__(self, i: int, reward: float, done: bool) -> float:
        if not self.enabled:
            return reward
        self.ret[i] = self.ret[i] * self.gamma + reward
        self.rms.update(self.ret[i : i + 1])
        if done:
            self.ret[i] = 0.0
        return float(np.clip(reward / np.sqrt(self.rms.var + self.eps), -self.clip, self.clip))


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """64-64 tanh critic and Gaussian actor with a state-independent log std, acting in the
    normalised box [-1, 1]^act_dim (see the module docstring for the mapping to the env)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        action_std = torch.exp(self.actor_logstd.expand_as(action_mean))
        probs = Normal(action_mean, action_std)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


# ---------------------------------------------------------------------------------------------
# checkpoints (weights_only-safe: tensors, numbers, strings, lists, dicts)
# ---------------------------------------------------------------------------------------------
def rng_state() -> dict:
    np_state = np.random.get_state(legacy=False)
    return {"random": random.getstate(), "torch": torch.get_rng_state(),
            "numpy": {"key": torch.as_tensor(np_state["state"]["key"].astype(np.int64)),
                      "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                      "gauss": float(np_state["gauss"])}}


def set_rng_state(s: dict) -> None:
    random.setstate((s["random"][0], tuple(s["random"][1]), s["random"][2]))
    torch.set_rng_state(s["torch"].cpu())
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
    missing = {"agent", "optimizer", "obs_rms", "return_rms", "args", "obs_dim", "act_dim"} - set(ckpt)
    if missing:
        raise ValueError(f"{path} is not a complete {ALGO} checkpoint (it lacks "
                         f"{', '.join(sorted(missing))})")
    return ckpt


def save_checkpoint(path: str, state: dict) -> None:
    tmp = f"{path}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-write keeps the previous checkpoint


def buffer_to_torch(rollout: list[dict]) -> list[dict]:
    return [{k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in ep.items()}
            for ep in rollout]


def buffer_from_torch(rollout: list[dict]) -> list[dict]:
    return [{k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in ep.items()}
            for ep in rollout]


PARTIAL_KEYS = ("obs", "actions", "logprobs", "values", "rewards")


def partial_to_torch(obs: np.ndarray, ep: dict | None) -> dict | None:
    """A car's episode under way (None: none, its last one just ended), as tensors for the
    checkpoint: the observation it acts on next and the steps so far (rewards in float64, as
    collected)."""
    if ep is None:
        return None
    out = {"next_obs": torch.as_tensor(obs), "return": float(ep["return"])}
    for k in PARTIAL_KEYS:
        out[k] = torch.as_tensor(np.asarray(ep[k], np.float64 if k == "rewards" else np.float32))
    return out


def partial_from_torch(d: dict) -> tuple[np.ndarray, dict]:
    ep = {k: list(d[k].numpy()) for k in PARTIAL_KEYS}
    ep["rewards"] = [float(r) for r in ep["rewards"]]
    ep["return"] = float(d["return"])
    return d["next_obs"].numpy(), ep


# ---------------------------------------------------------------------------------------------
# the update
# ---------------------------------------------------------------------------------------------
def gae(rollout: list[dict], gamma: float, lam: float):
    """Advantages and returns of whole episodes. The step after an episode's last one is
    V(final obs) for a truncation and 0 for a collision (ep["bootstrap"])."""
    advs, rets = [], []
    for ep in rollout:
        r, v = ep["rewards"].astype(np.float64), ep["values"].astype(np.float64)
        next_v = np.append(v[1:], ep["bootstrap"])
        delta = r + gamma * next_v - v
        adv, last = np.zeros_like(r), 0.0
        for t in reversed(range(len(r))):
            last = delta[t] + gamma * lam * last
            adv[t] = last
        advs.append(adv)
        rets.append(adv + v)
    return np.concatenate(advs), np.concatenate(rets)


def clipped_surrogate(ratio, adv, clip_coef):
    """The PPO-clip loss -E[min(r A, clip(r, 1 - eps, 1 + eps) A)], r = pi / pi_old: the ratio
    gets no gradient once it has moved beyond 1 +- eps in the direction A favours."""
    return torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()


def value_loss(newvalue, old_values, returns, clip_coef, clip):
    """0.5 E[(V - R)^2]; with ``clip`` (CleanRL's) the larger of that and the error of V kept
    within old V +- eps, so that one update cannot move the value far from the old one."""
    if not clip:
        return 0.5 * ((newvalue - returns) ** 2).mean()
    v_clipped = old_values + torch.clamp(newvalue - old_values, -clip_coef, clip_coef)
    return 0.5 * torch.max((newvalue - returns) ** 2, (v_clipped - returns) ** 2).mean()


def episode_bootstrap(agent, final_obs, terminated: bool, device) -> float:
    """The value after an episode's last step: 0 after a collision (the MDP ended there),
    V(final obs) after a truncation (the car drives on; only the time limit cut it)."""
    if terminated:
        return 0.0
    with torch.no_grad():
        return agent.get_value(torch.as_tensor(final_obs, device=device)[None]).item()


def ppo_update(agent, optimizer, rollout, args, device) -> dict:
    b_obs = torch.as_tensor(np.concatenate([ep["obs"] for ep in rollout]), device=device)
    b_actions = torch.as_tensor(np.concatenate([ep["actions"] for ep in rollout]), device=device)
    b_logprobs = torch.as_tensor(np.concatenate([ep["logprobs"] for ep in rollout]), device=device)
    b_values = torch.as_tensor(np.concatenate([ep["values"] for ep in rollout]), device=device)
    adv, ret = gae(rollout, args.gamma, args.gae_lambda)
    b_advantages = torch.as_tensor(adv, dtype=torch.float32, device=device)
    b_returns = torch.as_tensor(ret, dtype=torch.float32, device=device)
    batch = b_obs.shape[0]
    num_mb = max(1, batch // args.minibatch_size)
    clipfracs, approx_kl, old_approx_kl = [], torch.zeros(()), torch.zeros(())
    pg_loss = v_loss = entropy_loss = torch.zeros(())
    for epoch in range(args.update_epochs):
        for mb_inds in np.array_split(np.random.permutation(batch), num_mb):
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
            logratio = newlogprob - b_logprobs[mb_inds]
            ratio = logratio.exp()
            with torch.no_grad():
                old_approx_kl = (-logratio).mean()
                approx_kl = ((ratio - 1) - logratio).mean()
                clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
            mb_adv = b_advantages[mb_inds]
            if args.norm_adv and len(mb_inds) > 1:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            pg_loss = clipped_surrogate(ratio, mb_adv, args.clip_coef)
            v_loss = value_loss(newvalue.view(-1), b_values[mb_inds], b_returns[mb_inds],
                                args.clip_coef, args.clip_vloss)
            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kl > args.target_kl:
            break
    y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
    var_y = np.var(y_true)
    explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
    return {"value_loss": v_loss.item(), "policy_loss": pg_loss.item(), "entropy": entropy_loss.item(),
            "old_approx_kl": old_approx_kl.item(), "approx_kl": approx_kl.item(),
            "clipfrac": float(np.mean(clipfracs)), "explained_variance": float(explained_var),
            "batch_size": batch, "std": float(agent.actor_logstd.exp().mean().item())}


# ---------------------------------------------------------------------------------------------
# the script
# ---------------------------------------------------------------------------------------------
def validate(args: Args) -> None:
    """Refuse settings that make no sense, with one line, before any env or device is built."""
    for name in ("total_episodes", "eval_episodes", "num_envs", "num_steps", "minibatch_size",
                 "update_epochs", "hidden_dim", "video_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    for name in ("gamma", "gae_lambda"):
        v = getattr(args, name)
        if not (0.0 <= v <= 1.0):
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {v}")
    for name in ("ent_coef", "vf_coef"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
    if args.target_kl is not None and not args.target_kl > 0:
        raise ValueError(f"--target-kl must be > 0, got {args.target_kl}")
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0, got {args.threads}")
    if args.real and args.num_envs != 1:
        raise ValueError(f"--real drives the one physical car: --num-envs must be 1, got {args.num_envs}")
    if args.resume and args.eval_checkpoint:
        raise ValueError("--resume and --eval-checkpoint exclude each other")
    if args.cuda and not torch.cuda.is_available():
        raise ValueError("--cuda was given but CUDA is not available")
    args.env.validate()


def check_dims(ckpt: dict, args: Args, path: str) -> None:
    if (ckpt["obs_dim"], ckpt["act_dim"]) != (obs_dim_of(args.env), ACT_DIM):
        raise ValueError(f"{path} has observation/action size {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                         f"the env has {obs_dim_of(args.env)}/{ACT_DIM} (check --env.history, "
                         f"--env.num-beams)")


def make_envs(args: Args) -> list:
    out = []
    for i in range(args.num_envs):
        video = args.capture_video and i == 0
        env = envs.make(args.env, residual=args.residual, real=args.real, real_car=args.real_car,
                        render_mode="rgb_array" if video else None)
        out.append(env)
    return out


def action_map(env):
    """centre and half width of the env's action box: a_env = centre + half * a."""
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    return (high + low) / 2, (high - low) / 2


def evaluate(args: Args, device) -> None:
    ckpt = load_checkpoint(args.eval_checkpoint, device)
    saved = dataclass_from(Args, ckpt["args"])
    if saved.residual != args.residual:
        print(f"note: the checkpoint was trained with residual={saved.residual}; evaluating so",
              flush=True)
        args.residual = saved.residual
    check_dims(ckpt, args, args.eval_checkpoint)
    agent = Agent(ckpt["obs_dim"], ckpt["act_dim"], saved.hidden_dim).to(device)
    agent.load_state_dict(ckpt["agent"])
    normalize = ObsNormalizer(ckpt["obs_dim"], saved.norm_obs)
    normalize.rms.load_state_dict(ckpt["obs_rms"])  # frozen: update=False below
    args.num_envs = 1
    env = make_envs(args)[0]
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
    returns, collisions = [], 0
    os.makedirs(f"runs/{run_name}/paths", exist_ok=True)
    try:
        obs, _ = env.reset(seed=args.seed)
        for k in range(1, args.eval_episodes + 1):
            ep_return, ep_len = 0.0, 0
            while True:
                with torch.no_grad():
                    x = torch.as_tensor(normalize(obs, update=False), device=device)[None]
                    a = agent.actor_mean(x)[0].cpu().numpy()  # deterministic: the mean
                obs, reward, terminated, truncated, info = env.step(centre + half * a)
                ep_return += reward
                ep_len += 1
                if terminated or truncated:
                    break
            collisions += int(terminated)
            returns.append(ep_return)
            if "episode_path" in info:  # the eval trajectories (Fig. 5)
                np.save(f"runs/{run_name}/paths/episode_{k:04d}.npy", info["episode_path"])
            writer.add_scalar("eval/episodic_return", ep_return, k)
            writer.add_scalar("eval/episodic_length", ep_len, k)
            print(f"eval episode {k}/{args.eval_episodes} return {ep_return:.2f} length {ep_len} "
                  f"collisions {collisions}", flush=True)
            if k < args.eval_episodes:
                obs, _ = env.reset()
    except KeyboardInterrupt:
        print("interrupted: stopping the car", file=sys.stderr)
    finally:
        env.close()
        writer.close()
    if returns:
        print(f"eval mean return {np.mean(returns):.2f} over {len(returns)} episodes, "
              f"collisions {collisions}", flush=True)
    print(envs.output_line(f"runs/{run_name}", videos=args.capture_video), flush=True)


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
            keep = ("total_episodes", "threads", "cuda", "save_model", "capture_video", "resume")
            args = envs.real.resume_settings(dataclass_from(Args, ckpt["args"]), args, keep)
            check_dims(ckpt, args, args.resume)
            if ckpt["episode"] >= args.total_episodes:
                raise ValueError(f"{args.resume} already holds {ckpt['episode']} episodes; raise "
                                 f"--total-episodes to continue")
        # seeding (restored below on --resume)
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        cars = make_envs(args)
    except (ValueError, envs.RealCarUnavailable) as e:
        sys.exit(f"error: {e}")

    obs_dim = obs_dim_of(args.env)
    assert cars[0].observation_space.shape == (obs_dim,)
    agent = Agent(obs_dim, ACT_DIM, args.hidden_dim).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    normalize = ObsNormalizer(obs_dim, args.norm_obs)
    scale_reward = RewardScaler(args.num_envs, args.gamma, args.norm_reward)
    rollout: list[dict] = []  # whole episodes collected since the last update
    global_step, episode, collisions, updates = 0, 0, 0, 0
    run_name = f"{envs.env_id(args.real)}__{args.exp_name}__{args.seed}__{int(time.time())}"
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        normalize.rms.load_state_dict(ckpt["obs_rms"])
        scale_reward.rms.load_state_dict(ckpt["return_rms"])
        rollout = buffer_from_torch(ckpt["rollout"])
        global_step, episode = ckpt["global_step"], ckpt["episode"]
        collisions, updates, run_name = ckpt["collisions"], ckpt["updates"], ckpt["run_name"]
        set_rng_state(ckpt["rng"])
        print(f"resuming runs/{run_name} at episode {episode}, step {global_step}: "
              f"{sum(len(ep['rewards']) for ep in rollout)} rollout steps kept, {updates} updates",
              flush=True)
    run_dir = f"runs/{run_name}"
    os.makedirs(f"{run_dir}/paths", exist_ok=True)
    ckpt_path = f"{run_dir}/checkpoint.pt"
    if args.capture_video:
        cars[0] = envs.record_video(cars[0], f"{run_dir}/videos", args.video_every)
    if args.log_ticks or args.real:  # every tick, beside the checkpoint; one file per env
        for i, car in enumerate(cars):
            envs.log_ticks(car, run_dir, name="ticks" if len(cars) == 1 else f"ticks-env{i}",
                           script=ALGO)
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(run_dir)
    if ckpt is None:
        writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table(), global_step)  # each part of a resumed run

    def checkpoint() -> None:
        if not args.save_model:
            return
        save_checkpoint(ckpt_path, {
            "algo": ALGO, "obs_dim": obs_dim, "act_dim": ACT_DIM, "args": dataclasses.asdict(args),
            "agent": agent.state_dict(), "optimizer": optimizer.state_dict(),
            "obs_rms": normalize.rms.state_dict(), "return_rms": scale_reward.rms.state_dict(),
            "rollout": buffer_to_torch(rollout), "global_step": global_step, "episode": episode,
            "collisions": collisions, "updates": updates, "run_name": run_name, "rng": rng_state(),
            # the cars where they stand (None: the real car), which wait for the update, and
            # the episodes under way (with several cars: the others' when one car's ended)
            "env": [env.unwrapped.snapshot() for env in cars], "running": list(running),
            "partial": [partial_to_torch(obs[i], ep[i]) if running[i] else None
                        for i in range(args.num_envs)],
            "reward_ret": scale_reward.ret.tolist()})
        saved_episode[0] = episode

    saved_episode = [episode]  # the episode count of the checkpoint on disk

    maps = [action_map(env) for env in cars]
    obs = [None] * args.num_envs
    running = [True] * args.num_envs  # False: episode over, paused until the update

    def new_episode(i: int, first_obs, update: bool = True) -> None:
        obs[i] = normalize(first_obs, update=update)
        ep[i] = {"obs": [], "actions": [], "logprobs": [], "values": [], "rewards": [],
                 "return": 0.0}

    ep: list = [None] * args.num_envs
    start, start_step, ep_lengths = time.time(), global_step, []
    # SPS counts episode steps (CleanRL's meaning); driven_SPS adds the reset policy's driving
    reset_driven = 0
    # the ETA's window: from the end of the update before the last one (one whole rollout and
    # its update), so that it follows the real rate of episodes and updates
    eta_from, last_update_end = (start, episode), None
    cannot_update = updates == 0 and args.num_steps > args.total_episodes * args.env.max_episode_steps
    if cannot_update:
        print(f"warning: this run cannot update: an update needs {args.num_steps} steps of whole "
              f"episodes (--num-steps), and {args.total_episodes} episodes of at most "
              f"{args.env.max_episode_steps} steps hold {args.total_episodes * args.env.max_episode_steps}; "
              f"the smallest run that updates: {SMALLEST_RUN}", file=sys.stderr, flush=True)
    in_update, interrupted, lost = False, False, ""
    stop = {"requested": False}
    if not args.real:
        # the sim: the first Ctrl-C or SIGTERM stops at the next control step or after the
        # update, and the checkpoint of the last finished episode stays, so that the resume
        # is exact (the episodes cut short are driven again); a second one stops at once
        def on_signal(signum, frame):
            stop["requested"] = True
            signal.signal(signum, signal.default_int_handler)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    else:  # the real car stops at once (its driver's own SIGTERM handler, if it set one)
        if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
            signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM: like Ctrl-C
        if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # started in the background by
            signal.signal(signal.SIGINT, signal.default_int_handler)  # a script: -INT saves
    try:
        saved = ckpt.get("env") if ckpt is not None else None
        partial = (ckpt or {}).get("partial")  # None: a new run, or an older checkpoint
        full = sum(len(r["rewards"]) for r in rollout) >= args.num_steps
        if partial is not None:
            scale_reward.ret[:] = ckpt["reward_ret"]  # the discounted returns under way
        for i, env in enumerate(cars):
            if saved is not None and saved[i] is not None:  # the sim: on exactly where it was
                if partial is not None and partial[i] is not None:
                    # its episode under way (or at its start) as saved: on step for step
                    env.unwrapped.restore(saved[i], continue_episode=True)
                    obs[i], ep[i] = partial_from_torch(partial[i])
                    continue
                first = env.unwrapped.restore(saved[i])
                if full or not ckpt["running"][i]:  # update first; the reset-free reset after it
                    running[i] = False
                    continue
                if partial is None and not env.unwrapped.episode_steps:  # an older checkpoint
                    new_episode(i, first, update=False)  # (the normaliser has seen this obs)
                    continue
                # its episode over (the run's end), or cut short (an older checkpoint):
                # a reset-free reset
                first, _ = env.reset()
            else:  # a new run, or the real car (or an older checkpoint): the car starts afresh
                first, _ = env.reset(seed=args.seed + i)
            new_episode(i, first)
        if full and partial is None:  # an older checkpoint: update first
            running = [False] * args.num_envs
        while episode < args.total_episodes and not stop["requested"]:
            active = [i for i in range(args.num_envs) if running[i]]
            if not active:
                # every car holds a finished episode: update while paused, then reset-free resets
                in_update = True
                t0 = time.time()
                if args.anneal_lr:
                    optimizer.param_groups[0]["lr"] = args.learning_rate * (1.0 - episode / args.total_episodes)
                stats = ppo_update(agent, optimizer, rollout, args, device)
                updates += 1
                rollout = []
                in_update = False
                update_seconds = time.time() - t0
                if last_update_end is not None:
                    eta_from = last_update_end
                last_update_end = (time.time(), episode)
                writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
                writer.add_scalar("charts/update_seconds", update_seconds, global_step)
                writer.add_scalar("charts/updates", updates, global_step)
                for k, v in stats.items():
                    writer.add_scalar(f"losses/{k}", v, global_step)
                for i, env in enumerate(cars):
                    first, info = env.reset()
                    reset_driven += info["reset_steps"]
                    writer.add_scalar("charts/reset_steps", info["reset_steps"], global_step)
                    new_episode(i, first)
                    running[i] = True
                checkpoint()
                continue
            # one control step of every running car, one batched policy call
            x = torch.as_tensor(np.stack([obs[i] for i in active]), device=device)
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(x)
            action, logprob, value = action.cpu().numpy(), logprob.cpu().numpy(), value.cpu().numpy()
            ended = False
            for j, i in enumerate(active):
                centre, half = maps[i]
                next_raw, reward, terminated, truncated, info = cars[i].step(centre + half * action[j])
                global_step += 1
                e = ep[i]
                e["obs"].append(obs[i])
                e["actions"].append(action[j])
                e["logprobs"].append(logprob[j])
                e["values"].append(value[j, 0])
                e["rewards"].append(scale_reward(i, reward, terminated or truncated))
                e["return"] += reward
                next_obs = normalize(next_raw, update=True)
                if not (terminated or truncated):
                    obs[i] = next_obs
                    continue
                # the episode is over: a truncation bootstraps from V(final obs), a collision not
                bootstrap = episode_bootstrap(agent, next_obs, terminated, device)
                length = len(e["rewards"])
                rollout.append({"obs": np.stack(e["obs"]), "actions": np.stack(e["actions"]),
                                "logprobs": np.asarray(e["logprobs"], np.float32),
                                "values": np.asarray(e["values"], np.float32),
                                "rewards": np.asarray(e["rewards"], np.float32),
                                "bootstrap": float(bootstrap), "terminated": bool(terminated)})
                episode += 1
                collisions += int(terminated)
                ep_lengths.append(length)
                now = time.time()
                sps = (global_step - start_step) / max(now - start, 1e-9)
                driven_sps = (global_step - start_step + reset_driven) / max(now - start, 1e-9)
                writer.add_scalar("charts/episodic_return", e["return"], global_step)
                writer.add_scalar("charts/episodic_length", length, global_step)
                writer.add_scalar("charts/collisions", collisions, global_step)
                drive = cars[i].unwrapped.episode_stats()  # Sec. IV-D: slow, back and forth
                writer.add_scalar("charts/mean_speed", drive["mean_speed"], global_step)
                writer.add_scalar("charts/slow_share", drive["slow_share"], global_step)
                writer.add_scalar("charts/speed_sign_changes", drive["speed_sign_changes"], global_step)
                writer.add_scalar("charts/episode", episode, global_step)
                writer.add_scalar("charts/SPS", sps, global_step)
                writer.add_scalar("charts/driven_SPS", driven_sps, global_step)
                if "interventions" in info:  # the real car: operator takeovers, steps driven by hand
                    writer.add_scalar("charts/interventions", info["interventions"], global_step)
                    writer.add_scalar("charts/manual_steps", info["manual_steps"], global_step)
                if "episode_path" in info:
                    np.save(f"{run_dir}/paths/episode_{episode:04d}.npy", info["episode_path"])
                left = ((args.total_episodes - episode) * (now - eta_from[0])
                        / max(episode - eta_from[1], 1))
                print(f"episode {episode}/{args.total_episodes} return {e['return']:.2f} "
                      f"length {length} collisions {collisions} SPS {sps:.0f} "
                      f"driven_SPS {driven_sps:.0f} ETA {left / 60:.1f} min" + (f" (held: {info['held']})" if info.get("held") else ""),
                      flush=True)
                if updates == 0 and len(ep_lengths) == 1 and not cannot_update:  # will it update?
                    kept = sum(len(r["rewards"]) for r in rollout)
                    expect = kept + (args.total_episodes - episode) * length
                    if expect < args.num_steps:
                        print(f"warning: at {length} steps per episode, the {args.total_episodes} "
                              f"episodes collect about {expect} of the {args.num_steps} steps an "
                              f"update needs (--num-steps): this run will likely end without an "
                              f"update; the smallest run that updates: {SMALLEST_RUN}",
                              file=sys.stderr, flush=True)
                ep[i] = None
                ended = True
                if episode >= args.total_episodes:
                    break
                if sum(len(r["rewards"]) for r in rollout) >= args.num_steps:
                    running[i] = False  # pause until the others finish and the update is done
                else:
                    writer.add_scalar("charts/update_seconds", 0.0, global_step)
                    first, info = cars[i].reset()
                    reset_driven += info["reset_steps"]
                    writer.add_scalar("charts/reset_steps", info["reset_steps"], global_step)
                    new_episode(i, first)
            if ended:  # after every car's step, so that the others' episodes under way resume
                checkpoint()  # exactly from it
        interrupted = stop["requested"] and episode < args.total_episodes
    except KeyboardInterrupt:
        interrupted = True
    except envs.RealCarUnavailable as e:  # a lost device (the car has braked)
        lost = f"lost the car ({e})"
    finally:
        for env in cars:
            try:
                env.close()  # stops the car
            except envs.RealCarUnavailable as e:
                lost = lost or f"lost the car ({e})"
        # the real car: unfinished episodes are dropped, the rollout keeps whole ones; the sim
        # (and an update cut short) keeps the checkpoint of the last finished episode, so that
        # the resume is exact (what was cut short is done again)
        if (interrupted or lost) and not in_update and args.real:
            checkpoint()
        writer.close()
    if interrupted or lost:
        kept = in_update or not args.real
        where = (f"checkpoint {ckpt_path} kept from the last finished episode" if kept
                 else f"saved {ckpt_path}") if args.save_model else "nothing saved (--no-save-model)"
        if args.save_model and os.path.exists(ckpt_path):
            where += f"; continue with --resume {ckpt_path}"
        elif args.save_model:
            where = "nothing saved yet (no episode had finished)"
        at = saved_episode[0] if kept and args.save_model else episode
        print(f"{'error: ' + lost if lost else 'interrupted'} at episode {at}: car stopped, "
              f"{where}", file=sys.stderr)
        sys.exit(1 if lost else 130)
    print(f"done: {episode} episodes, {global_step} steps, {collisions} collisions, "
          f"{updates} updates in {(time.time() - start) / 60:.1f} min", flush=True)
    print(envs.output_line(run_dir, checkpoint=args.save_model, videos=args.capture_video),
          flush=True)


if __name__ == "__main__":
    main()
