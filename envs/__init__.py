"""The reset-free racing environment (the paper's MDP over a simulated or the real car).

    env = envs.make(envs.EnvConfig(), residual=True)        # simulated car
    env = envs.make(cfg, real=True, real_car=RealCarConfig(...))   # the physical car
    envs.log_ticks(env, "runs/<run>")       # every tick to runs/<run>/ticks-NNN.mcap

The simulator is also registered with gymnasium as ``ResetFreeRacing-v0``.
"""
from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
import sys
import time

import gymnasium as gym

import mppi
from .config import EnvConfig
from .mdp import Reading, ResetFreeEnv
from .real import RealCarConfig, RealCarUnavailable
from .sim import SimCar

SIM_ID = "ResetFreeRacing-v0"
REAL_ID = "ResetFreeRacingReal-v0"

__all__ = ["EnvConfig", "RealCarConfig", "RealCarUnavailable", "Reading", "ResetFreeEnv",
           "SimCar", "make", "base_policy", "log_ticks", "env_id", "hparams_table",
           "git_commit", "software_table", "output_line", "record_video"]


def env_id(real: bool = False) -> str:
    return REAL_ID if real else SIM_ID


def base_policy(cfg: EnvConfig, **overrides) -> mppi.MPPI:
    """The paper's base / reset policy: MPPI at the configured (small) temperature.
    ``overrides`` are MPPIConfig fields (tools/calibrate.py switches additions off with them)."""
    return mppi.MPPI(mppi.MPPIConfig(temperature=cfg.base_temperature,
                                     num_samples=cfg.base_samples, speed_min=cfg.speed_min,
                                     speed_max=cfg.speed_max, steer_max=cfg.steer_max,
                                     collision_margin=cfg.collision_margin, **overrides))


def indicator(cfg: EnvConfig):
    """I(d): the collision indicator of Eq. (2), from the scan only."""
    margin = cfg.collision_margin
    return lambda scan: mppi.collision_indicator(scan, margin)


def make(cfg: EnvConfig | None = None, residual: bool = False, real: bool = False,
         real_car: RealCarConfig | None = None, render_mode: str | None = None,
         base: object | None = None) -> gym.Env:
    """Build the reset-free env over the simulated car, or the real one with ``real=True``.
    ``base`` replaces the MPPI base policy (tests use a stand-in of known output).
    Raises ValueError for a bad setting (the message names it) before any device is touched."""
    cfg = (cfg or EnvConfig()).validate()
    if real:
        from .real import make_real_car
        car = make_real_car(real_car or RealCarConfig(), cfg)
        arena = None
    else:
        car = SimCar(cfg)
        arena = (cfg.wall_radius, cfg.inner_radius)
    env = ResetFreeEnv(car, cfg, base if base is not None else base_policy(cfg),
                       indicator(cfg), residual=residual, render_mode=render_mode, arena=arena)
    return env


def log_ticks(env: gym.Env, folder: str, name: str = "ticks", **metadata):
    """Record every control tick of ``env`` to the next free folder/name-NNN.mcap (MCAP, ROS 2
    message types; see envs/ticklog.py); ``env.close()`` finishes the file."""
    from .ticklog import attach  # the MCAP libraries only for a run that logs
    return attach(env, folder, name, **metadata)


def record_video(env: gym.Env, folder: str, every: int = 25) -> gym.Env:
    """Episode videos of the simulated car (gymnasium's RecordVideo, every ``every`` episodes)."""
    return gym.wrappers.RecordVideo(env, folder, episode_trigger=lambda e: e % every == 0,
                                    disable_logger=True)


def output_line(run_dir: str, checkpoint: bool = False, videos: bool = False) -> str:
    """The last line of every script: where its output went (the same words in all of them)."""
    what = ["TensorBoard event files", "paths/ (episode trajectories)"]
    if checkpoint:
        what.append("checkpoint.pt")
    if videos:
        what.append("videos/")
    return f"output in {run_dir}/: {', '.join(what)}"


def hparams_table(args) -> str:
    """The full config of a run as a markdown table for TensorBoard (nested dataclasses
    flattened to dotted names, as tyro spells the flags)."""
    rows = []

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
            else:
                rows.append(f"|{prefix}{f.name}|{v}|")

    walk(args, "")
    return "|param|value|\n|-|-|\n" + "\n".join(rows)


def git_commit(repo: str | None = None) -> tuple[str, bool] | None:
    """HEAD's full hash of the checkout at ``repo`` (default: the one this package lies in) and
    whether tracked files differ from it (untracked ones do not count); None without git or
    outside a checkout."""
    repo = repo or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*cmd):
        return subprocess.run(["git", "-C", repo, *cmd], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    try:
        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None


def software_table(repo: str | None = None) -> str:
    """What is running a run, as a markdown table for TensorBoard beside its config: the code's
    git commit (and whether tracked files differ from it), Python and the loaded numpy, torch
    and gymnasium with their builds, the CPU, and the UTC start. The same config on another
    torch or machine drives differently, and a resumed run may continue elsewhere, so the
    scripts write it at the start of every part of a run (the step it starts at).
    ``repo``: the checkout to ask (default: the one this package lies in)."""
    head = git_commit(repo)
    commit = ("unknown (not a git checkout)" if head is None
              else head[0] + (" + uncommitted changes" if head[1] else ""))
    rows = [("commit", commit), ("python", platform.python_version())]
    for name in ("numpy", "torch", "gymnasium"):  # what this process uses, not what is installed
        mod = sys.modules.get(name)
        rows.append((name, getattr(mod, "__version__", "?") if mod else "not loaded"))
    torch = sys.modules.get("torch")
    if torch is not None:
        rows.append(("torch threads", str(torch.get_num_threads())))
    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), cpu)
    except OSError:
        pass
    rows += [("cpu", f"{cpu}, {os.cpu_count()} cores"),
             ("started (UTC)", time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()))]
    return "|software|version|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in rows)


gym.register(id=SIM_ID, entry_point="envs:make", max_episode_steps=None)
