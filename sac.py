"""SAC (Haarnoja et al. 2018, with automatic temperature) on the reset-free racing car.

    python sac.py                      # SAC, the learner outputs the full command (w_b = 0)
    python sac.py --residual           # SAC (Residual): corrections on top of MPPI (w_b = 1)
    python sac.py --real --residual    # the physical car
    python sac.py --resume runs/<run>/checkpoint.pt
    python sac.py --eval-checkpoint runs/<run>/checkpoint.pt
    python sac.py --total-episodes 10  # the smallest run that updates (2-5 random episodes first)

The paper's schedule (Sec. IV): the car drives a whole episode with the current policy and no
learning; then, while it is paused, the learner does as many gradient updates as the episode had
steps (update-to-data ratio 1), once a random warm-up has filled the buffer. After a collision the
env's MPPI reset policy drives the car out (reset-free), then the next episode starts.

Top to bottom: Args, networks, replay buffer, checkpoints, update rules, setup, the loop,
evaluation.
"""
from __future__ import annotations

import dataclasses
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
from torch.utils.tensorboard import SummaryWriter

import envs

ALGO = "sac"
SMALLEST_RUN = "python sac.py --total-episodes 10"  # updates from episode 3 (6 with --residual)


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
    that updates: --total-episodes 10 (the random warm-up: 2 episodes, 5 with --residual)"""
    residual: bool = False
    """residual learning (w_b = 1, Eq. 3): the learner's action is a correction added to the MPPI
    base action"""
    real: bool = False
    """drive the physical car instead of the simulator"""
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
    """continue the run of this checkpoint (same run folder, counters, buffer); the run's
    settings come from the checkpoint, only --total-episodes, --threads, --cuda,
    --capture-video, --save-model/--no-save-model and the devices (--real-car.*) are taken
    from the command line (a note names any other flag given)"""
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

    # Algorithm specific arguments (the SAC paper's defaults)
    buffer_size: int = 1_000_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """the batch size of sample from the replay memory"""
    learning_starts: int = 500
    """env steps of uniform random actions before the first update: on the 3 m arena random
    driving reaches the wall after a median of 180 steps (90 with --residual), so 500 steps are
    the first 2 episodes (5 with --residual; seed 1) and two batches of data (TD-MPC2's 2500
    seed steps would be the first 14 / 21)"""
    policy_lr: float = 3e-4
    """the learning rate of the policy network optimizer"""
    q_lr: float = 3e-4
    """the learning rate of the Q network optimizer"""
    alpha_lr: float = 3e-4
    """the learning rate of the temperature optimizer"""
    policy_frequency: int = 1
    """the frequency of training the policy (delayed, as in CleanRL's TD3-style option)"""
    target_network_frequency: int = 1
    """the frequency of updates of the target networks"""
    alpha: float = 0.2
    """entropy regularization coefficient (fixed; used only with --no-autotune)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficient, target entropy -|A|"""
    alpha_init: float = 1.0
    """the temperature --autotune starts from (1.0: log alpha = 0, as in the SAC authors' code)"""
    hidden_dim: int = 256
    """width of the two hidden layers of the actor and the critics"""


# ------------------------------------------------------------------------------------ networks
class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + act_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc3 = nn.Linear(hidden, 1)

    def forward(self, x, a):
        x = torch.cat([x, a], 1)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return self.fc3(x)


LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    """tanh-Gaussian policy; tanh's [-1, 1] is scaled to the env's action box [low, high]:
    without --residual the full command [-1, 3] m/s x [-0.4189, 0.4189] rad; with --residual the
    residual box, +-half the command range (+-2 m/s, +-0.4189 rad, at --env.residual-scale 1),
    so that base + residual can reach every command (Eq. 3 clips the sum to the bounds)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, low, high):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc_mean = nn.Linear(hidden, act_dim)
        self.fc_logstd = nn.Linear(hidden, act_dim)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # in [-5, 2]
        return mean, log_std

    def get_action(self, x):
        """Sampled action, its log-probability, and the deterministic (mean) action."""
        mean, log_std = self(x)
        eps = torch.randn_like(mean)
        x_t = mean + log_std.exp() * eps  # reparameterisation trick
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        # Gaussian log-density, minus log|d action / d x_t| with the stable
        # log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x))
        log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)
        log_prob = log_prob - 2 * (np.log(2) - x_t - F.softplus(-2 * x_t)) - torch.log(self.action_scale)
        mean_action = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob.sum(1, keepdim=True), mean_action


# ------------------------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """Preallocated torch tensors, a ring of ``capacity`` transitions, uniform batched sampling.
    Stores ``terminated`` (a collision: no bootstrap) and not truncated (the 500-step limit
    bootstraps from next_obs, which the env returns also at a truncation)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.device, self.pos, self.size = capacity, device, 0, 0
        # torch.empty: memory is only touched as the buffer fills (1e6 x 154 floats = 616 MB)
        self.obs = torch.empty((capacity, obs_dim), dtype=torch.float32, device=device)
        self.next_obs = torch.empty((capacity, obs_dim), dtype=torch.float32, device=device)
        self.actions = torch.empty((capacity, act_dim), dtype=torch.float32, device=device)
        self.rewards = torch.empty((capacity, 1), dtype=torch.float32, device=device)
        self.terminated = torch.empty((capacity, 1), dtype=torch.float32, device=device)

    def add(self, obs, next_obs, action, reward, terminated):
        i = self.pos
        self.obs[i] = torch.as_tensor(obs)
        self.next_obs[i] = torch.as_tensor(next_obs)
        self.actions[i] = torch.as_tensor(action)
        self.rewards[i] = float(reward)
        self.terminated[i] = float(terminated)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int):
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        return (self.obs[idx], self.next_obs[idx], self.actions[idx], self.rewards[idx],
                self.terminated[idx])

    def state_dict(self) -> dict:
        """The filled part only (``clone``: torch.save of a view would write the whole storage)."""
        n = self.size
        return {"pos": self.pos, "size": n, "obs": self.obs[:n].cpu().clone(),
                "next_obs": self.next_obs[:n].cpu().clone(), "actions": self.actions[:n].cpu().clone(),
                "rewards": self.rewards[:n].cpu().clone(), "terminated": self.terminated[:n].cpu().clone()}

    def load_state_dict(self, d: dict) -> None:
        n = d["size"]
        for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, name)[:n] = d[name].to(self.device)
        self.pos, self.size = d["pos"], n


# -------------------------------------------------------------------------------- checkpoints
def obs_dim_of(cfg: envs.EnvConfig) -> int:
    """The env's observation size (L steps x (5 + beams + 2 base action)), known before the env
    (and the car) is built, so that a checkpoint of another size is refused first."""
    return cfg.history * (5 + cfg.num_beams + 2)


ACT_DIM = 2  # [speed, steering]


def args_from_dict(d: dict) -> Args:
    d = dict(d)
    d["env"] = envs.EnvConfig(**d["env"])
    d["real_car"] = envs.RealCarConfig(**d["real_car"])
    return Args(**d)


def unreadable(path: str) -> str:
    """Why torch.load failed on ``path``, in the user's terms (not torch's internals)."""
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        return f"{path} is empty, not a checkpoint"
    if head == b"PK\x03\x04" and not zipfile.is_zipfile(path):  # torch.save writes a zip
        return f"{path} is truncated (an interrupted copy or a full disk?), not a whole checkpoint"
    return f"{path} is not a checkpoint of this project"


def load_checkpoint(path: str) -> dict:
    """Load and check a checkpoint of this script; one clear line (sys.exit) if it is not one."""
    if not os.path.isfile(path):
        sys.exit(f"error: checkpoint {path} does not exist")
    try:  # tensors, numbers, strings and containers only: loading runs no pickled code
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - any unreadable file gets the same one line
        sys.exit(f"error: {unreadable(path)}")
    if not isinstance(ckpt, dict) or "algo" not in ckpt:
        sys.exit(f"error: {path} is not a checkpoint of this project")
    if ckpt["algo"] != ALGO:
        sys.exit(f"error: {path} is a {ckpt['algo']} checkpoint, not a {ALGO} one")
    try:
        ckpt["args"] = args_from_dict(ckpt["args"])
    except (TypeError, KeyError) as e:
        sys.exit(f"error: the settings in {path} do not match this sac.py: {e}")
    if ckpt["act_dim"] != ACT_DIM or ckpt["obs_dim"] != obs_dim_of(ckpt["args"].env):
        sys.exit(f"error: {path} has inconsistent observation/action sizes")
    return ckpt


def numpy_rng_state() -> tuple:
    """numpy's global RNG state with the key array as a tensor (loadable with weights_only)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached


def set_numpy_rng_state(state: tuple) -> None:
    name, keys, pos, has_gauss, cached = state
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def save_checkpoint(path: str, state: dict) -> None:
    """Atomic: a crash mid-write never destroys the last good checkpoint."""
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def check_args(args: Args) -> dict | None:
    """Refuse settings that make no sense, with one line, before any env or car is built.
    Returns the checkpoint of --resume / --eval-checkpoint (None otherwise)."""
    def bad(msg):
        sys.exit(f"error: {msg}")

    if args.resume and args.eval_checkpoint:
        bad("--resume and --eval-checkpoint exclude each other")
    for name in ("total_episodes", "eval_episodes", "buffer_size", "batch_size", "hidden_dim",
                 "policy_frequency", "target_network_frequency", "video_every"):
        if getattr(args, name) < 1:
            bad(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("learning_starts", "threads"):
        if getattr(args, name) < 0:
            bad(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("policy_lr", "q_lr", "alpha_lr"):
        if not getattr(args, name) > 0 or not np.isfinite(getattr(args, name)):
            bad(f"--{name.replace('_', '-')} must be a positive number, got {getattr(args, name)}")
    if not 0 <= args.gamma <= 1:
        bad(f"--gamma must be in [0, 1], got {args.gamma}")
    if not 0 < args.tau <= 1:
        bad(f"--tau must be in (0, 1], got {args.tau}")
    if not 0 <= args.alpha < float("inf"):
        bad(f"--alpha must be >= 0, got {args.alpha}")
    if not 0 < args.alpha_init < float("inf"):
        bad(f"--alpha-init must be > 0, got {args.alpha_init}")
    if args.cuda and not torch.cuda.is_available():
        bad("--cuda was given but CUDA is not available")
    try:
        args.env.validate()
    except ValueError as e:
        bad(e)
    ckpt = None
    if args.eval_checkpoint:
        ckpt = load_checkpoint(args.eval_checkpoint)
        if ckpt["obs_dim"] != obs_dim_of(args.env):
            bad(f"{args.eval_checkpoint} has observation/action size {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                f"the env has {obs_dim_of(args.env)}/{ACT_DIM} (check --env.history, --env.num-beams)")
    elif args.resume:
        ckpt = load_checkpoint(args.resume)
        if args.total_episodes <= ckpt["episode"]:
            bad(f"{args.resume} already holds {ckpt['episode']} episodes; raise "
                f"--total-episodes to continue")
    return ckpt


# ------------------------------------------------------------------------------- update rules
# One gradient update is these four, called in this order by the loop in main(); each is a
# function so that a test can run it on a hand-made batch.
def td_target(actor, qf1_target, qf2_target, next_obs, rewards, terminated, alpha, gamma):
    """Soft Bellman target r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s')),
    a' ~ pi(s'). A collision (terminated) is the end of the MDP: its target is r alone; a
    truncation is stored as not terminated and bootstraps."""
    with torch.no_grad():
        next_actions, next_log_pi, _ = actor.get_action(next_obs)
        min_q_next = torch.min(qf1_target(next_obs, next_actions),
                               qf2_target(next_obs, next_actions)) - alpha * next_log_pi
        return rewards + (1 - terminated) * gamma * min_q_next


def critic_loss(qf1, qf2, obs, actions, target):
    """Sum of both critics' squared TD errors; also (Q1, Q2, loss1, loss2) for the logs."""
    qf1_a_values, qf2_a_values = qf1(obs, actions), qf2(obs, actions)
    qf1_loss = F.mse_loss(qf1_a_values, target)
    qf2_loss = F.mse_loss(qf2_a_values, target)
    return qf1_loss + qf2_loss, (qf1_a_values, qf2_a_values, qf1_loss, qf2_loss)


def policy_loss(actor, qf1, qf2, obs, alpha):
    """E[alpha log pi(a|s) - min_i Q_i(s, a)], a ~ pi(s) reparameterised: minimising it raises Q
    and the entropy. Also log pi for the temperature loss."""
    pi, log_pi, _ = actor.get_action(obs)
    min_qf_pi = torch.min(qf1(obs, pi), qf2(obs, pi))
    return (alpha * log_pi - min_qf_pi).mean(), log_pi


def temperature_loss(log_alpha, log_pi, target_entropy):
    """-alpha E[log pi + H_target]: alpha grows while the entropy -E[log pi] is below the
    target and shrinks while it is above."""
    return (-log_alpha.exp() * (log_pi.detach() + target_entropy)).mean()


def polyak_update(target_params, params, tau):
    """target <- (1 - tau) target + tau online, all parameters in two foreach ops."""
    with torch.no_grad():
        torch._foreach_mul_(target_params, 1.0 - tau)
        torch._foreach_add_(target_params, params, alpha=tau)


# ---------------------------------------------------------------------------------------- main
def main() -> None:
    args = tyro.cli(Args)
    ckpt = check_args(args)
    evaluating = args.eval_checkpoint is not None
    if args.resume:  # the run's own settings; the budget, the machine, the devices from the command line
        args = envs.real.resume_settings(ckpt["args"], args, ("total_episodes", "threads", "cuda",
                                                              "save_model", "capture_video", "resume"))
    if evaluating:  # the policy as trained (its size, full or residual action); the env, the
        # car and the seed from the command line (e.g. evaluate on another --env.mu)
        if args.residual != ckpt["args"].residual:
            print(f"note: the checkpoint was trained with residual={ckpt['args'].residual}; "
                  f"evaluating so", flush=True)
        args.residual, args.hidden_dim = ckpt["args"].residual, ckpt["args"].hidden_dim
        run_name = ckpt["run_name"] + "_eval"
    elif args.resume:
        run_name = ckpt["run_name"]
    else:
        run_name = f"{envs.env_id(args.real)}__{args.exp_name}__{args.seed}__{int(time.time())}"

    # seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.cuda else "cpu")

    try:
        env = envs.make(args.env, residual=args.residual, real=args.real, real_car=args.real_car,
                        render_mode="rgb_array" if args.capture_video else None)
    except (ValueError, envs.RealCarUnavailable) as e:
        sys.exit(f"error: {e}")
    if args.capture_video:
        env = envs.record_video(env, f"runs/{run_name}/videos", args.video_every)
    if args.log_ticks or args.real:  # every tick, beside the checkpoint
        envs.log_ticks(env, f"runs/{run_name}", script=ALGO)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    assert (obs_dim, act_dim) == (obs_dim_of(args.env), ACT_DIM), "env sizes changed: update obs_dim_of"
    low, high = env.action_space.low, env.action_space.high

    actor = Actor(obs_dim, act_dim, args.hidden_dim, low, high).to(device)
    if evaluating:
        actor.load_state_dict(ckpt["actor"])
        evaluate(args, env, actor, run_name, device)
        return

    qf1 = SoftQNetwork(obs_dim, act_dim, args.hidden_dim).to(device)
    qf2 = SoftQNetwork(obs_dim, act_dim, args.hidden_dim).to(device)
    qf1_target = SoftQNetwork(obs_dim, act_dim, args.hidden_dim).to(device)
    qf2_target = SoftQNetwork(obs_dim, act_dim, args.hidden_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_params = list(qf1.parameters()) + list(qf2.parameters())
    q_target_params = list(qf1_target.parameters()) + list(qf2_target.parameters())
    q_optimizer = torch.optim.Adam(q_params, lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    target_entropy = -float(act_dim)  # -|A|
    log_alpha = torch.tensor([float(np.log(max(args.alpha_init if args.autotune else args.alpha, 1e-8)))],
                             device=device, requires_grad=True)
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.alpha_lr)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)
    episode, global_step, num_updates, collisions = 0, 0, 0, 0

    if args.resume:
        actor.load_state_dict(ckpt["actor"])
        for net, name in ((qf1, "qf1"), (qf2, "qf2"), (qf1_target, "qf1_target"), (qf2_target, "qf2_target")):
            net.load_state_dict(ckpt[name])
        q_optimizer.load_state_dict(ckpt["q_optimizer"])
        actor_optimizer.load_state_dict(ckpt["actor_optimizer"])
        a_optimizer.load_state_dict(ckpt["a_optimizer"])
        with torch.no_grad():
            log_alpha.copy_(ckpt["log_alpha"])
        rb.load_state_dict(ckpt["buffer"])
        episode, global_step = ckpt["episode"], ckpt["global_step"]
        num_updates, collisions = ckpt["num_updates"], ckpt["collisions"]
        random.setstate(ckpt["rng"]["python"])
        set_numpy_rng_state(ckpt["rng"]["numpy"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        print(f"resuming runs/{run_name} at episode {episode}, step {global_step}: "
              f"{rb.size} transitions in the replay buffer, {num_updates} updates", flush=True)

    writer = SummaryWriter(f"runs/{run_name}")
    if not args.resume:
        writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table(), global_step)  # each part of a resumed run
    os.makedirs(f"runs/{run_name}/paths", exist_ok=True)
    ckpt_path = f"runs/{run_name}/checkpoint.pt"

    def checkpoint() -> None:
        save_checkpoint(ckpt_path, {
            "algo": ALGO, "obs_dim": obs_dim, "act_dim": act_dim, "run_name": run_name,
            "args": dataclasses.asdict(args), "actor": actor.state_dict(),
            "qf1": qf1.state_dict(), "qf2": qf2.state_dict(),
            "qf1_target": qf1_target.state_dict(), "qf2_target": qf2_target.state_dict(),
            "q_optimizer": q_optimizer.state_dict(), "actor_optimizer": actor_optimizer.state_dict(),
            "log_alpha": log_alpha.detach().cpu(), "a_optimizer": a_optimizer.state_dict(),
            "buffer": rb.state_dict(), "episode": episode, "global_step": global_step,
            "num_updates": num_updates, "collisions": collisions,
            "rng": {"python": random.getstate(), "numpy": numpy_rng_state(),
                    "torch": torch.get_rng_state()},
            "env": env.unwrapped.snapshot()})  # the car where it stands (None: the real car)

    # Ctrl-C or SIGTERM: the first one stops at the next step or update (the loop checks `stop`);
    # in the sim the checkpoint of the last finished episode stays (an episode or update burst
    # cut short is done again at the resume, so the run resumes exactly); the real car, which no
    # checkpoint can put back, saves what it has. A second one raises KeyboardInterrupt at once.
    stop = {"why": None}

    def on_signal(signum, frame):
        stop["why"] = "interrupted" + (" (SIGTERM)" if signum == signal.SIGTERM else "")
        signal.signal(signum, signal.default_int_handler)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    start_time, start_step, start_episode = time.time(), global_step, episode
    # SPS counts episode steps (CleanRL's meaning); driven_SPS adds the reset policy's driving
    reset_driven = 0
    # the ETA: remaining episodes x the mean wall time (drive, update, reset) of the last 20
    ep_seconds, last_print = deque(maxlen=20), start_time
    cannot_update = (num_updates == 0
                     and args.learning_starts + 1 > args.total_episodes * args.env.max_episode_steps)
    if cannot_update:
        print(f"warning: this run cannot update: the first update comes after "
              f"{args.learning_starts} random steps (--learning-starts), and {args.total_episodes} "
              f"episodes of at most {args.env.max_episode_steps} steps hold "
              f"{args.total_episodes * args.env.max_episode_steps}; the smallest run that updates: "
              f"{SMALLEST_RUN}", file=sys.stderr, flush=True)
    try:
        if args.resume and ckpt.get("env") is not None:  # the sim: on exactly where it was
            obs = env.unwrapped.restore(ckpt["env"])
            if env.unwrapped.episode_steps:  # saved at the run's end (or mid-episode, before 0a2e4ce)
                obs, _ = env.reset()
        else:  # a new run, or the real car (or an older checkpoint): the car starts afresh
            obs, _ = env.reset(seed=args.seed + episode)
        while episode < args.total_episodes and stop["why"] is None:
            episode += 1
            # ---- drive one episode: no learning while the car moves ----
            ep_return, ep_len = 0.0, 0
            terminated = truncated = False
            info = {}
            try:
                while not (terminated or truncated) and stop["why"] is None:
                    if global_step < args.learning_starts:
                        action = np.random.uniform(low, high).astype(np.float32)
                    else:
                        with torch.inference_mode():
                            a, _, _ = actor.get_action(torch.as_tensor(obs, device=device).unsqueeze(0))
                        action = a[0].cpu().numpy()
                    next_obs, reward, terminated, truncated, info = env.step(action)
                    # a truncation (time limit) still bootstraps from next_obs: store only terminated
                    rb.add(obs, next_obs, action, reward, terminated)
                    obs = next_obs
                    global_step += 1
                    ep_return += reward
                    ep_len += 1
            except envs.RealCarUnavailable as e:  # a lost device: save what we have and stop
                stop["why"] = f"lost the car ({e})"
            if ep_len == 0 or (not (terminated or truncated) and not args.real):
                # stopped before the first step, or (the sim) part-way: no episode; the last
                # checkpoint stays, so the resumed run drives this episode again, exactly
                episode -= 1
                break
            collisions += int(terminated)
            drive = env.unwrapped.episode_stats()  # Sec. IV-D: slow, back and forth (the reset
            # below starts the next episode's count, so read it now)

            # ---- learn while paused: one update per env step after the warm-up (UTD 1) ----
            # (the episode that crosses learning_starts gets its steps beyond it; updates owed by
            # an interrupted real-car run are done after the first episode of the resumed one)
            update_start = time.time()
            n_updates = max(0, global_step - args.learning_starts - num_updates)
            stats = torch.zeros(7, device=device)  # summed per update, read once per episode
            done_updates = 0
            for _ in range(n_updates):
                if stop["why"] is not None:
                    break
                b_obs, b_next_obs, b_actions, b_rewards, b_terminated = rb.sample(args.batch_size)
                alpha = log_alpha.detach().exp()
                next_q_value = td_target(actor, qf1_target, qf2_target, b_next_obs, b_rewards,
                                         b_terminated, alpha, args.gamma)
                qf_loss, (qf1_a_values, qf2_a_values, qf1_loss, qf2_loss) = critic_loss(
                    qf1, qf2, b_obs, b_actions, next_q_value)
                q_optimizer.zero_grad()
                qf_loss.backward()
                q_optimizer.step()

                actor_loss = alpha_loss = torch.zeros((), device=device)
                if num_updates % args.policy_frequency == 0:  # TD3-style delayed update, compensated
                    for _ in range(args.policy_frequency):
                        actor_loss, log_pi = policy_loss(actor, qf1, qf2, b_obs, alpha)
                        actor_optimizer.zero_grad()
                        actor_loss.backward()
                        actor_optimizer.step()
                        if args.autotune:
                            alpha_loss = temperature_loss(log_alpha, log_pi, target_entropy)
                            a_optimizer.zero_grad()
                            alpha_loss.backward()
                            a_optimizer.step()
                            alpha = log_alpha.detach().exp()

                if num_updates % args.target_network_frequency == 0:
                    polyak_update(q_target_params, q_params, args.tau)
                stats += torch.stack([qf1_a_values.mean(), qf2_a_values.mean(), qf1_loss, qf2_loss,
                                      actor_loss, alpha_loss, alpha.squeeze()]).detach()
                num_updates += 1
                done_updates += 1
            update_seconds = time.time() - update_start
            if done_updates < n_updates and not args.real:  # the sim, stopped mid-burst: as above
                episode -= 1
                break

            # ---- the reset-free reset (the base policy drives out of a collision) ----
            reset_steps = None
            if stop["why"] is None and episode < args.total_episodes:
                try:
                    obs, reset_info = env.reset()
                    reset_steps = reset_info["reset_steps"]
                    reset_driven += reset_steps
                except envs.RealCarUnavailable as e:
                    stop["why"] = f"lost the car ({e})"

            # ---- bookkeeping, checkpoint, progress ----
            if "episode_path" in info:
                np.save(f"runs/{run_name}/paths/episode_{episode:04d}.npy", info["episode_path"])
            now = time.time()
            elapsed = now - start_time
            sps = (global_step - start_step) / max(elapsed, 1e-9)
            driven_sps = (global_step - start_step + reset_driven) / max(elapsed, 1e-9)
            writer.add_scalar("charts/episodic_return", ep_return, global_step)
            writer.add_scalar("charts/episodic_length", ep_len, global_step)
            writer.add_scalar("charts/collisions", collisions, global_step)
            writer.add_scalar("charts/mean_speed", drive["mean_speed"], global_step)
            writer.add_scalar("charts/slow_share", drive["slow_share"], global_step)
            writer.add_scalar("charts/speed_sign_changes", drive["speed_sign_changes"], global_step)
            writer.add_scalar("charts/episode", episode, global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/driven_SPS", driven_sps, global_step)
            writer.add_scalar("charts/update_seconds", update_seconds, global_step)
            if "interventions" in info:  # the real car: operator takeovers, steps driven by hand
                writer.add_scalar("charts/interventions", info["interventions"], global_step)
                writer.add_scalar("charts/manual_steps", info["manual_steps"], global_step)
            if reset_steps is not None:
                writer.add_scalar("charts/reset_steps", reset_steps, global_step)
            if done_updates > 0:
                means = (stats / done_updates).tolist()  # the one host sync of the update burst
                for name, v in zip(("qf1_values", "qf2_values", "qf1_loss", "qf2_loss", "actor_loss",
                                    "alpha_loss", "alpha"), means):
                    writer.add_scalar(f"losses/{name}", v, global_step)
                writer.add_scalar("losses/qf_loss", means[2] + means[3], global_step)
                writer.add_scalar("losses/num_updates", num_updates, global_step)
            if args.save_model:
                checkpoint()
            ep_seconds.append(now - last_print)
            last_print = now
            eta = np.mean(ep_seconds) * (args.total_episodes - episode)
            print(f"episode {episode}/{args.total_episodes} return {ep_return:.2f} "
                  f"length {ep_len} collisions {collisions} SPS {sps:.0f} "
                  f"driven_SPS {driven_sps:.0f} ETA {eta / 60:.1f} min" + (f" (held: {info['held']})" if info.get("held") else ""),
                  flush=True)
            if num_updates == 0 and episode == start_episode + 1 and not cannot_update:  # will it?
                expect = global_step + (args.total_episodes - episode) * ep_len
                if expect <= args.learning_starts:
                    print(f"warning: at {ep_len} steps per episode, the {args.total_episodes} "
                          f"episodes drive about {expect} steps, fewer than the "
                          f"{args.learning_starts} random steps before the first update "
                          f"(--learning-starts): this run will likely end without an update; "
                          f"the smallest run that updates: {SMALLEST_RUN}", file=sys.stderr,
                          flush=True)
    except KeyboardInterrupt:  # the second Ctrl-C
        stop["why"] = "interrupted twice (not saved after the last checkpoint)"
    except envs.RealCarUnavailable as e:  # the first reset, or anywhere outside a step
        stop["why"] = f"lost the car ({e})"
    finally:
        try:
            env.close()  # stops the car
        except envs.RealCarUnavailable as e:
            stop["why"] = stop["why"] or f"lost the car ({e})"
        writer.close()
    if stop["why"] is not None:
        saved = (f"; continue with --resume {ckpt_path}" if args.save_model and os.path.exists(ckpt_path)
                 else "; nothing saved")
        if not args.real and saved != "; nothing saved" and stop["why"].startswith("interrupted"):
            saved = f" (the sim resumes exactly from the checkpoint of episode {episode}){saved}"
        lost = stop["why"].startswith("lost")
        print(f"{'error: ' if lost else ''}{stop['why']} at episode {episode}: car stopped{saved}",
              file=sys.stderr)
        sys.exit(1 if lost else 130)
    print(f"done: {episode} episodes, {global_step} steps, {collisions} collisions, "
          f"{num_updates} updates in {(time.time() - start_time) / 60:.1f} min", flush=True)
    print(envs.output_line(f"runs/{run_name}", checkpoint=args.save_model,
                           videos=args.capture_video), flush=True)


# ---------------------------------------------------------------------------------- evaluation
def evaluate(args: Args, env, actor: Actor, run_name: str, device) -> None:
    """The saved policy, deterministic (tanh of the Gaussian mean), no learning (Fig. 5)."""
    writer = SummaryWriter(f"runs/{run_name}")
    writer.add_text("hyperparameters", envs.hparams_table(args))
    writer.add_text("software", envs.software_table())
    returns, collisions = [], 0
    os.makedirs(f"runs/{run_name}/paths", exist_ok=True)
    lost = None
    try:
        obs, _ = env.reset(seed=args.seed)
        for k in range(1, args.eval_episodes + 1):
            ep_return, ep_len, terminated, truncated = 0.0, 0, False, False
            while not (terminated or truncated):
                with torch.inference_mode():
                    _, _, a = actor.get_action(torch.as_tensor(obs, device=device).unsqueeze(0))
                obs, reward, terminated, truncated, info = env.step(a[0].cpu().numpy())
                ep_return += reward
                ep_len += 1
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
    except envs.RealCarUnavailable as e:
        lost = e
    finally:
        try:
            env.close()
        except envs.RealCarUnavailable as e:
            lost = lost or e
        writer.close()
    if returns:
        print(f"eval mean return {np.mean(returns):.2f} over {len(returns)} episodes, "
              f"collisions {collisions}", flush=True)
    if lost is not None:
        sys.exit(f"error: lost the car ({lost}): car stopped")
    print(envs.output_line(f"runs/{run_name}", videos=args.capture_video), flush=True)


if __name__ == "__main__":
    main()
