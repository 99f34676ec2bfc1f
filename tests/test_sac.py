"""End-to-end runs of sac.py with a tiny budget (20-step episodes, warm-up of 30 steps, batch 16,
32-wide networks), plus the pieces that can be checked exactly (the tanh-Gaussian log-density,
the action scaling, the replay buffer)."""
from __future__ import annotations

import glob
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
from script_runs import (assert_resume_completes, episodes, interrupt_after,  # noqa: E402
                         interrupt_at, lengths, load, run_script, scalars, software_steps, train)
import envs  # noqa: E402
import sac  # noqa: E402

WARMUP = 30
TINY = ["--env.max-episode-steps", "20", "--learning-starts", str(WARMUP), "--batch-size", "16",
        "--hidden-dim", "32", "--threads", "1"]


def fresh_init(seed=1, hidden=32):
    """The networks as the script builds them after torch.manual_seed (actor, qf1, qf2)."""
    torch.manual_seed(seed)
    low, high = np.array([-1.0, -0.4189]), np.array([3.0, 0.4189])
    actor = sac.Actor(75, 2, hidden, low, high).state_dict()
    qf1 = sac.SoftQNetwork(75, 2, hidden).state_dict()
    qf2 = sac.SoftQNetwork(75, 2, hidden).state_dict()
    return actor, qf1, qf2


def run(cwd, *args, timeout=120):
    return run_script("sac.py", cwd, *args, timeout=timeout)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """4 episodes of <= 20 steps, warm-up 30 steps: updates after episodes 2, 3 and 4."""
    cwd = tmp_path_factory.mktemp("train")
    return (cwd, *train(run, cwd, "--total-episodes", "4", *TINY))


def test_training_updates_between_episodes_with_utd_one(trained):
    _, run_dir, out = trained
    ck = load(os.path.join(run_dir, "checkpoint.pt"))
    lens = lengths(out)
    assert len(lens) == 4 and ck["episode"] == 4 and ck["global_step"] == sum(lens)
    assert ck["algo"] == "sac" and (ck["obs_dim"], ck["act_dim"]) == (75, 2)
    # one update per env step after the warm-up, done after each episode
    assert ck["num_updates"] == sum(lens) - WARMUP > 0
    done = np.cumsum(lens)
    logged = [int(v) for _, v in scalars(run_dir, "losses/num_updates")]
    assert logged == [int(n - WARMUP) for n in done if n > WARMUP]
    # every network moved; the targets trail the critics (Polyak, tau = 0.005)
    actor0, qf10, qf20 = fresh_init()
    for name, init in (("actor", actor0), ("qf1", qf10), ("qf2", qf20)):
        assert all(not torch.equal(init[k], ck[name][k]) for k in init if "weight" in k), name
    for name, init in (("qf1", qf10), ("qf2", qf20)):
        for k in init:
            online, target = ck[name][k], ck[f"{name}_target"][k]
            assert 0 < (target - init[k]).norm() < (online - init[k]).norm()
    assert ck["log_alpha"].item() != 0.0  # the temperature is tuned from alpha = 1
    for tag in ("charts/episodic_return", "charts/episodic_length", "charts/collisions",
                "charts/mean_speed", "charts/reset_steps", "charts/slow_share",
                "charts/speed_sign_changes", "charts/SPS", "charts/update_seconds",
                "charts/episode", "losses/qf_loss", "losses/actor_loss", "losses/alpha",
                "losses/alpha_loss", "losses/qf1_values"):
        assert scalars(run_dir, tag), tag
    assert len(glob.glob(os.path.join(run_dir, "paths", "episode_*.npy"))) == 4


def test_buffer_holds_the_transitions_with_terminated_not_truncated(trained):
    _, run_dir, out = trained
    ck = load(os.path.join(run_dir, "checkpoint.pt"))
    b, lens = ck["buffer"], lengths(out)
    n = sum(lens)
    assert b["size"] == n and b["pos"] == n and b["obs"].shape == (n, 75)
    ends = np.cumsum(lens) - 1
    term = b["terminated"][:, 0].numpy()
    # exactly the last step of each collision episode (shorter than 20) is terminated;
    # a truncation at 20 steps is stored as not terminated (it bootstraps)
    expected = np.zeros(n)
    expected[[e for e, L in zip(ends, lens) if L < 20]] = 1.0
    np.testing.assert_array_equal(term, expected)
    assert int(term.sum()) == ck["collisions"]
    assert 20 in lens  # seed 1 has a truncated episode among these
    # within an episode the next observation is the following step's observation
    inside = np.setdiff1d(np.arange(n - 1), ends)
    assert torch.equal(b["next_obs"][inside], b["obs"][inside + 1])
    # the actions stay in the env's box (warm-up: uniform; then the squashed actor)
    a = b["actions"].numpy()
    assert (a >= [-1.0, -0.4189 - 1e-6]).all() and (a <= [3.0, 0.4189 + 1e-6]).all()


def test_actor_log_prob_is_the_tanh_gaussian_density():
    torch.manual_seed(0)
    low, high = np.array([-2.0, -0.4189]), np.array([2.0, 0.4189])
    actor = sac.Actor(75, 2, 16, low, high)
    x = torch.rand(64, 75)
    torch.manual_seed(3)
    action, log_prob, mean_action = actor.get_action(x)
    mean, log_std = actor(x)
    assert (log_std >= -5).all() and (log_std <= 2).all()
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(),
         torch.distributions.AffineTransform(actor.action_bias, actor.action_scale)])
    ref = dist.log_prob(action.clamp(torch.tensor(low + 1e-4, dtype=torch.float32),
                                     torch.tensor(high - 1e-4, dtype=torch.float32))).sum(1, keepdim=True)
    inside = ((action - actor.action_bias).abs() < 0.99 * actor.action_scale).all(1)
    assert inside.sum() > 32
    torch.testing.assert_close(log_prob[inside], ref[inside], rtol=1e-3, atol=1e-3)
    assert (action >= torch.tensor(low, dtype=torch.float32)).all()
    assert (action <= torch.tensor(high, dtype=torch.float32)).all()
    torch.testing.assert_close(mean_action, torch.tanh(mean) * actor.action_scale + actor.action_bias)


def test_actor_scales_to_the_env_action_box():
    # without --residual the full command; with it the residual box (+-half the command range)
    for residual, bias, scale in ((False, [1.0, 0.0], [2.0, 0.4189]), (True, [0.0, 0.0], [2.0, 0.4189])):
        env = envs.make(envs.EnvConfig(), residual=residual)
        actor = sac.Actor(75, 2, 8, env.action_space.low, env.action_space.high)
        np.testing.assert_allclose(actor.action_bias.numpy(), bias, atol=1e-6)
        np.testing.assert_allclose(actor.action_scale.numpy(), scale, atol=1e-6)
        with torch.no_grad():  # a huge pre-activation saturates at the box's corners
            actor.fc_mean.bias.fill_(1e3)
            _, _, a = actor.get_action(torch.zeros(1, 75))
        np.testing.assert_allclose(a[0].numpy(), env.action_space.high, atol=1e-5)
        env.close()


def test_replay_buffer_ring_sampling_and_state():
    rb = sac.ReplayBuffer(5, 3, 2, "cpu")
    for i in range(7):  # wraps: holds transitions 2..6
        rb.add(np.full(3, i), np.full(3, i + 1), np.full(2, -i), float(i), i == 6)
    assert rb.size == 5 and rb.pos == 2
    assert sorted(rb.rewards[:, 0].tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    torch.manual_seed(0)
    o, no, a, r, d = rb.sample(64)
    assert o.shape == (64, 3) and a.shape == (64, 2) and r.shape == d.shape == (64, 1)
    torch.testing.assert_close(no, o + 1)  # rows stay together
    torch.testing.assert_close(d[:, 0], (r[:, 0] == 6).float())
    assert set(r[:, 0].tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}
    rb2 = sac.ReplayBuffer(5, 3, 2, "cpu")
    rb2.load_state_dict(rb.state_dict())
    assert (rb2.size, rb2.pos) == (5, 2) and torch.equal(rb2.obs, rb.obs)


def test_resume_continues_counters_and_buffer(tmp_path):
    p = run(tmp_path, "--total-episodes", "2", *TINY)
    assert p.returncode == 0, p.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    path = os.path.join(run_dir, "checkpoint.pt")
    first = load(path)
    p2 = run(tmp_path, "--resume", path, "--total-episodes", "4")
    assert p2.returncode == 0, p2.stderr
    assert "resuming" in p2.stdout and re.search(r"^episode 3/4", p2.stdout, re.M)
    assert glob.glob(str(tmp_path / "runs" / "*")) == [run_dir]  # same run folder
    ck = load(path)
    lens = lengths(p.stdout) + lengths(p2.stdout)
    assert ck["episode"] == 4 and ck["global_step"] == sum(lens) == ck["buffer"]["size"]
    assert ck["num_updates"] == sum(lens) - WARMUP
    assert ck["args"]["hidden_dim"] == 32  # hyperparameters come from the checkpoint
    n = first["buffer"]["size"]
    for k in ("obs", "next_obs", "actions", "rewards", "terminated"):
        assert torch.equal(ck["buffer"][k][:n], first["buffer"][k])
    assert ck["collisions"] >= first["collisions"]
    # the episode axis of TensorBoard goes on in the same folder
    assert [int(v) for _, v in scalars(run_dir, "charts/episode")] == [1, 2, 3, 4]
    # what ran it, at the start of each part (the step that part starts at)
    assert software_steps(run_dir) == [0, first["global_step"]]
    # nothing left to do: a clear error
    p3 = run(tmp_path, "--resume", path, "--total-episodes", "4")
    assert p3.returncode != 0 and p3.stderr.strip().startswith("error:")
    assert "already holds 4 episodes; raise --total-episodes to continue" in p3.stderr


def test_a_resumed_sim_run_drives_on_exactly_as_an_uninterrupted_one(trained, tmp_path):
    """The checkpoint carries the car, the base policy and the env's RNGs: 2 episodes and a
    resume to 4 give the 4-episode run bit for bit (a resume used to restart the car at its
    initial pose, so the runs parted at episode 3)."""
    _, run_dir, out = trained
    p = run(tmp_path, "--total-episodes", "2", *TINY)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    assert load(path)["env"]["car"]["state"] != [0.0, -1.5, 0, 0, 0, 0, 0]
    assert_resume_completes(run, tmp_path, path, p.stdout, out, run_dir,
                            ("actor", "qf1", "qf2", "qf1_target", "qf2_target", "log_alpha",
                             "buffer", "env", "q_optimizer", "actor_optimizer", "a_optimizer",
                             "global_step", "num_updates"))


@pytest.mark.parametrize("where", ["mid-episode", "mid-burst"])
def test_a_ctrl_c_in_the_sim_keeps_the_last_episode_and_resumes_exactly(trained, tmp_path, where):
    """Ctrl-C (or SIGTERM, as a session's end sends) 5 steps into episode 3, or at the third
    update of the first burst (after episode 2): the checkpoint of the last whole episode (2,
    or 1) stays, nothing of the cut episode is logged, and the resume gives the uninterrupted
    run bit for bit (the cut episode used to be logged as a short one and saved, and the
    updates cut short came one episode late)."""
    _, run_dir, out = trained
    lens = [n for _, _, n, _ in episodes(out)]
    assert lens[2] > 5 and sum(lens[:2]) > WARMUP  # the first burst comes after episode 2
    target, call, k = (("envs.mdp:ResetFreeEnv.step", sum(lens[:2]) + 5, 2)
                       if where == "mid-episode" else ("sac:ReplayBuffer.sample", 3, 1))
    p1 = interrupt_at("sac.py", tmp_path, target, call, "--total-episodes", "4", *TINY)
    assert p1.returncode == 130, p1.stderr
    assert f"resumes exactly from the checkpoint of episode {k}" in p1.stderr
    assert "Traceback" not in p1.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    assert load(path)["episode"] == k and episodes(p1.stdout) == episodes(out)[:k]
    assert len(glob.glob(os.path.join(os.path.dirname(path), "paths", "*.npy"))) == k
    assert_resume_completes(run, tmp_path, path, p1.stdout, out, run_dir,
                            ("actor", "qf1", "qf2", "log_alpha", "buffer", "env",
                             "actor_optimizer", "global_step", "num_updates", "rng"))


def test_hard_target_update_copies_the_critics(tmp_path):
    p = run(tmp_path, "--total-episodes", "3", "--tau", "1", "--residual", *TINY)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["num_updates"] > 0 and ck["args"]["residual"]
    for name in ("qf1", "qf2"):  # tau = 1: the target is the critic after its last update
        for k, v in ck[name].items():
            assert torch.equal(v, ck[f"{name}_target"][k])
    a = ck["buffer"]["actions"].numpy()  # residual actions live in +-[2, 0.4189]
    assert (np.abs(a) <= [2.0, 0.4189 + 1e-6]).all() and (a[:, 0] < -1.0).any()


def test_eval_is_deterministic_and_learns_nothing(trained, tmp_path):
    _, run_dir, _ = trained
    path = os.path.join(run_dir, "checkpoint.pt")
    before = open(path, "rb").read()

    def mean_return():
        p = run(tmp_path, "--eval-checkpoint", path, "--eval-episodes", "2",
                "--env.max-episode-steps", "20")
        assert p.returncode == 0, p.stderr
        assert len(re.findall(r"^eval episode \d/2 return", p.stdout, re.M)) == 2
        return float(re.search(r"eval mean return (-?[\d.]+)", p.stdout).group(1))

    assert mean_return() == mean_return()  # the mean action, a seeded env
    assert open(path, "rb").read() == before
    eval_dir = tmp_path / "runs" / f"{os.path.basename(run_dir)}_eval"
    logged = [v for _, v in scalars(str(eval_dir), "eval/episodic_return")]
    assert len(logged) == 4 and logged[:2] == logged[2:]  # two evaluations, one folder


def test_ctrl_c_saves_and_stops(tmp_path):
    proc, out, err = interrupt_after("sac.py", tmp_path, 3, *TINY)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["episode"] >= 3 and ck["global_step"] == ck["buffer"]["size"]
    assert ck["episode"] == 3 + len(lengths(out))  # the interrupted episode was recorded too


def test_bad_input_gives_one_line(tmp_path, trained):
    torch.save({"algo": "ppo", "obs_dim": 75, "act_dim": 2}, tmp_path / "ppo.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    ck = os.path.join(trained[1], "checkpoint.pt")
    cases = [
        (["--total-episodes", "0"], "--total-episodes must be >= 1"),
        (["--batch-size", "-3"], "--batch-size must be >= 1"),
        (["--learning-starts", "-1"], "--learning-starts must be >= 0"),
        (["--q-lr", "nan"], "--q-lr must be a positive number"),
        (["--tau", "0"], "--tau must be in (0, 1]"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
        (["--real", "--real-car.port", "/nonexistent/tty"], "/nonexistent/tty"),  # no such car
        (["--env.mu", "-1"], "--env.mu must be > 0"),
        (["--resume", "missing.pt"], "does not exist"),
        (["--eval-checkpoint", "ppo.pt"], "ppo checkpoint, not a sac one"),
        (["--eval-checkpoint", "junk.pt"], "junk.pt is not a checkpoint of this project"),
        (["--eval-checkpoint", ck, "--env.history", "2"], "observation/action size 75/2"),
        (["--resume", ck, "--eval-checkpoint", ck], "--resume and --eval-checkpoint exclude each other"),
    ]
    env = {**os.environ, "PYTHONPATH": REPO}
    procs = [subprocess.Popen([sys.executable, os.path.join(REPO, "sac.py"), *a], cwd=tmp_path,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for a, _ in cases]
    for (a, msg), proc in zip(cases, procs):
        _, err = proc.communicate(timeout=120)
        assert proc.returncode != 0, a
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], (a, err)
    assert not os.path.exists(tmp_path / "runs")  # nothing was started


# ------------------------------------------------------------------ the update rules, one by one
# Tiny hand-made batches: critics of constant output (all weights 0, output bias c) give targets
# that can be computed by hand; the actor's noise is replayed with the same torch seed.
def const_q(c, obs_dim=3):
    q = sac.SoftQNetwork(obs_dim, 2, 8)
    with torch.no_grad():
        for p in q.parameters():
            p.zero_()
        q.fc3.bias.fill_(c)
    return q


def small_actor(seed=0, obs_dim=3):
    torch.manual_seed(seed)
    return sac.Actor(obs_dim, 2, 16, np.array([-1.0, -0.4189]), np.array([3.0, 0.4189]))


def log_pi_at(actor, obs, seed):
    torch.manual_seed(seed)
    with torch.no_grad():
        return actor.get_action(obs)[1]


@pytest.mark.parametrize("c1, c2", [(5.0, 3.0), (3.0, 5.0)])  # either critic the smaller
def test_td_target_collisions_end_the_mdp_and_truncations_bootstrap(c1, c2):
    actor = small_actor()
    next_obs = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]])
    rewards = torch.tensor([[1.0], [1.0], [-2.0]])
    terminated = torch.tensor([[1.0], [0.0], [1.0]])  # row 1: a truncation (stored not terminated)
    alpha, gamma, q1, q2 = 0.5, 0.9, const_q(c1), const_q(c2)
    torch.manual_seed(7)
    target = sac.td_target(actor, q1, q2, next_obs, rewards, terminated, alpha, gamma)
    log_pi = log_pi_at(actor, next_obs, 7)  # the same a' ~ pi(s') as inside td_target
    assert not target.requires_grad and target.shape == (3, 1)
    assert target[0, 0].item() == 1.0 and target[2, 0].item() == -2.0  # the reward alone
    # r + gamma (min(5, 3) - alpha log pi(a'|s'))
    expected = 1.0 + 0.9 * (3.0 - 0.5 * log_pi[1, 0].item())
    assert target[1, 0].item() == pytest.approx(expected, rel=1e-6)
    assert abs(log_pi[1, 0].item()) > 0.1  # the entropy term is really in there


def test_critic_loss_is_the_sum_of_both_mean_squared_td_errors():
    obs, actions = torch.zeros(2, 3), torch.zeros(2, 2)
    target = torch.tensor([[1.0], [3.0]])
    q1, q2 = const_q(2.0), const_q(4.0)
    loss, (v1, v2, l1, l2) = sac.critic_loss(q1, q2, obs, actions, target)
    assert l1.item() == pytest.approx(1.0)  # ((2-1)^2 + (2-3)^2) / 2
    assert l2.item() == pytest.approx(5.0)  # ((4-1)^2 + (4-3)^2) / 2
    assert loss.item() == pytest.approx(6.0)
    assert v1.tolist() == [[2.0], [2.0]] and v2.tolist() == [[4.0], [4.0]]
    opt = torch.optim.SGD(list(q1.parameters()) + list(q2.parameters()), lr=0.1)
    opt.zero_grad()
    loss.backward()
    opt.step()  # both output biases move towards the mean target 2
    assert q1.fc3.bias.item() == pytest.approx(2.0) and q2.fc3.bias.item() == pytest.approx(3.6)


@pytest.mark.parametrize("c1, c2", [(5.0, 3.0), (3.0, 5.0)])
def test_policy_loss_value_uses_the_smaller_critic_and_alpha(c1, c2):
    actor, obs, q1, q2 = small_actor(), torch.rand(4, 3), const_q(c1), const_q(c2)
    torch.manual_seed(3)
    loss, log_pi = sac.policy_loss(actor, q1, q2, obs, 0.5)
    ref = log_pi_at(actor, obs, 3)
    torch.testing.assert_close(log_pi.detach(), ref)
    assert loss.item() == pytest.approx(0.5 * ref.mean().item() - 3.0, rel=1e-6)


def actor_step(actor, qf1, qf2, obs, alpha, lr=1e-2):
    opt = torch.optim.SGD(actor.parameters(), lr=lr)
    torch.manual_seed(11)
    loss, _ = sac.policy_loss(actor, qf1, qf2, obs, alpha)
    opt.zero_grad()
    loss.backward()
    opt.step()


def q_and_log_pi(actor, qf1, qf2, obs):
    """min Q(s, a) and log pi(a|s) with the noise actor_step used."""
    torch.manual_seed(11)
    with torch.no_grad():
        a, log_pi, _ = actor.get_action(obs)
        return torch.min(qf1(obs, a), qf2(obs, a)).mean().item(), log_pi.mean().item()


def test_one_actor_step_raises_q_on_a_fixed_batch():
    torch.manual_seed(0)
    qf1, qf2 = sac.SoftQNetwork(3, 2, 16), sac.SoftQNetwork(3, 2, 16)
    actor, obs = small_actor(1), torch.rand(32, 3)
    before, _ = q_and_log_pi(actor, qf1, qf2, obs)
    actor_step(actor, qf1, qf2, obs, alpha=0.0)
    after, _ = q_and_log_pi(actor, qf1, qf2, obs)
    assert after > before + 1e-5


def test_one_actor_step_raises_the_entropy_when_q_is_flat():
    q = const_q(1.0)
    actor, obs = small_actor(2), torch.rand(32, 3)
    _, before = q_and_log_pi(actor, q, q, obs)
    actor_step(actor, q, q, obs, alpha=1.0)
    _, after = q_and_log_pi(actor, q, q, obs)
    assert after < before - 1e-4  # lower log-probability: more entropy


@pytest.mark.parametrize("log_pi, grows", [(3.0, True), (0.0, False)])
def test_temperature_moves_towards_the_target_entropy(log_pi, grows):
    # target entropy -|A| = -2; entropy -E[log pi] = -3 is below it (alpha must grow),
    # entropy 0 is above it (alpha must shrink)
    log_alpha = torch.tensor([np.log(2.0)], dtype=torch.float32, requires_grad=True)
    lp = torch.full((5, 1), log_pi, requires_grad=True)
    loss = sac.temperature_loss(log_alpha, lp, -2.0)
    assert loss.item() == pytest.approx(-2.0 * (log_pi - 2.0), rel=1e-6)  # -alpha (log pi + H)
    loss.backward()
    assert lp.grad is None  # the temperature loss does not train the actor
    opt = torch.optim.SGD([log_alpha], lr=0.1)
    opt.step()
    assert (log_alpha.item() > np.log(2.0)) == grows and log_alpha.item() != pytest.approx(np.log(2.0))


def test_polyak_update_moves_the_targets_by_tau():
    target, online = [torch.zeros(3), torch.full((2,), 4.0)], [torch.full((3,), 10.0), torch.zeros(2)]
    sac.polyak_update(target, online, 0.1)
    assert target[0].tolist() == pytest.approx([1.0] * 3) and target[1].tolist() == pytest.approx([3.6] * 2)
    assert online[0].tolist() == [10.0] * 3  # the online network is untouched
