"""Does this checkout's mppi.py plan exactly as an earlier commit's? Two envs driven in lockstep,
one on each planner (the MPPI baseline driving, the env's base and reset policy inside), in the
plain sim and the gap setting, with and without residual (zero residual: the base policy
drives). Every action, observation, reward and episode end must agree bit for bit; every 50
steps the rollout's internals (predicted states, hits, rewards) of 256 random plans in both
modes are compared too. Exits 1 at the first difference.

    python tools/same_planner.py --against af7493a [--steps 2000] [--seeds 1 2]
"""
import argparse
import dataclasses
import importlib.util
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
import envs  # noqa: E402
import mppi  # noqa: E402
from tools.calibrate import GAP  # noqa: E402  (the sweep's --gap as EnvConfig fields)


def load_planner(rev: str):
    """mppi.py as committed at ``rev``, imported as a module of its own."""
    try:
        src = subprocess.run(["git", "show", f"{rev}:mppi.py"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as e:
        sys.exit(f"error: cannot read mppi.py at {rev!r}: {e.stderr.strip()}")
    folder = tempfile.mkdtemp(prefix="same_planner_")
    path = os.path.join(folder, "mppi_at_rev.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("mppi_at_rev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def base_policies(module, cfg):
    """The env's base / reset policy from this checkout, and at ``module`` the same settings
    (envs.base_policy's) in the fields its MPPIConfig has."""
    new = envs.base_policy(cfg)
    fields = {f.name for f in dataclasses.fields(module.MPPIConfig)}
    same = {k: v for k, v in dataclasses.asdict(new.cfg).items() if k in fields}
    return module.MPPI(module.MPPIConfig(**same)), new


def same_rollouts(a, b, rng, reading) -> None:
    f32 = np.float32
    act = rng.normal(size=(10, 2, 256)) * [[1.5], [0.3]] + [[1.0], [0.0]]
    act = np.clip(act, a.low[:, None], a.high[:, None]).astype(f32)
    for dt, reset_mode in ((a.cfg.dt, False), (a.cfg.reset_dt, True), (a.cfg.reset_dt_far, True)):
        args = (act, reading.speed, reading.steering, dt, reset_mode)
        ra, rb = a.rollout_reward(*args), b.rollout_reward(*args)
        sa, sb = a._scratch(10, 256), b._scratch(10, 256)
        assert np.array_equal(ra, rb), f"rewards differ by {np.abs(ra - rb).max()}"
        assert np.array_equal(sa.hit, sb.hit) and sa.face_blocked == sb.face_blocked, "hits"
        lat = a.cfg.reset_lateral_accel if reset_mode else 0.0
        pa, pb = a.predict(act, *args[1:4], lat), b.predict(act, *args[1:4], lat)
        for name in pa._fields:
            assert np.array_equal(getattr(pa, name), getattr(pb, name)), name


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="the commit whose mppi.py to compare with")
    p.add_argument("--steps", type=int, default=2000, help="env steps per setting and seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    a = p.parse_args()
    if a.steps < 1:
        sys.exit(f"error: --steps must be >= 1, got {a.steps}")
    old = load_planner(a.against)
    total = episodes = contacts = 0
    for gap in (False, True):
        for residual in (False, True):
            for seed in a.seeds:
                cfg = envs.EnvConfig(**(GAP if gap else {}))
                base_a, base_b = base_policies(old, cfg)
                env_a = envs.make(cfg, residual=residual, base=base_a)
                env_b = envs.make(cfg, residual=residual, base=base_b)
                drive_a = old.baseline_planner(cfg, seed=seed)
                drive_b = mppi.baseline_planner(cfg, seed=seed)
                env_a.reset(seed=seed)
                env_b.reset(seed=seed)
                rng = np.random.default_rng(seed)
                where = f"gap {gap}, residual {residual}, seed {seed}"
                for step in range(a.steps):
                    act_a = drive_a(env_a.unwrapped.reading)
                    act_b = drive_b(env_b.unwrapped.reading)
                    if not np.array_equal(act_a, act_b):
                        sys.exit(f"DIFFERENT ({where}, step {step}): {act_a} vs {act_b}")
                    if residual:  # zero residual: the base policy drives (w_b = 1)
                        act_a = act_b = np.zeros(2)
                    if step % 50 == 0:
                        try:
                            same_rollouts(drive_a, drive_b, rng, env_a.unwrapped.reading)
                        except AssertionError as e:
                            sys.exit(f"DIFFERENT ({where}, step {step}): rollout {e}")
                    out_a, out_b = env_a.step(act_a), env_b.step(act_b)
                    if not (np.array_equal(out_a[0], out_b[0]) and out_a[1:4] == out_b[1:4]):
                        sys.exit(f"DIFFERENT ({where}, step {step}): observation or reward")
                    total += 1
                    if out_a[2] or out_a[3]:
                        episodes += 1
                        contacts += bool(out_a[2])
                        env_a.reset()
                        env_b.reset()
                print(f"{where}: identical through {a.steps} steps", flush=True)
    print(f"identical to {a.against}: {total} env steps, {episodes} episodes "
          f"({contacts} ending in a collision)")


if __name__ == "__main__":
    main()
