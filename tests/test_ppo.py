"""End-to-end runs of ppo.py with a tiny budget (20-step episodes, 30-step rollouts), plus the
pieces that can be checked exactly (GAE with bootstrapping, the action mapping)."""
from __future__ import annotations

import copy
import glob
import os
import random
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
from script_runs import (assert_resume_completes, assert_same_tensors, episodes,  # noqa: E402
                         interrupt_after, interrupt_at, kill_after_first_checkpoint, lengths,
                         load, run_script, scalars, software_steps, train)
import envs  # noqa: E402
import ppo  # noqa: E402

TINY = ["--env.max-episode-steps", "20", "--num-steps", "30", "--minibatch-size", "16",
        "--update-epochs", "2", "--threads", "1"]


def fresh_init(seed=1):
    """The script seeds random/numpy/torch, builds the envs (numpy only), then the Agent;
    with --threads 1 (orthogonal init differs in the last bits between thread counts)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    init = ppo.Agent(ppo.obs_dim_of(envs.EnvConfig()), ppo.ACT_DIM).state_dict()
    torch.set_num_threads(threads)
    return init


def run(cwd, *args, timeout=120):
    return run_script("ppo.py", cwd, *args, timeout=timeout)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """4 episodes, rollouts of >= 30 steps: at least one update."""
    cwd = tmp_path_factory.mktemp("train")
    return (cwd, *train(run, cwd, "--total-episodes", "4", *TINY))


def test_training_updates_between_whole_episodes(trained):
    cwd, run_dir, out = trained
    ck = load(os.path.join(run_dir, "checkpoint.pt"))
    lens = lengths(out)
    assert len(lens) == 4 and ck["episode"] == 4 and ck["global_step"] == sum(lens)
    assert ck["algo"] == "ppo" and (ck["obs_dim"], ck["act_dim"]) == (75, 2)
    assert ck["updates"] >= 1
    init = fresh_init()
    changed = [k for k in init if not torch.equal(init[k], ck["agent"][k])]
    assert "actor_logstd" in changed and any(k.startswith("critic") for k in changed)
    # every update's batch is a run of whole consecutive episodes holding >= num_steps
    batches = [int(v) for _, v in scalars(run_dir, "losses/batch_size")]
    assert len(batches) == ck["updates"]
    sums, acc = [], 0
    for n in lens:
        acc += n
        if batches[len(sums):] and acc == batches[len(sums)]:
            sums.append(acc)
            acc = 0
    assert sums == batches and all(b >= 30 for b in batches)
    # the kept rollout holds the episodes since the last update, whole
    kept = [len(ep["rewards"]) for ep in ck["rollout"]]
    assert kept == (lens[len(lens) - len(kept):] if kept else [])
    # observation normaliser: one first observation per episode plus one per step
    assert ck["obs_rms"]["count"] == pytest.approx(4 + sum(lens), abs=1e-3)
    assert ck["return_rms"]["count"] == pytest.approx(sum(lens), abs=1e-3)
    for tag in ("charts/episodic_return", "charts/collisions", "charts/mean_speed",
                "charts/reset_steps", "charts/slow_share",
                "charts/speed_sign_changes", "charts/SPS", "charts/update_seconds", "losses/value_loss",
                "losses/policy_loss", "losses/approx_kl"):
        assert scalars(run_dir, tag), tag
    assert len(glob.glob(os.path.join(run_dir, "paths", "episode_*.npy"))) == 4


def test_gae_bootstraps_only_truncated_episodes():
    def ep(boot):
        return {"rewards": np.array([1.0, 1.0]), "values": np.array([0.0, 0.0]), "bootstrap": boot}
    adv, ret = ppo.gae([ep(2.0), ep(0.0)], gamma=0.5, lam=1.0)
    # truncated: deltas [1, 1 + 0.5 * 2]; collision: deltas [1, 1]; episodes do not leak
    np.testing.assert_allclose(adv, [2.0, 2.0, 1.5, 1.0])
    np.testing.assert_allclose(ret, adv)


def test_action_mapping_covers_the_env_box():
    for residual, centre in ((False, [1.0, 0.0]), (True, [0.0, 0.0])):
        env = envs.make(envs.EnvConfig(), residual=residual)
        c, h = ppo.action_map(env)
        np.testing.assert_allclose(c, centre, atol=1e-6)
        np.testing.assert_allclose(h, [2.0, 0.4189], atol=1e-6)
        np.testing.assert_allclose(c - h, env.action_space.low, atol=1e-6)
        np.testing.assert_allclose(c + h, env.action_space.high, atol=1e-6)


def test_a_resumed_sim_run_drives_on_exactly_as_an_uninterrupted_one(trained, tmp_path):
    """2 episodes (their rollout full, the update still owed) and a resume to 4 give the
    4-episode run bit for bit: the checkpoint carries the car, the base policy and the env's
    RNGs, and the resumed first observation is not fed to the normaliser twice."""
    _, run_dir, out = trained
    p = run(tmp_path, "--total-episodes", "2", *TINY)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    first = load(path)
    assert first["updates"] == 0 and sum(len(e["rewards"]) for e in first["rollout"]) >= 30
    assert_resume_completes(run, tmp_path, path, p.stdout, out, run_dir,
                            ("agent", "optimizer", "obs_rms", "return_rms", "rollout", "env",
                             "running", "global_step", "updates", "rng"))


def test_a_killed_sim_run_resumes_exactly_at_the_start_of_its_next_episode(tmp_path):
    """SIGKILL after the first checkpoint (a car reset and waiting at the start of its next
    episode, the rollout not full) and a resume give the uninterrupted run's episodes and
    normalisers bit for bit: the resumed first observation is not fed to the normaliser again."""
    args = [*TINY, "--num-steps", "100000"]
    (tmp_path / "killed").mkdir()
    path = kill_after_first_checkpoint("ppo.py", tmp_path / "killed", *args)
    ck = load(path)
    assert ck["running"] == [True] and ck["env"][0]["episode_steps"] == 0
    n = str(ck["episode"] + 2)  # wherever the kill landed (a loaded machine may be late)
    (tmp_path / "whole").mkdir()
    whole = run(tmp_path / "whole", "--total-episodes", n, *args)
    assert whole.returncode == 0, whole.stderr
    p = run(tmp_path / "killed", "--resume", path, "--total-episodes", n)
    assert p.returncode == 0, p.stderr
    assert episodes(p.stdout) == episodes(whole.stdout)[ck["episode"]:]
    (other,) = glob.glob(str(tmp_path / "whole" / "runs" / "*" / "checkpoint.pt"))
    a, b = load(path), load(other)
    for k in ("agent", "obs_rms", "return_rms", "rollout", "env", "global_step", "rng"):
        assert_same_tensors(a[k], b[k], k)


@pytest.mark.parametrize("where", ["mid-episode", "in the update"])
def test_a_ctrl_c_in_the_sim_keeps_the_last_episode_and_resumes_exactly(trained, tmp_path, where):
    """Ctrl-C (or SIGTERM, as a session's end sends) 5 steps into episode 2, or during the
    first update: the checkpoint of the last whole episode stays (1, or the one that filled
    the rollout) and the resume gives the uninterrupted run bit for bit (the checkpoint used to
    hold the car where it stopped, and the normaliser the cut episode's observations)."""
    _, run_dir, out = trained
    lens = [n for _, _, n, _ in episodes(out)]
    assert lens[1] > 5 and lens[0] < 30  # --num-steps 30: the first update after episode 2+
    target, call = (("envs.mdp:ResetFreeEnv.step", lens[0] + 5) if where == "mid-episode"
                    else ("ppo:ppo_update", 1))
    p1 = interrupt_at("ppo.py", tmp_path, target, call, "--total-episodes", "4", *TINY)
    assert p1.returncode == 130, p1.stderr
    assert "kept from the last finished episode" in p1.stderr and "Traceback" not in p1.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    k = load(path)["episode"]
    full = next(i for i, n in enumerate(np.cumsum(lens), 1) if n >= 30)
    assert k == (1 if where == "mid-episode" else full) and f"at episode {k}:" in p1.stderr
    assert episodes(p1.stdout) == episodes(out)[:k]
    assert_resume_completes(run, tmp_path, path, p1.stdout, out, run_dir,
                            ("agent", "optimizer", "obs_rms", "return_rms", "rollout", "env",
                             "global_step", "updates", "rng"))


def test_two_cars_resume_exactly_with_one_car_mid_episode(tmp_path):
    """Two cars out of step: car 1's episode ends (a collision, the rollout full: it waits for
    the update) while car 0 is 63 steps into its own; a Ctrl-C 4 steps later keeps that
    checkpoint, and the resume drives car 0's episode on from step 63 and gives the
    uninterrupted run bit for bit (the episode under way, its discounted return for the reward
    scale, which car waits). It used to drop that episode and start car 0 afresh with a
    reset-free reset."""
    args = ["--num-envs", "2", "--total-episodes", "6", *TINY, "--env.max-episode-steps", "80"]
    (tmp_path / "whole").mkdir()
    whole = run(tmp_path / "whole", *args)
    assert whole.returncode == 0, whole.stderr
    lens = [n for _, _, n, _ in episodes(whole.stdout)]
    assert lens[:3] == [80, 80, 63]  # seed 1: both cars' first episodes, then car 1 collides
    (tmp_path / "cut").mkdir()
    p1 = interrupt_at("ppo.py", tmp_path / "cut", "envs.mdp:ResetFreeEnv.step", 2 * 80 + 2 * 63 + 4,
                      *args)
    assert p1.returncode == 130, p1.stderr
    (path,) = glob.glob(str(tmp_path / "cut" / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["episode"] == 3 and "at episode 3:" in p1.stderr
    on, waits = ck["partial"]
    assert ck["running"] == [True, False] and waits is None and len(on["rewards"]) == 63
    assert ck["env"][0]["episode_steps"] == 63 and ck["reward_ret"][0] != 0.0
    (whole_dir,) = glob.glob(str(tmp_path / "whole" / "runs" / "*"))
    assert_resume_completes(run, tmp_path / "cut", path, p1.stdout, whole.stdout, whole_dir,
                            ("agent", "optimizer", "obs_rms", "return_rms", "rollout", "env",
                             "running", "partial", "reward_ret", "global_step", "updates",
                             "rng"), total="6")


def test_resume_continues_counters_rollout_and_normalisers(tmp_path):
    p = run(tmp_path, "--total-episodes", "1", *TINY, "--num-steps", "100000")
    assert p.returncode == 0, p.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    path = os.path.join(run_dir, "checkpoint.pt")
    first = load(path)
    # no update yet: the parameters are still the initial ones (this also checks fresh_init)
    assert first["updates"] == 0
    assert all(torch.equal(v, first["agent"][k]) for k, v in fresh_init().items())
    p2 = run(tmp_path, "--resume", path, "--total-episodes", "3")
    assert p2.returncode == 0, p2.stderr
    assert "resuming" in p2.stdout
    assert glob.glob(str(tmp_path / "runs" / "*")) == [run_dir]  # same run folder
    ck = load(path)
    lens = lengths(p.stdout) + lengths(p2.stdout)
    assert re.search(r"^episode 2/3", p2.stdout, re.M)
    assert ck["episode"] == 3 and ck["global_step"] == sum(lens)
    assert ck["args"]["num_steps"] == 100000  # hyperparameters come from the checkpoint
    assert software_steps(run_dir) == [0, first["global_step"]]  # each part's software
    assert [len(e["rewards"]) for e in ck["rollout"]] == lens
    for k in ("obs", "actions", "logprobs", "rewards"):
        assert torch.equal(ck["rollout"][0][k], first["rollout"][0][k])
    assert ck["obs_rms"]["count"] == pytest.approx(3 + sum(lens), abs=1e-3)
    # a truncation (20 steps) bootstraps from V(final obs), a collision does not
    kinds = set()
    for ep in ck["rollout"]:
        kinds.add(ep["terminated"])
        if ep["terminated"]:
            assert ep["bootstrap"] == 0.0
        else:
            assert len(ep["rewards"]) == 20 and ep["bootstrap"] != 0.0
    assert False in kinds  # seed 1 has a truncated episode among these three
    # nothing left to do: a clear error
    p3 = run(tmp_path, "--resume", path, "--total-episodes", "3")
    assert p3.returncode != 0 and p3.stderr.strip().startswith("error:")
    assert "raise --total-episodes" in p3.stderr


def test_eval_uses_the_saved_obs_normaliser(trained, tmp_path):
    _, run_dir, _ = trained
    path = os.path.join(run_dir, "checkpoint.pt")
    before = open(path, "rb").read()

    def mean_return(ckpt):
        p = run(tmp_path, "--eval-checkpoint", ckpt, "--eval-episodes", "2",
                "--env.max-episode-steps", "20")
        assert p.returncode == 0, p.stderr
        assert len(re.findall(r"^eval episode \d/2 return", p.stdout, re.M)) == 2
        return float(re.search(r"eval mean return (-?[\d.]+)", p.stdout).group(1))

    a, b = mean_return(path), mean_return(path)
    assert a == b  # deterministic policy, seeded env
    assert open(path, "rb").read() == before  # evaluation learns nothing, writes nothing
    assert glob.glob(str(tmp_path / "runs" / f"{os.path.basename(run_dir)}_eval" / "events.*"))
    ck = load(path)
    ck["obs_rms"]["mean"] = ck["obs_rms"]["mean"] + 3.0  # other statistics: other actions
    torch.save(ck, tmp_path / "shifted.pt")
    assert mean_return(str(tmp_path / "shifted.pt")) != a


def test_residual_with_two_cars(tmp_path):
    p = run(tmp_path, "--residual", "--num-envs", "2", "--total-episodes", "5", *TINY)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["episode"] == 5 and ck["updates"] >= 1 and ck["args"]["residual"]
    assert ck["global_step"] >= sum(lengths(p.stdout))  # the unfinished episode is dropped


@pytest.mark.parametrize("sigint_ignored", [False, True])
def test_ctrl_c_saves_and_stops(tmp_path, sigint_ignored):
    """Also when started in the background by a script (SIGINT ignored), as sac.py and
    tdmpc2.py, which install their own handlers, are."""
    proc, _, err = interrupt_after("ppo.py", tmp_path, 2, *TINY, sigint_ignored=sigint_ignored)
    assert proc.returncode == 130
    assert "interrupted" in err and "--resume" in err
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    assert load(path)["episode"] >= 2


def test_bad_input_gives_one_line(tmp_path):
    torch.save({"algo": "sac", "obs_dim": 75, "act_dim": 2}, tmp_path / "sac.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    cases = [
        (["--total-episodes", "0"], "--total-episodes must be >= 1"),
        (["--num-envs", "0"], "--num-envs must be >= 1"),
        (["--real", "--num-envs", "2"], "--num-envs must be 1"),
        (["--real", "--real-car.port", "/nonexistent/tty"], "/nonexistent/tty"),
        (["--resume", "missing.pt"], "does not exist"),
        (["--eval-checkpoint", "sac.pt"], "sac checkpoint, not a ppo one"),
        (["--eval-checkpoint", "junk.pt"], "junk.pt is not a checkpoint of this project"),
        (["--env.mu", "-1"], "--env.mu must be > 0"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
    ]
    env = {**os.environ, "PYTHONPATH": REPO}
    procs = [subprocess.Popen([sys.executable, os.path.join(REPO, "ppo.py"), *a], cwd=tmp_path,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for a, _ in cases]
    for (a, msg), proc in zip(cases, procs):
        out, err = proc.communicate(timeout=120)
        assert proc.returncode != 0, a
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], (a, err)
    assert not os.path.exists(tmp_path / "runs")  # nothing was started


def test_checkpoint_of_another_size_is_refused(trained, tmp_path):
    path = os.path.join(trained[1], "checkpoint.pt")
    p = run(tmp_path, "--eval-checkpoint", path, "--env.history", "2")
    assert p.returncode != 0
    assert p.stderr.strip().startswith("error:") and "observation/action size 75/2" in p.stderr


# ------------------------------------------------------------------ the update rules, one by one
def test_gae_with_lambda_below_one_by_hand():
    # a collision after 3 steps (bootstrap 0), then a truncated episode (bootstrap V = 3)
    collision = {"rewards": np.array([1.0, 0.0, 2.0]), "values": np.array([0.5, 1.0, 0.5]),
                 "bootstrap": 0.0}
    truncated = {"rewards": np.array([1.0, 1.0]), "values": np.array([2.0, 1.0]), "bootstrap": 3.0}
    adv, ret = ppo.gae([collision, truncated], gamma=0.9, lam=0.5)
    # deltas r + 0.9 V' - V: [1.4, -0.55, 1.5] (V' = 0 after the collision), [-0.1, 2.7];
    # A_t = delta_t + 0.9 * 0.5 * A_{t+1} within each episode
    np.testing.assert_allclose(adv, [1.45625, 0.125, 1.5, 1.115, 2.7], rtol=1e-12)
    np.testing.assert_allclose(ret, [1.95625, 1.125, 2.0, 3.115, 3.7], rtol=1e-12)


def constant_value_agent(v):
    agent = ppo.Agent(3, 2, 8)
    with torch.no_grad():
        agent.critic[-1].weight.zero_()
        agent.critic[-1].bias.fill_(v)
    return agent


def test_collisions_never_bootstrap_and_truncations_do():
    agent = constant_value_agent(4.5)
    assert ppo.episode_bootstrap(agent, np.ones(3, np.float32), True, "cpu") == 0.0
    assert ppo.episode_bootstrap(agent, np.ones(3, np.float32), False, "cpu") == pytest.approx(4.5)


def test_clipped_surrogate_by_hand_and_no_gradient_beyond_the_clip():
    ratio = torch.tensor([1.5, 1.1, 0.5, 1.3], requires_grad=True)
    adv = torch.tensor([2.0, 1.0, -1.0, -1.0])
    loss = ppo.clipped_surrogate(ratio, adv, 0.2)
    # -min(r A, clip(r) A): -2.4 (capped at 1 + eps), -1.1, 0.8 (capped at 1 - eps), 1.3
    # (a bad action made more likely is not capped: the pessimistic bound)
    assert loss.item() == pytest.approx((-2.4 - 1.1 + 0.8 + 1.3) / 4)
    loss.backward()
    np.testing.assert_allclose(ratio.grad.numpy(), [0.0, -0.25, 0.0, 0.25])


@pytest.mark.parametrize("clip, expected", [(True, 0.5 * (7.84 + 2.25) / 2),
                                            (False, 0.5 * (1.0 + 2.25) / 2)])
def test_value_loss_by_hand(clip, expected):
    new, old, ret = torch.tensor([2.0, -1.0]), torch.zeros(2), torch.tensor([3.0, 0.5])
    # clipped: V kept within old +- 0.2 -> [0.2, -0.2]; per element the larger squared error:
    # max(1, 2.8^2) = 7.84 and max(1.5^2, 0.7^2) = 2.25
    assert ppo.value_loss(new, old, ret, 0.2, clip).item() == pytest.approx(expected)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_one_surrogate_step_follows_the_sign_of_the_advantage(sign):
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    obs, actions = torch.rand(4, 3), torch.rand(4, 2)
    with torch.no_grad():
        _, old, _, _ = agent.get_action_and_value(obs, actions)
    opt = torch.optim.SGD(agent.parameters(), lr=0.05)
    _, new, _, _ = agent.get_action_and_value(obs, actions)
    loss = ppo.clipped_surrogate((new - old).exp(), torch.full((4,), sign), 0.2)
    opt.zero_grad()
    loss.backward()
    opt.step()
    with torch.no_grad():
        _, after, _, _ = agent.get_action_and_value(obs, actions)
    assert ((after - old) * sign > 1e-4).all()  # every action more likely if A > 0, less if A < 0


def test_ppo_update_makes_the_better_action_more_likely():
    # one state, two actions; the first earns 1, the second 0 (gamma 0: A = r - V)
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    obs = np.zeros((8, 3), np.float32)
    actions = np.tile(np.array([[0.5, 0.0], [-0.5, 0.0]], np.float32), (4, 1))
    with torch.no_grad():
        _, logp, _, value = agent.get_action_and_value(torch.as_tensor(obs), torch.as_tensor(actions))
    rollout = [{"obs": obs, "actions": actions, "logprobs": logp.numpy(),
                "values": value[:, 0].numpy(), "rewards": np.tile([1.0, 0.0], 4).astype(np.float32),
                "bootstrap": 0.0}]
    args = ppo.Args(gamma=0.0, gae_lambda=0.95, minibatch_size=8, update_epochs=3)
    ppo.ppo_update(agent, torch.optim.Adam(agent.parameters(), lr=1e-2), rollout, args, "cpu")
    with torch.no_grad():
        _, after, _, _ = agent.get_action_and_value(torch.as_tensor(obs[:2]), torch.as_tensor(actions[:2]))
    # (the std may shrink and raise both: the good one gains on the bad one, the mean moves to it)
    assert (after[0] - after[1]) - (logp[0] - logp[1]) > 1e-2
    with torch.no_grad():
        assert agent.actor_mean(torch.zeros(1, 3))[0, 0] > 0.01


def test_ppo_update_and_bootstrap_build_their_tensors_on_the_given_device(monkeypatch):
    """Every tensor ppo_update and episode_bootstrap make from numpy is float32, like the
    network (GAE computes in float64), and is made on the device they are given (checked where
    it is made: the tests run on a CPU, where no device is the same as the CPU, but --cuda is
    not)."""
    made = []
    as_tensor = torch.as_tensor

    def recording(data, *a, **kw):
        out = as_tensor(data, *a, **kw)
        if sys._getframe(1).f_globals.get("__name__") == "ppo":
            made.append((kw.get("device"), out.dtype))
        return out

    torch.manual_seed(0)
    agent = constant_value_agent(1.0)
    obs = np.random.default_rng(0).random((4, 3), np.float32)
    rollout = [{"obs": obs, "actions": np.zeros((4, 2), np.float32),
                "logprobs": np.zeros(4, np.float32), "values": np.ones(4, np.float32),
                "rewards": np.ones(4, np.float32), "bootstrap": 0.0}]
    device = torch.device("cpu")
    monkeypatch.setattr(torch, "as_tensor", recording)
    ppo.ppo_update(agent, torch.optim.Adam(agent.parameters()), rollout,
                   ppo.Args(minibatch_size=4, update_epochs=1), device)
    # obs, actions, log-probs, values, advantages, returns
    assert made == [(device, torch.float32)] * 6
    ppo.episode_bootstrap(agent, obs[0], False, device)
    assert made == [(device, torch.float32)] * 7


def cleanrl_update_written_out(agent, optimizer, rollout, args):
    """CleanRL's PPO update, step by step (the reference for ppo_update): epochs of shuffled
    minibatches (rollout // minibatch_size of them), advantages normalised per minibatch of
    more than one, the clipped surrogate - ent_coef entropy + vf_coef value loss, the gradient
    clipped to max_grad_norm, an early stop once the approximate KL exceeds target_kl; the
    statistics of the last minibatch."""
    cat = lambda k: torch.as_tensor(np.concatenate([ep[k] for ep in rollout]))  # noqa: E731
    obs, act, old_logp, old_v = cat("obs"), cat("actions"), cat("logprobs"), cat("values")
    adv, ret = ppo.gae(rollout, args.gamma, args.gae_lambda)
    adv, ret = torch.tensor(adv, dtype=torch.float32), torch.tensor(ret, dtype=torch.float32)
    n, fracs = len(obs), []
    for _ in range(args.update_epochs):
        for mb in np.array_split(np.random.permutation(n), max(1, n // args.minibatch_size)):
            _, logp, ent, v = agent.get_action_and_value(obs[mb], act[mb])
            ratio = (logp - old_logp[mb]).exp()
            a = adv[mb]
            if args.norm_adv and len(mb) > 1:
                a = (a - a.mean()) / (a.std() + 1e-8)
            pg = ppo.clipped_surrogate(ratio, a, args.clip_coef)
            vl = ppo.value_loss(v[:, 0], old_v[mb], ret[mb], args.clip_coef, args.clip_vloss)
            optimizer.zero_grad()
            (pg - args.ent_coef * ent.mean() + args.vf_coef * vl).backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                log_r = logp - old_logp[mb]
                kl, old_kl = ((ratio - 1) - log_r).mean(), (-log_r).mean()
                fracs.append(((ratio - 1).abs() > args.clip_coef).float().mean().item())
        if args.target_kl is not None and kl > args.target_kl:
            break
    y, y_hat = ret.numpy(), old_v.numpy()
    return {"value_loss": vl.item(), "policy_loss": pg.item(), "entropy": ent.mean().item(),
            "old_approx_kl": old_kl.item(), "approx_kl": kl.item(), "clipfrac": np.mean(fracs),
            "explained_variance": np.nan if np.var(y) == 0 else 1 - np.var(y - y_hat) / np.var(y),
            "batch_size": n, "std": agent.actor_logstd.exp().mean().item()}


def random_rollout(lengths, seed, constant_returns=False, tiny=False):
    rng = np.random.default_rng(seed)
    eps = []
    for T in lengths:
        rewards = rng.normal(size=T).astype(np.float32)
        values = rng.normal(size=T).astype(np.float32)
        if constant_returns:  # gamma 0: returns = rewards, all 1; values varied
            rewards[:] = 1.0
        if tiny:  # gamma 0, V = 0: advantages 0 and 1e-8, their std below the 1e-8 guard
            rewards[:], values[:] = [0.0, 1e-8], 0.0
        eps.append({"obs": rng.random((T, 3), np.float32),
                    "actions": rng.normal(size=(T, 2)).astype(np.float32),
                    "logprobs": rng.normal(-2.0, 0.3, T).astype(np.float32),
                    "values": values, "rewards": rewards, "bootstrap": float(rng.normal())})
    return eps


@pytest.mark.parametrize("case", [
    # minibatches of 3 and 2 (5 // 2), entropy bonus, gradient clip acting, clipped value loss
    dict(lengths=[3, 2], args=dict(minibatch_size=2, update_epochs=3, ent_coef=0.05,
                                   vf_coef=0.5, max_grad_norm=0.1, clip_coef=0.05)),
    # minibatches of one (no normalisation), no value clip, no advantage normalisation flag off
    dict(lengths=[3], args=dict(minibatch_size=1, update_epochs=2, clip_vloss=False,
                                learning_rate=1e-2, max_grad_norm=10.0)),
    # a minibatch larger than the rollout: one minibatch; an early stop after the first epoch
    dict(lengths=[4], args=dict(minibatch_size=64, update_epochs=4, target_kl=1e-12,
                                norm_adv=False, ent_coef=0.1, vf_coef=2.0)),
    # constant returns (variance 0): no explained variance
    dict(lengths=[4], constant=True, args=dict(minibatch_size=2, update_epochs=1, gamma=0.0)),
    # advantages 1e-8 apart: normalised to -+0.29 (std + 1e-8), the signs kept
    dict(lengths=[2], tiny=True, args=dict(minibatch_size=2, update_epochs=1, gamma=0.0)),
])
def test_ppo_update_by_hand_matches_cleanrl_written_out(case):
    """ppo_update against the update written out, from the same weights and the same shuffles:
    the same weights after it and the same statistics."""
    args = ppo.Args(**{"learning_rate": 3e-2, **case["args"]})
    rollout = random_rollout(case["lengths"], 0, case.get("constant", False),
                             case.get("tiny", False))
    torch.manual_seed(0)
    agent = ppo.Agent(3, 2, 8)
    ref = ppo.Agent(3, 2, 8)
    ref.load_state_dict(agent.state_dict())
    init = copy.deepcopy(agent.state_dict())
    np.random.seed(1)
    got = ppo.ppo_update(agent, torch.optim.Adam(agent.parameters(), lr=args.learning_rate),
                         rollout, args, "cpu")
    np.random.seed(1)
    want = cleanrl_update_written_out(ref, torch.optim.Adam(ref.parameters(),
                                                            lr=args.learning_rate), rollout, args)
    assert set(got) == set(want)
    for k in want:
        if np.isnan(want[k]):
            assert np.isnan(got[k]), k
        else:
            assert got[k] == pytest.approx(want[k], rel=1e-5, abs=1e-7), k
    for (name, p), q in zip(agent.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, msg=name)
    # the actor moved (the critic may not: where the clipped value error is the larger one,
    # it has no gradient)
    assert all(not torch.equal(init[k], v) for k, v in agent.state_dict().items()
               if k.startswith("actor_mean") and k.endswith("weight"))


@pytest.mark.parametrize("clip, expected", [(True, 0.5 * 1.69), (False, 0.5 * 0.25)])
def test_value_loss_by_hand_clips_below_a_nonzero_old_value(clip, expected):
    # V = 1 fell from old V = 2 towards R = 0.5: kept at 2 - 0.2 = 1.8, error 1.3^2 = 1.69, the
    # larger; unclipped 0.5^2
    new, old, ret = torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([0.5])
    assert ppo.value_loss(new, old, ret, 0.2, clip).item() == pytest.approx(expected)
