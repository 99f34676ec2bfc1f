"""envs/__init__.py, the package's front door: what make() builds from a config, the base
policy's settings, I(d)'s margin, the ids, and the strings every script prints or logs."""
import os
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import pytest

import envs
import mppi
from envs import EnvConfig


def test_ids_and_registration():
    assert envs.env_id() == envs.env_id(False) == "ResetFreeRacing-v0"
    assert envs.env_id(True) == "ResetFreeRacingReal-v0"
    assert gym.spec("ResetFreeRacing-v0").entry_point == "envs:make"


def test_the_base_policy_takes_the_env_s_settings_and_the_overrides():
    cfg = EnvConfig(base_temperature=0.004, base_samples=256, speed_min=-0.5, speed_max=2.5,
                    steer_max=0.3, collision_margin=0.07)
    c = envs.base_policy(cfg, w_clear=0.0, horizon=7).cfg
    assert (c.temperature, c.num_samples, c.speed_min, c.speed_max, c.steer_max,
            c.collision_margin, c.w_clear, c.horizon) == (0.004, 256, -0.5, 2.5, 0.3, 0.07, 0.0, 7)
    d = envs.base_policy(EnvConfig()).cfg  # the paper's base / reset policy temperature
    assert (d.temperature, d.w_clear) == (EnvConfig().base_temperature, mppi.MPPIConfig().w_clear)


def test_the_indicator_uses_the_configured_margin():
    # one return 0.23 m to the left of the LiDAR (beam 900 is +90 degrees), 0.251 m from the
    # centre of gravity 0.10 m behind it: inside the capsule's middle circle (radius half the
    # width + margin) with a 10 cm margin (0.255 m), outside with 5 cm (0.205 m)
    scan = np.full(1081, 10.0)
    scan[900] = 0.23
    assert envs.indicator(EnvConfig(collision_margin=0.10))(scan)
    assert not envs.indicator(EnvConfig(collision_margin=0.05))(scan)


class Fixed:
    def __call__(self, reading):
        return np.array([1.0, 0.0])

    def seed(self, seed):
        pass


def test_make_builds_the_simulated_env_from_the_config():
    cfg = EnvConfig(wall_radius=3.5, inner_radius=1.0, residual_scale=0.5)
    base = Fixed()
    env = envs.make(cfg, residual=True, base=base, render_mode="rgb_array")
    assert isinstance(env, envs.ResetFreeEnv) and isinstance(env.car, envs.SimCar)
    assert env.arena == (3.5, 1.0) and env.base_policy is base and env.w_b == 1.0
    assert env.car.cfg.wall_radius == 3.5 and env.render_mode == "rgb_array"
    half = 0.5 * (np.array([cfg.speed_max, cfg.steer_max])
                  - np.array([cfg.speed_min, -cfg.steer_max])) / 2
    assert np.allclose(env.action_space.high, half)
    plain = envs.make(base=base)  # the default config, full commands, no residual
    assert plain.cfg == EnvConfig() and plain.w_b == 0.0
    assert np.allclose(plain.action_space.low, [EnvConfig().speed_min, -EnvConfig().steer_max])
    assert isinstance(envs.make().base_policy, mppi.MPPI)  # the MPPI base policy by default
    with pytest.raises(ValueError, match="wall-radius"):
        envs.make(EnvConfig(wall_radius=0.1), base=base)


def test_video_every_n_episodes(tmp_path):
    env = envs.record_video(envs.make(base=Fixed(), render_mode="rgb_array"), str(tmp_path), 10)
    assert [env.episode_trigger(e) for e in (0, 1, 9, 10, 20)] == [True, False, False, True, True]
    env = envs.record_video(envs.make(base=Fixed(), render_mode="rgb_array"), str(tmp_path))
    assert [env.episode_trigger(e) for e in (0, 24, 25, 26, 50)] == [True, False, True, False,
                                                                     True]  # every 25 by default
    assert env.disable_logger is True  # no moviepy progress bar in the run's output


def test_the_indicator_reaches_the_env():
    env = envs.make(EnvConfig(collision_margin=0.10), base=Fixed())
    scan = np.full(1081, 10.0)
    scan[900] = 0.23  # inside the 10 cm margin (see above)
    assert env.indicator(scan) and not env.indicator(np.full(1081, 10.0))


def test_log_ticks_writes_the_next_free_file_with_the_metadata(tmp_path):
    from envs import ticklog
    env = envs.make(base=Fixed())
    log = envs.log_ticks(env, str(tmp_path), who="test")
    assert log.path == str(tmp_path / "ticks-000.mcap") and env.tick_log is log
    env.reset(seed=0)
    env.step(np.zeros(2))
    env.close()
    other = envs.make(base=Fixed())
    assert envs.log_ticks(other, str(tmp_path), "run").path == str(tmp_path / "run-000.mcap")
    assert envs.log_ticks(envs.make(base=Fixed()), str(tmp_path)).path == \
        str(tmp_path / "ticks-001.mcap")
    run = ticklog.read_log(log.path)
    assert len(run) == 2 and run.metadata["who"] == "test"
    assert run.metadata["car"] == "SimCar"


def test_make_real_hands_the_car_settings_and_the_env_config_to_the_driver(tmp_path):
    # no device at that port: the driver's error names it (the settings given reached it; the
    # default port is not tried here, a car may be plugged in)
    with pytest.raises(envs.RealCarUnavailable, match="ttyNONE"):
        envs.make(real=True, real_car=envs.RealCarConfig(port=str(tmp_path / "ttyNONE")))
    # the env's command box is checked against the car's clamps (the config reached it)
    with pytest.raises(ValueError, match="--real-car.speed-limit"):
        envs.make(EnvConfig(speed_max=3.0), real=True,
                  real_car=envs.RealCarConfig(port=str(tmp_path / "ttyNONE"), speed_limit=2.0))


def test_the_output_line():
    assert envs.output_line("runs/x") == \
        "output in runs/x/: TensorBoard event files, paths/ (episode trajectories)"
    assert envs.output_line("runs/x", checkpoint=True, videos=True) == (
        "output in runs/x/: TensorBoard event files, paths/ (episode trajectories), "
        "checkpoint.pt, videos/")
    assert envs.output_line("r", videos=True).endswith("trajectories), videos/")


def test_hparams_table_flattens_nested_configs_as_tyro_spells_them():
    @dataclass
    class Inner:
        mu: float = 0.25

    @dataclass
    class Args:
        seed: int = 1
        env: Inner = field(default_factory=Inner)
        name: str = "sac"

    assert envs.hparams_table(Args()) == \
        "|param|value|\n|-|-|\n|seed|1|\n|env.mu|0.25|\n|name|sac|"


def _rows(table: str) -> dict:
    lines = table.splitlines()
    assert lines[:2] == ["|software|version|", "|-|-|"]
    return dict(line.strip("|").split("|") for line in lines[2:])


def test_software_table_names_the_commit_and_whether_the_tree_differs(tmp_path):
    import subprocess
    import sys
    import time

    repo = tmp_path / "repo"
    repo.mkdir()

    def git(*cmd):
        return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c",
                               "user.email=t@t", *cmd], capture_output=True, text=True,
                              check=True).stdout.strip()
    git("init", "-q")
    (repo / "f.py").write_text("a = 1\n")
    git("add", "f.py")
    git("commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD")
    assert _rows(envs.software_table(str(repo)))["commit"] == head
    (repo / "new.py").write_text("")  # untracked: the run's code is still the commit's
    assert _rows(envs.software_table(str(repo)))["commit"] == head
    (repo / "f.py").write_text("a = 2\n")
    assert _rows(envs.software_table(str(repo)))["commit"] == head + " + uncommitted changes"
    assert envs.git_commit(str(repo)) == (head, True)  # what tools/plot.py stamps as -dirty
    plain = tmp_path / "plain"
    plain.mkdir()
    assert _rows(envs.software_table(str(plain)))["commit"] == "unknown (not a git checkout)"
    assert envs.git_commit(str(plain)) is None
    rows = _rows(envs.software_table(str(plain)))
    assert rows["numpy"] == np.__version__ and rows["gymnasium"] == gym.__version__
    assert rows["python"] == ".".join(map(str, sys.version_info[:3]))
    torch = sys.modules.get("torch")
    assert rows["torch"] == (torch.__version__ if torch else "not loaded")
    assert ("torch threads" in rows) == (torch is not None)
    assert rows["cpu"].endswith(f", {os.cpu_count()} cores")
    started = time.mktime(time.strptime(rows["started (UTC)"], "%Y-%m-%d %H:%M:%S"))
    assert abs(started - time.mktime(time.gmtime())) < 60


def test_software_table_of_this_checkout_is_its_head():
    import subprocess
    repo = os.path.dirname(os.path.dirname(os.path.abspath(envs.__file__)))
    head = subprocess.run(["git", "-C", repo, "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert _rows(envs.software_table())["commit"].split(" ")[0] == head
