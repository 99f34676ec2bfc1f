"""tools/replay_fit.py: replaying a sim log with the settings it was driven at reproduces it; a
log from the simulator at settings the fit is not told (mu 0.35, a one-step action delay) is
fitted back to them; unreadable logs give one line."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import envs
from envs import EnvConfig, ticklog
from tools import replay_fit

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Still:
    """A base policy that stands still (only used on a collision, and for the reset)."""

    def __call__(self, reading):
        return np.array([0.0, 0.0])

    def seed(self, seed):
        pass


class BackOut:
    def __call__(self, reading):
        ahead = np.nanmin(reading.scan[500:581])
        return np.array([-0.5, 0.0]) if ahead < 0.6 else np.array([1.0, 0.3])

    def seed(self, seed):
        pass


def weave(folder, ticks=300, episode=10_000, **settings):
    """A drive on an open floor: speed steps between 1.2 and 2.2 m/s, steering weaving around a
    left curve (so both the dynamic and the slip terms are excited). Returns the log's path."""
    env = envs.make(EnvConfig(wall_radius=8.0, lidar_noise=0.0, max_episode_steps=episode,
                              **settings), base=Still())
    log = envs.log_ticks(env, str(folder))
    env.reset(seed=0)
    for i in range(ticks):
        t = 0.02 * i
        speed = 1.2 + 1.0 * (np.sin(2 * np.pi * t / 3.0) > 0)
        _, _, term, trunc, _ = env.step(np.array([speed, 0.15 + 0.2 * np.sin(2 * np.pi * t / 1.3)]))
        assert not term
        if trunc:  # the sim holds nothing: the drive goes on through the reset-free reset
            env.reset()
    env.close()
    return log.path


@pytest.fixture(scope="module")
def gap_log(tmp_path_factory):
    return weave(tmp_path_factory.mktemp("gap"), mu=0.35, action_delay=1)


def test_replay_at_the_true_settings_reproduces_a_log_with_collisions_and_resets(tmp_path):
    # the corrected dynamics: there a reading determines the whole state in the kinematic
    # regime, where these segments start (reversing out of a contact). F1TENTH-Gym's default
    # integrates the slip angle there, a state no sensor reports, so its replays drift by a
    # few 0.01 rad/s of yaw rate once the car is back above 0.5 m/s
    cfg = EnvConfig(wall_radius=1.5, lidar_noise=0.0, max_episode_steps=150,
                    dynamics="corrected")
    env = envs.make(cfg, residual=True, base=BackOut())
    log = envs.log_ticks(env, str(tmp_path))
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    for _ in range(600):
        _, _, term, trunc, _ = env.step(rng.uniform([0.5, -0.4], [2.0, 0.4]))
        if term or trunc:
            env.reset()
    env.close()
    run = ticklog.read_log(log.path)
    segs = replay_fit.segments(run, 10_000)
    assert len(segs) >= 3 and run.collision.sum() > 0  # collisions cut the drive into segments
    for first, last in segs:
        assert not run.collision[first:last + 1].any()
    sim = replay_fit.replay(run, segs, replay_fit.replay_config(cfg, cfg.mu, 1.0, "linear", 0))
    f = replay_fit.Fit(run, segs)
    rec = f.rec[f.mask]
    # the log's commands are float32: the replay matches to that precision, not bit for bit
    err = np.abs(sim[f.mask] - rec).max(axis=0)
    assert (err[:2] < 1e-6).all() and (err[2:] < 1e-4).all()  # (measured: <= 1.4e-6 m/s^2)
    assert f.mask.sum() > 0.6 * (run.phase >= 2).sum()  # most driven ticks were replayed


def test_episode_ends_without_a_pause_do_not_cut_the_replay(tmp_path):
    path = weave(tmp_path, ticks=250, episode=60, mu=0.3)
    run = ticklog.read_log(path)
    assert (run.phase == ticklog.PHASES.index("resume")).sum() == 4
    (seg,) = replay_fit.segments(run, 10_000)  # one stretch: the resume readings change nothing
    cfg = replay_fit.replay_config(EnvConfig(), 0.3, 1.0, "linear", 0)
    f = replay_fit.Fit(run, [seg])
    assert f.mask.sum() == 250
    assert np.abs(replay_fit.replay(run, [seg], cfg)[f.mask] - f.rec[f.mask]).max() < 1e-4


def test_the_fit_recovers_mu_and_the_action_delay(gap_log):
    run = ticklog.read_log(gap_log)
    segs = replay_fit.segments(run, 10_000)
    out = replay_fit.fit(run, segs, EnvConfig(), max_delay=2, tyres=["linear", "saturating"])
    best = out["best"]
    # stated tolerance: the delay exactly, mu within 0.01, the linear tyres (the sim's)
    assert (best["tyre"], best["delay"]) == ("linear", 1)
    assert best["mu"] == pytest.approx(0.35, abs=0.01)
    assert replay_fit.flags(best).endswith("--env.obs-delay 0 --env.action-delay 1")
    # and the fitted replay is closer than the default settings, on every signal
    f = out["fit"]
    fitted = replay_fit.replay_config(EnvConfig(), best["mu"], 1.0, "linear", 1)
    default = replay_fit.replay_config(EnvConfig(), 0.25, 1.0, "linear", 0)
    assert (f.rms(fitted) < f.rms(default)).all()


def test_the_cli_prints_the_flags_and_writes_the_figure(gap_log, tmp_path):
    png = tmp_path / "fit.png"
    p = subprocess.run([sys.executable, os.path.join(REPO, "tools", "replay_fit.py"), gap_log,
                        "--max-delay", "1", "--tyres", "linear", "--png", str(png)],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": REPO})
    assert p.returncode == 0, p.stderr
    flags = [ln for ln in p.stdout.splitlines() if ln.startswith("flags: ")]
    assert flags and "--env.tyre-model linear" in flags[0] and "--env.action-delay 1" in flags[0]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def run_cli(path):
    return subprocess.run([sys.executable, os.path.join(REPO, "tools", "replay_fit.py"),
                           str(path), "--max-delay", "0", "--tyres", "linear"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": REPO})


def test_corrupt_and_truncated_logs_give_one_clear_line(gap_log, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(5000))
    p = run_cli(junk)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == \
        [f"error: {junk}: not an MCAP file"]
    data = open(gap_log, "rb").read()
    head = tmp_path / "head.mcap"  # cut before the first chunk ends: no whole tick
    head.write_bytes(data[:3000])
    p = run_cli(head)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "holds no whole tick" in lines[0]
    half = tmp_path / "half.mcap"  # a run killed half way: fitted on what was read, said once
    half.write_bytes(data[:len(data) // 2])
    p = run_cli(half)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 0, p.stderr
    assert len(lines) == 1 and lines[0].startswith(f"note: {half} stops at byte")
    flipped = tmp_path / "flipped.mcap"  # a damaged chunk: its CRC fails, read up to it
    bad = bytearray(data)
    bad[len(data) // 2] ^= 0xFF
    flipped.write_bytes(bytes(bad))
    p = run_cli(flipped)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(("note:", "error:")), p.stderr
    assert "Traceback" not in p.stderr


def test_the_cornering_stiffness_scale_is_mu_s_twin_only_with_linear_tyres():
    """EnvConfig.cornering_stiffness scales C_Sf and C_Sr: with linear tyres (F_y = mu C F_z a)
    mu 0.5 equals mu 0.25 at twice the stiffness bit for bit; with saturating tyres
    (mu F_z tanh(C a)) the two differ, which is what lets the fit tell them apart."""
    from envs.sim import SimCar

    def drive(**kw):
        car = SimCar(EnvConfig(wall_radius=8.0, lidar_noise=0.0, **kw))
        car.start(0)
        out = []
        for i in range(150):
            r = car.step(2.5, 0.35 * np.sin(i / 8))
            out.append((r.speed, r.yaw_rate, r.accel_y))
        return np.array(out)

    assert np.array_equal(drive(mu=0.5), drive(mu=0.25, cornering_stiffness=2.0))
    assert not np.array_equal(drive(mu=0.25), drive(mu=0.25, cornering_stiffness=2.0))
    sat = dict(tyre_model="saturating")
    assert np.abs(drive(mu=0.5, **sat) - drive(mu=0.25, cornering_stiffness=2.0, **sat)).max() > 0.1
