"""tdmpc2.py: the exact pieces (symlog / two-hot, SimNorm, Mish, the batched Q ensemble, the
episode buffer), the planner on a world model of known reward, and end-to-end runs with a tiny
model (20-step episodes, 40 warm-up steps) that really update."""
from __future__ import annotations

import copy
import glob
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
from script_runs import (assert_resume_completes, assert_same_tensors, episodes,  # noqa: E402
                         interrupt_after, interrupt_at, kill_after_first_checkpoint, lengths,
                         load, run_script, scalars, software_steps, train)
import tdmpc2  # noqa: E402

torch.set_num_threads(1)  # the in-process checks: two threads only spin on a shared machine

TINY = ["--model-size", "1", "--enc-dim", "32", "--mlp-dim", "32", "--latent-dim", "16",
        "--num-samples", "32", "--num-elites", "8", "--num-pi-trajs", "4", "--batch-size", "16",
        "--seed-steps", "40", "--env.max-episode-steps", "20", "--threads", "1"]


def run(cwd, *args, timeout=180):
    return run_script("tdmpc2.py", cwd, *args, timeout=timeout)


def small_args(**kw) -> tdmpc2.Args:
    a = tdmpc2.Args(model_size=1, enc_dim=32, mlp_dim=32, latent_dim=16, **kw)
    tdmpc2.validate(a)
    return a


# --- exact pieces ---------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.floats(-2e4, 2e4, allow_nan=False))
def test_symlog_two_hot_round_trip(x):
    bins = torch.linspace(-10, 10, 101)
    t = torch.tensor([[x]], dtype=torch.float32)
    assert tdmpc2.symexp(tdmpc2.symlog(t)).item() == pytest.approx(x, rel=1e-5, abs=1e-5)
    p = tdmpc2.two_hot(t, bins)
    assert p.shape == (1, 101) and (p >= 0).all() and (p > 0).sum() <= 2
    assert p.sum().item() == pytest.approx(1.0, abs=1e-6)
    # the expected bin is symlog(x) (linear interpolation), so the decoder returns x
    assert (p * bins).sum().item() == pytest.approx(tdmpc2.symlog(t).item(), abs=1e-5)
    back = tdmpc2.two_hot_inv(torch.log(p.clamp_min(1e-30)), bins).item()
    assert back == pytest.approx(x, rel=1e-4, abs=1e-4)
    # the cross-entropy to the target is smallest at the target's own encoding
    ce = tdmpc2.soft_ce(torch.log(p.clamp_min(1e-30)), t, bins).item()
    other = tdmpc2.soft_ce(torch.log(tdmpc2.two_hot(t + 5.0, bins).clamp_min(1e-30)), t, bins)
    assert ce < other.item()


def test_two_hot_clamps_beyond_the_support():
    bins = torch.linspace(-10, 10, 101)
    big = torch.tensor([[1e6], [-1e6]])  # symlog(1e6) = 13.8 > 10: the edge bins
    p = tdmpc2.two_hot(big, bins)
    assert p[0, -1] == 1 and p[1, 0] == 1 and torch.allclose(p.sum(-1), torch.ones(2))


def test_simnorm_groups_sum_to_one():
    x = torch.randn(7, 64) * torch.tensor([0.1, 10.0, 1000.0, 1.0]).repeat_interleave(16)
    y = tdmpc2.SimNorm(8)(x)
    groups = y.view(7, 8, 8)
    assert torch.isfinite(y).all() and (y >= 0).all()
    torch.testing.assert_close(groups.sum(-1), torch.ones(7, 8))
    torch.testing.assert_close(groups, F.softmax(x.view(7, 8, 8), -1))


def test_mish_matches_torch_and_its_gradient():
    x = torch.linspace(-60, 60, 2001, dtype=torch.float64)
    torch.testing.assert_close(tdmpc2.mish(x), F.mish(x))
    xg = (torch.randn(50, dtype=torch.float64) * 4).requires_grad_()
    assert torch.autograd.gradcheck(tdmpc2.mish, (xg,))


def test_q_ensemble_is_the_heads_evaluated_one_by_one():
    torch.manual_seed(0)
    q = tdmpc2.QEnsemble(num_q=5, in_dim=6, hidden=8, out_dim=3, dropout=0.0)
    for p in q.parameters():  # non-trivial LayerNorm and last-layer parameters
        p.data.normal_()
    x = torch.randn(4, 6)
    out = q(x)
    for e in range(5):
        h = x
        for i in range(3):
            h = h @ q.weight[i][e] + q.bias[i][e]
            if i < 2:
                h = F.mish(F.layer_norm(h, (8,)) * q.ln_weight[i][e] + q.ln_bias[i][e])
        torch.testing.assert_close(out[e], h)
    heads = torch.tensor([3, 1])
    torch.testing.assert_close(q(x, heads), out[heads])


def test_running_scale_is_the_polyak_averaged_percentile_range():
    x = torch.randn(256, 1) * 30
    s = tdmpc2.RunningScale(tau=0.01, device="cpu")
    s.update(x)
    lo, hi = torch.quantile(x, torch.tensor([0.05, 0.95]))
    assert s.value.item() == pytest.approx(0.99 + 0.01 * (hi - lo).item(), rel=1e-5)
    s.update(torch.zeros(256, 1))  # a range below 1 counts as 1
    assert s.value.item() == pytest.approx(0.99 * (0.99 + 0.01 * (hi - lo).item()) + 0.01)


def test_world_model_sizes_and_zero_initialised_heads():
    a = tdmpc2.Args()  # the 5M default
    tdmpc2.validate(a)
    m = tdmpc2.WorldModel(75, 2, a)
    learnable = sum(p.numel() for p in m.parameters() if p.requires_grad)
    assert 5.0e6 < learnable < 5.6e6  # 4.96M official (no termination head) + 0.53M for it
    assert not any(p.requires_grad for p in m.target_qs.parameters())
    z = m.encode(torch.rand(9, 75))
    torch.testing.assert_close(z.view(9, -1, 8).sum(-1), torch.ones(9, 64))
    act = torch.rand(9, 2) * 2 - 1
    # zero-initialised last layers: uniform bins, i.e. reward and values 0
    assert torch.all(m.reward(z, act) == 0) and torch.all(m.q(z, act, "all") == 0)
    assert m.q(z, act, "all").shape == (5, 9, 101)
    assert m.q(z, act, "avg").abs().max() < 1e-6


def test_buffer_samples_never_cross_an_episode_boundary():
    np.random.seed(0)
    buf = tdmpc2.EpisodeBuffer(capacity=62, horizon=3, obs_dim=2, act_dim=1)
    for ep, T in enumerate([10, 2, 25, 7, 30]):  # the 2-step episode is too short to sample
        obs = np.stack([np.full(T + 1, ep), np.arange(T + 1)], 1)
        buf.add(obs, np.arange(T)[:, None] + 1, np.arange(T) + 1.0, np.r_[np.zeros(T - 1), 1])
    assert buf.lengths == [26, 8, 31] and buf.steps == 62  # the oldest dropped whole
    obs, act, rew, term = buf.sample(4000, "cpu")
    assert obs.shape == (4, 4000, 2) and act.shape == (3, 4000, 1) and term.shape == (3, 4000, 1)
    ep, i = obs[..., 0], obs[..., 1]
    assert torch.all(ep == ep[0]) and torch.all(i[1:] - i[:-1] == 1)
    assert set(ep[0].tolist()) == {2.0, 3.0, 4.0}
    # entry i holds the action/reward of the transition into obs_i; termination only at the end
    torch.testing.assert_close(act[..., 0], i[1:])
    torch.testing.assert_close(rew[..., 0], i[1:])
    last = {2: 25, 3: 7, 4: 30}
    torch.testing.assert_close(term[..., 0], (i[1:] == torch.tensor(
        [last[int(e)] for e in ep[0]])).float())


# --- the update, as the official code computes it ------------------------------------------
def test_policy_entropy_term_is_the_official_scaled_entropy():
    """The policy loss's entropy term: minus the action size (2) times the Gaussian
    log-probability of the pre-squash sample, without the tanh correction."""
    torch.manual_seed(0)
    m = tdmpc2.WorldModel(75, 2, small_args())
    last = m.pi_head[-1]  # known outputs: mean (0.3, -0.5), raw log-std (0, 0.4)
    torch.nn.init.zeros_(last.weight)
    last.bias.data = torch.tensor([0.3, -0.5, 0.0, 0.4])
    z = m.encode(torch.rand(6, 75))
    torch.manual_seed(1)
    eps = torch.randn(6, 2).double()  # the noise m.pi draws after the same seed
    torch.manual_seed(1)
    action, mean_action, entropy = m.pi(z)
    # log std squashed into [-10, 2]: -10 + 6 (tanh(raw) + 1)
    log_std = torch.tensor([-10 + 6 * (np.tanh(0.0) + 1), -10 + 6 * (np.tanh(0.4) + 1)],
                           dtype=torch.float64)
    mean = torch.tensor([0.3, -0.5], dtype=torch.float64)
    log_n = (-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1, keepdim=True)
    torch.testing.assert_close(entropy.double(), -2 * log_n, rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(action.double(), torch.tanh(mean + eps * log_std.exp()))
    torch.testing.assert_close(mean_action.double(), torch.tanh(mean).expand(6, 2))
    # the tanh correction would change it by sum log(1 - a^2): -0.24 to -0.42 here
    assert (torch.log(1 - action.pow(2)).sum(-1) < -0.2).all()


def test_world_model_gradient_norm_and_clip_see_only_its_own_gradients():
    """After two updates the logged (and clipped) world-model gradient norm is the norm of the
    world-model loss's own gradients, computed separately on a copy; a leftover of the policy's
    gradients would show (entropy coefficient 1: the policy's gradients are large; clip 1: the
    clip acts)."""
    torch.manual_seed(0)
    agent = tdmpc2.TDMPC2(75, 2, small_args(entropy_coef=1.0, grad_clip_norm=1.0),
                          torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    H, B = 3, 16
    batch = (torch.rand(H + 1, B, 75, generator=g), torch.rand(H, B, 2, generator=g) * 2 - 1,
             torch.randn(H, B, 1, generator=g), (torch.rand(H, B, 1, generator=g) < 0.2).float())
    agent.update(batch)
    ref = copy.deepcopy(agent)
    for p in ref.model.parameters():
        p.grad = None
    rng = torch.get_rng_state()
    ref.world_model_loss(batch)[0].backward()  # the same random draws as the update below
    own = {n: p.grad for n, p in ref.model.named_parameters() if p.grad is not None}
    assert not any(n.startswith("pi_head") for n in own)
    own_norm = torch.sqrt(sum(v.pow(2).sum() for v in own.values())).item()
    assert own_norm > 2  # so the clip at 1 acts
    torch.set_rng_state(rng)
    metrics = agent.update(batch)
    assert metrics["grad_norm"].item() == pytest.approx(own_norm, rel=1e-5)
    scale = 1.0 / (own_norm + 1e-6)  # clip_grad_norm_'s factor
    for n, p in agent.model.named_parameters():  # the world model's clipped gradients
        if n in own:
            torch.testing.assert_close(p.grad, own[n] * scale, rtol=1e-4, atol=1e-9)
    assert all(p.grad is None for p in agent.model.pi_head.parameters())


# --- the update rules, one by one, on hand-made batches and stub models -----------------------
# Each test replaces the world model's networks by small functions of known output (or sets the
# Q heads to constants), so that the rule's arithmetic can be checked by hand: the TD target,
# the head reduction of the Q ensemble, the world-model losses, the policy prior's loss and the
# planner's scoring of trajectories with predicted terminations.
def rule_agent(**kw):
    torch.manual_seed(0)
    return tdmpc2.TDMPC2(75, 2, small_args(**kw), torch.device("cpu"))


def value_logits(v, bins):
    """Logits whose two-hot decoding is v (..., 1) -> (..., bins)."""
    return torch.log(tdmpc2.two_hot(v, bins).clamp_min(1e-30))


def test_td_target_rule_terminal_is_its_reward_alone_others_bootstrap():
    """r + gamma (1 - terminated) Q'_min(z', a'), a' the prior's *sampled* action, Q' the
    target ensemble's min of two heads: a collision's target is its reward alone, a
    truncation (stored as not terminated) bootstraps."""
    agent = rule_agent(discount=0.9)
    m = agent.model

    def q(z, a, kind="all", target=False, detach=False):
        assert (kind, target, detach) == ("min", True, False)
        return a.sum(-1, keepdim=True)  # Q'(z', a') = a'_1 + a'_2

    m.pi = lambda z: (z + 1.0, z - 5.0, torch.zeros(*z.shape[:-1], 1))  # (sample, mean, ent)
    m.q = q
    next_z = torch.tensor([[1.0, 2.0], [0.5, 0.5], [-1.0, 0.0]])  # a' = z' + 1: Q' = 5, 3, 1
    reward = torch.tensor([[1.0], [-2.0], [0.5]])
    terminated = torch.tensor([[0.0], [1.0], [0.0]])
    target = agent.td_target(next_z, reward, terminated)
    torch.testing.assert_close(target, torch.tensor([[1 + 0.9 * 5], [-2.0], [0.5 + 0.9 * 1]]))
    assert not target.requires_grad


def constant_q_heads(net, values, bins):
    """Every head e of the ensemble `net` outputs the value values[e], whatever its input."""
    with torch.no_grad():
        net.weight[-1].zero_()
        net.bias[-1].copy_(value_logits(torch.tensor(values)[:, None], bins)[:, None, :])


@pytest.mark.parametrize("num_q", [2, 3, 5])
def test_q_heads_rule_min_and_avg_of_two_random_heads_of_the_chosen_ensemble(num_q, monkeypatch):
    agent = rule_agent(num_q=num_q, dropout=0.0)
    m = agent.model
    online, target = [1.0, 2.0, 3.0, 4.0, 5.0][:num_q], [8.0, 6.0, 2.0, 9.0, 4.0][:num_q]
    constant_q_heads(m.qs, online, m.bins)
    constant_q_heads(m.target_qs, target, m.bins)
    z, a = torch.rand(2, 3, 16), torch.rand(2, 3, 2)  # (H, B, .): the lead shape is kept
    # 'all': every head's logits, online or target
    for net_values, tgt in ((online, False), (target, True)):
        logits = m.q(z, a, "all", target=tgt)
        assert logits.shape == (num_q, 2, 3, 101)
        values = tdmpc2.two_hot_inv(logits, m.bins)[:, 0, 0, 0]
        torch.testing.assert_close(values, torch.tensor(net_values), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(m.q(z, a), m.q(z, a, "all", target=False))  # the defaults
    # 'min' / 'avg': two heads drawn by randperm (here forced to heads 1 and 0; with three or
    # more heads a third, smaller one is left out)
    perm = {2: [1, 0], 3: [1, 0, 2], 5: [3, 1, 2, 0, 4]}[num_q]

    def fixed_perm(n, device=None):
        assert n == num_q and device == z.device  # drawn where the heads are (CUDA)
        return torch.tensor(perm)

    monkeypatch.setattr(torch, "randperm", fixed_perm)
    h0, h1 = perm[:2]
    for values, tgt in ((online, False), (target, True)):
        lo, mean = min(values[h0], values[h1]), (values[h0] + values[h1]) / 2
        got_min, got_avg = m.q(z, a, "min", target=tgt), m.q(z, a, "avg", target=tgt)
        assert got_min.shape == got_avg.shape == (2, 3, 1)
        torch.testing.assert_close(got_min, torch.full((2, 3, 1), lo), rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got_avg, torch.full((2, 3, 1), mean), rtol=1e-4, atol=1e-4)
    monkeypatch.undo()
    if num_q > 2:  # really random pairs: several different minima over repeated calls
        seen = {round(m.q(z[0, :1], a[0, :1], "min", target=True).item(), 2) for _ in range(60)}
        pair_mins = {min(x, y) for i, x in enumerate(target) for y in target[i + 1:]}
        assert len(seen) >= 2 and seen <= pair_mins, seen


def test_q_heads_rule_detach_keeps_the_gradient_of_the_action_only():
    """The policy loss asks Q with detach=True: the action gets a gradient, the heads none."""
    agent = rule_agent(dropout=0.0)
    m = agent.model
    for p in m.qs.parameters():
        p.data.normal_()
    z, a = torch.rand(4, 16), torch.rand(4, 2).requires_grad_()
    m.q(z, a, "avg", detach=True).sum().backward()
    assert a.grad.abs().sum() > 0 and all(p.grad is None for p in m.qs.parameters())
    m.q(z, a, "avg").sum().backward()
    assert all(p.grad is not None for p in m.qs.parameters())


def stub_world_model(m):
    """Networks of known output on a 2-d latent = the observation, 5 bins, 2 Q heads."""
    m.encode = lambda obs: obs.clone()
    m.next = lambda z, a: z + a
    m.reward = lambda z, a: torch.cat([z, a, z[..., :1] * a[..., 1:]], -1)
    m.termination = lambda z: z[..., :1] - z[..., 1:]
    m.pi = lambda z: (torch.tanh(z), -torch.tanh(z), torch.zeros(*z.shape[:-1], 1))

    def q(z, a, kind="all", target=False, detach=False):
        if kind == "all" and not target and not detach:
            base = torch.cat([a, z, a[..., :1] - z[..., 1:]], -1)
            return torch.stack([base, 2 * base + 1])
        assert (kind, target, detach) == ("min", True, False), (kind, target, detach)
        return (z * a).sum(-1, keepdim=True)

    m.q = q


def test_world_model_loss_rule_by_hand_on_a_stub_model():
    """Each part as the official code computes it, step by step and head by head: the latent
    consistency (rho^t MSE to the encoded next observation), the reward's soft cross-entropy to
    its two-hot, each Q head's soft cross-entropy to the TD target, the termination BCE of the
    latent reached; their weighted sum with (non-default, all different) coefficients."""
    H, B = 2, 3
    coefs = dict(consistency_coef=3.0, reward_coef=0.5, value_coef=0.25, termination_coef=2.0)
    agent = rule_agent(horizon=H, num_bins=5, vmin=-2.0, vmax=2.0, rho=0.5, discount=0.9, **coefs)
    m = agent.model
    stub_world_model(m)
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(H + 1, B, 2, generator=g), torch.randn(H, B, 2, generator=g) * 0.5
    reward = torch.randn(H, B, 1, generator=g) * 1.5
    terminated = torch.tensor([[[0.0], [0.0], [1.0]], [[0.0], [1.0], [0.0]]])
    total, parts, zs = agent.world_model_loss((obs, act, reward, terminated))

    bins = m.bins

    def ce(logits, target):  # soft cross-entropy to the two-hot of the target, per sample
        return -(tdmpc2.two_hot(target, bins) * torch.log_softmax(logits, -1)).sum(-1)

    next_z = obs[1:]
    td = reward + 0.9 * (1 - terminated) * (next_z * torch.tanh(next_z)).sum(-1, keepdim=True)
    z, rollout, consistency, rew_loss, val_loss = obs[0], [obs[0]], 0.0, 0.0, 0.0
    for t in range(H):
        r_logits, q_logits = m.reward(z, act[t]), m.q(z, act[t])
        rew_loss += 0.5**t * ce(r_logits, reward[t]).mean()
        for e in range(2):
            val_loss += 0.5**t * ce(q_logits[e], td[t]).mean()
        z = z + act[t]
        rollout.append(z)
        consistency += 0.5**t * ((z - next_z[t]) ** 2).mean()
    p = torch.sigmoid(torch.stack(rollout[1:])[..., :1] - torch.stack(rollout[1:])[..., 1:])
    term_loss = -(terminated * p.log() + (1 - terminated) * (1 - p).log()).mean()
    want = {"consistency_loss": consistency / H, "reward_loss": rew_loss / H,
            "value_loss": val_loss / (H * 2), "termination_loss": term_loss}
    assert set(parts) == set(want)
    for k, v in want.items():
        assert v.item() > 1e-3, k  # every part matters in the checks below
        torch.testing.assert_close(parts[k], v, msg=k)
    torch.testing.assert_close(total, 3.0 * want["consistency_loss"] + 0.5 * want["reward_loss"]
                               + 0.25 * want["value_loss"] + 2.0 * term_loss)
    torch.testing.assert_close(zs, torch.stack(rollout))
    assert m.training  # the rollout ran in training mode (dropout of the Q heads)


def stub_policy_q(m, q_of):
    def q(z, a, kind="all", target=False, detach=False):
        assert (kind, target, detach) == ("avg", False, True), (kind, target, detach)
        return q_of(z, a)

    m.q = q


def test_policy_loss_rule_by_hand():
    """-(entropy_coef * scaled entropy + Q / S) averaged over the batch, weighted by rho^t and
    averaged over the H + 1 latents; Q is the mean of two heads with the heads held fixed, and
    S, the running scale, is updated first from the Q of the first latent (tau 0.5 here)."""
    agent = rule_agent(horizon=2, rho=0.5, entropy_coef=0.5, tau=0.5)
    m = agent.model
    stub_policy_q(m, lambda z, a: a.sum(-1, keepdim=True) + z[..., :1])
    g = torch.Generator().manual_seed(1)
    zs = torch.randn(3, 8, 16, generator=g) * torch.tensor([4.0, 1.0, 2.0])[:, None, None]
    torch.manual_seed(5)
    action, _, entropy = m.pi(zs)  # the same draws as policy_loss's below
    q = action.sum(-1, keepdim=True) + zs[..., :1]
    lo, hi = torch.quantile(q[0].flatten(), torch.tensor([0.05, 0.95]))
    assert hi - lo > 2  # the Q range of the first latent, not 1, sets the scale
    scale = 0.5 * 1.0 + 0.5 * (hi - lo)
    per_t = -(0.5 * entropy + q / scale).mean((1, 2))
    want = (per_t * torch.tensor([1.0, 0.5, 0.25])).mean()
    torch.manual_seed(5)
    loss, ent = agent.policy_loss(zs)
    torch.testing.assert_close(agent.scale.value, scale, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ent, entropy)
    torch.testing.assert_close(loss, want, rtol=1e-5, atol=1e-6)


def test_policy_loss_rule_one_step_raises_q():
    """One step of the prior's optimiser on a fixed batch of latents moves its actions towards
    the maximum of a known Q (entropy bonus off); the Q heads are not in the graph."""
    agent = rule_agent(entropy_coef=0.0, lr=1e-2)
    m = agent.model
    best = torch.tensor([0.5, -0.3])
    stub_policy_q(m, lambda z, a: -((a - best) ** 2).sum(-1, keepdim=True))
    zs = torch.rand(4, 16, 16, generator=torch.Generator().manual_seed(2))

    def q_of_mean():
        with torch.no_grad():
            return -((m.pi(zs)[1] - best) ** 2).sum(-1).mean().item()

    before = q_of_mean()
    loss, _ = agent.policy_loss(zs)
    loss.backward()
    agent.pi_optim.step()
    assert q_of_mean() > before + 1e-3, (before, q_of_mean())


def test_policy_loss_rule_one_step_raises_the_entropy_when_q_is_flat():
    agent = rule_agent(entropy_coef=1.0, lr=1e-2)
    m = agent.model
    stub_policy_q(m, lambda z, a: torch.zeros(*a.shape[:-1], 1))
    zs = torch.rand(4, 16, 16, generator=torch.Generator().manual_seed(2))

    def log_std():
        with torch.no_grad():
            return m.pi_head(zs)[..., 2:].mean().item()  # the raw log-std, before squashing

    before = log_std()
    loss, _ = agent.policy_loss(zs)
    loss.backward()
    agent.pi_optim.step()
    assert log_std() > before + 1e-3


def test_planner_scoring_rule_stops_at_a_predicted_termination(monkeypatch):
    """estimate_value: sum_t gamma^t r_t while no termination is predicted (p > 0.5, logit > 0,
    at the latent reached), then gamma^H Q_avg(z_H, pi(z_H)) only if none was. The reward of
    the step into a predicted termination counts; nothing after it does, even where later
    latents look alive again."""
    agent = rule_agent(horizon=3, discount=0.9)
    m = agent.model
    N = 5
    # termination logits after steps 1, 2, 3 for each sample (p = 0.5 is not a termination)
    logit = torch.tensor([[-5.0, 3.0, -5.0, 0.0, -5.0],
                          [-5.0, -5.0, -5.0, 0.0, 2.0],
                          [-5.0, -5.0, 0.5, 0.0, -5.0]])
    # latent: (steps taken, sample index, sum of the actions taken); the reward: the action's
    # first component + the steps taken before it (read from the latent the action is taken in)
    step = torch.tensor([1.0, 0.0])
    m.next = lambda z, a: torch.cat([z[:, :2] + step, z[:, 2:] + a[:, :1]], 1)
    m.reward = lambda z, a: value_logits(a[..., :1] + z[..., :1], m.bins)
    m.termination = lambda z: logit[z[:, 0].long() - 1, z[:, 1].long()][:, None]
    m.pi = lambda z: (torch.full((len(z), 2), 0.5), torch.full((len(z), 2), -0.5),
                      torch.zeros(len(z), 1))

    def q(z, a, kind="all", target=False, detach=False):
        assert (kind, target, detach) == ("avg", False, False)
        assert torch.all(z[:, 0] == 3)  # the value of the last latent
        torch.testing.assert_close(z[:, 2], actions[..., 0].sum(0))  # reached by the actions
        return 10.0 + a[..., :1]  # the prior's sampled action: 10.5

    m.q = q
    z = torch.stack([torch.zeros(N), torch.arange(N, dtype=torch.float32), torch.zeros(N)], 1)
    actions = torch.rand(3, N, 2, generator=torch.Generator().manual_seed(4)) * 2 - 1
    r = actions[..., 0].double() + torch.arange(3.0, dtype=torch.float64)[:, None]
    full = r[0] + 0.9 * r[1] + 0.81 * r[2]
    want = torch.stack([full[0] + 0.729 * 10.5,  # never terminates: value added
                        r[0, 1],  # terminates after step 1: only r_0
                        full[2],  # after step 3: all rewards, no value
                        full[3] + 0.729 * 10.5,  # p = 0.5 throughout: alive
                        r[0, 4] + 0.9 * r[1, 4]])[:, None]  # after step 2
    ones = torch.ones

    def ones_beside_the_latents(*shape, device=None, **kw):
        assert device == z.device  # the alive mask is made where the latents are (CUDA)
        return ones(*shape, device=device, **kw)

    monkeypatch.setattr(torch, "ones", ones_beside_the_latents)
    value = agent.estimate_value(z, actions)
    assert value.shape == (N, 1)
    torch.testing.assert_close(value.double(), want, rtol=1e-4, atol=1e-4)


# --- --bf16 -------------------------------------------------------------------------------
def fixed_batches(n, H=3, B=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(H + 1, B, 75, generator=g), torch.rand(H, B, 2, generator=g) * 2 - 1,
             torch.randn(H, B, 1, generator=g), (torch.rand(H, B, 1, generator=g) < 0.1).float())
            for _ in range(n)]


def bf16_agent(bf16: bool, **kw):
    torch.manual_seed(0)
    a = small_args(batch_size=16, **kw)
    a.bf16 = bf16  # after validate: the in-process checks run on any CPU (emulated without units)
    return tdmpc2.TDMPC2(75, 2, a, torch.device("cpu"))


def test_bf16_losses_track_fp32_on_fixed_batches():
    """40 updates on the same 4 fixed batches from the same initialisation: every loss of the
    bf16 update within 2% (+ 1e-3) of the fp32 one at every update; weights and optimiser state
    stay fp32, and bf16 really ran (the losses are not bit-identical)."""
    batches = fixed_batches(4)
    runs = {}
    for bf16 in (False, True):
        agent = bf16_agent(bf16)
        runs[bf16] = [agent.update(batches[i % 4]) for i in range(40)]
        assert all(p.dtype == torch.float32 for p in agent.model.parameters())
        assert all(v.dtype == torch.float32 for st in agent.optim.state.values()
                   for v in st.values() if torch.is_tensor(v) and v.numel() > 1)
    for k in ("consistency_loss", "reward_loss", "value_loss", "termination_loss", "total_loss",
              "pi_loss"):
        f = torch.stack([m[k] for m in runs[False]])
        b = torch.stack([m[k] for m in runs[True]])
        assert torch.all((b - f).abs() <= 2e-2 * f.abs() + 1e-3), (k, (b - f).abs().max())
    assert not torch.equal(torch.stack([m["total_loss"] for m in runs[False]]),
                           torch.stack([m["total_loss"] for m in runs[True]]))


def test_bf16_planner_uses_a_refreshed_bf16_copy():
    agent = bf16_agent(True)
    obs = np.random.default_rng(0).random(75).astype(np.float32)
    a, iters = agent.plan(obs, t0=True, eval_mode=False)
    assert iters == 6 and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    shadow = agent.acting_model()
    assert shadow.encoder[0].weight.dtype == torch.bfloat16 and shadow.bins.dtype == torch.float32
    agent.update(fixed_batches(1)[0])  # the weights change: the copy follows
    for dst, src in zip(agent.acting_model().parameters(), agent.model.parameters()):
        assert torch.equal(dst, src.to(torch.bfloat16))
    fp32 = bf16_agent(False)
    assert fp32.acting_model() is fp32.model


def test_bf16_is_refused_on_a_cpu_without_bf16_units(monkeypatch):
    monkeypatch.setattr(tdmpc2, "cpu_bf16_units", lambda: [])
    with pytest.raises(ValueError, match=r"^--bf16: this CPU has no bf16 matrix units"):
        tdmpc2.validate(tdmpc2.Args(model_size=1, bf16=True))
    tdmpc2.validate(tdmpc2.Args(model_size=1))  # fp32 is fine there
    monkeypatch.setattr(tdmpc2, "cpu_bf16_units", lambda: ["amx_bf16"])
    tdmpc2.validate(tdmpc2.Args(model_size=1, bf16=True))


def test_bf16_flag_runs_updates_or_refuses_in_one_line(tmp_path):
    p = run(tmp_path, "--bf16", "--total-episodes", "3", *TINY)
    if not tdmpc2.cpu_bf16_units():  # no bf16 matrix units: refused before anything starts
        assert p.returncode != 0 and p.stderr.strip().startswith("error: --bf16")
        assert len(p.stderr.strip().splitlines()) == 1 and not os.path.exists(tmp_path / "runs")
        return
    assert p.returncode == 0, p.stderr
    assert "bf16 matrix work" in p.stdout and "warm-up done" in p.stdout
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["updates"] == ck["global_step"] > 40 and ck["args"]["bf16"] is True
    assert all(v.dtype == torch.float32 for v in ck["agent"]["model"].values()
               if v.is_floating_point())


# --- the planner ----------------------------------------------------------------------------
def known_model_agent(target, **kw):
    """A world model whose reward is known: r = -|a - target|_1, the latent never changes,
    nothing terminates and the values are 0. Only the planner is left to find target."""
    torch.manual_seed(0)
    agent = tdmpc2.TDMPC2(75, 2, small_args(**kw), torch.device("cpu"))
    m = agent.model
    tgt = torch.tensor(target)
    m.reward = lambda z, a: torch.log(tdmpc2.two_hot(
        -(a - tgt).abs().sum(-1, keepdim=True), m.bins).clamp_min(1e-30))
    m.next = lambda z, a: z
    m.termination = lambda z: torch.full((*z.shape[:-1], 1), -10.0)
    m.q = lambda z, a, kind="all", **_: torch.zeros(*z.shape[:-1], 1)
    return agent


def test_planner_beats_random_actions_on_a_known_model():
    target = [0.6, -0.4]
    agent = known_model_agent(target)
    obs = np.random.rand(75).astype(np.float32)
    planned = [agent.plan(obs, t0=True, eval_mode=True) for _ in range(5)]
    assert all(iters == 6 for _, iters in planned)  # no deadline: every iteration
    err = np.mean([np.abs(a - target).sum() for a, _ in planned])
    rng = np.random.default_rng(0)
    random_err = np.abs(rng.uniform(-1, 1, (1000, 2)) - target).sum(1).mean()
    assert err < 0.1 < random_err / 5, (err, random_err)
    # the warm start keeps the plan: the next step starts from the shifted mean
    a1, _ = agent.plan(obs, t0=False, eval_mode=True)
    assert np.abs(a1 - target).sum() < 0.2
    # training adds exploration noise of the final std; the action stays in the box
    noisy = np.stack([agent.plan(obs, t0=False, eval_mode=False)[0] for _ in range(5)])
    assert np.all(np.abs(noisy) <= 1) and np.ptp(noisy, 0).max() > 1e-4


def test_deadline_always_returns_an_action():
    agent = known_model_agent([0.6, -0.4], plan_deadline_ms=1e-3)
    obs = np.random.rand(75).astype(np.float32)
    a, iters = agent.plan(obs, t0=True, eval_mode=True)
    assert iters == 1 and agent.iter_seconds > 0  # no estimate yet: one iteration, measured
    a, iters = agent.plan(obs, t0=False, eval_mode=True)
    assert iters == 0  # no iteration fits: the policy prior's mean
    with torch.no_grad():
        z = agent.model.encode(torch.as_tensor(obs)[None])
        prior = agent.model.pi(z)[1][0].numpy()
    np.testing.assert_allclose(a, prior, atol=1e-6)
    # none fits: after 8 more calls one iteration is run anyway, to re-measure; it was late,
    # so the next probe waits twice as long
    iters = [agent.plan(obs, t0=False, eval_mode=True)[1] for _ in range(8 + 17)]
    assert iters == [0] * 7 + [1] + [0] * 16 + [1] and agent.probe_every == 32
    agent.a.plan_deadline_ms = 1e4  # a generous budget: all iterations again
    assert agent.plan(obs, t0=False, eval_mode=True)[1] == 6


# --- end-to-end -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """4 episodes of <= 20 steps, 40 warm-up steps: a burst of updates, then one per step."""
    cwd = tmp_path_factory.mktemp("train")
    return (cwd, *train(run, cwd, "--total-episodes", "4", *TINY))


def test_training_updates_between_episodes(trained):
    cwd, run_dir, out = trained
    ck = load(os.path.join(run_dir, "checkpoint.pt"))
    lens = lengths(out)
    assert len(lens) == 4 and ck["episode"] == 4 and ck["global_step"] == sum(lens) >= 40
    assert ck["algo"] == "tdmpc2" and (ck["obs_dim"], ck["act_dim"]) == (75, 2)
    assert ck["updates"] == ck["global_step"]  # update-to-data ratio 1 after the warm-up
    assert "warm-up done" in out and re.search(r"plan \d+ ms", out)  # then the planner drove
    model = ck["agent"]["model"]
    assert model["reward_head.6.weight"].abs().sum() > 0  # zero-initialised, now learned
    assert model["qs.weight.2"].abs().sum() > 0
    assert not torch.equal(model["qs.weight.0"], model["target_qs.weight.0"])  # Polyak lags
    assert ck["buffer"]["lengths"] == [n + 1 for n in lens]
    for tag in ("charts/episodic_return", "charts/collisions", "charts/mean_speed",
                "charts/reset_steps", "charts/slow_share",
                "charts/speed_sign_changes", "charts/SPS", "charts/update_seconds",
                "charts/plan_ms_median", "charts/deadline_misses", "losses/consistency_loss",
                "losses/value_loss", "losses/termination_loss", "losses/pi_loss"):
        assert scalars(run_dir, tag), tag
    assert len(glob.glob(os.path.join(run_dir, "paths", "episode_*.npy"))) == 4


def test_a_killed_sim_run_resumes_exactly_as_if_never_stopped(tmp_path):
    """SIGKILL after the first checkpoint (as a lost machine does) and a resume to k + 2
    episodes give the uninterrupted (k + 2)-episode run bit for bit, its updates included: the
    checkpoint carries the car, the base policy and the env's RNGs (a resume used to restart
    the car at its initial pose). k is whatever episode the kill landed after (a loaded
    machine may be late)."""
    (tmp_path / "killed").mkdir()
    (tmp_path / "whole").mkdir()
    path = kill_after_first_checkpoint("tdmpc2.py", tmp_path / "killed", *TINY)
    k = load(path)["episode"]
    assert k >= 1 and load(path)["env"]["episode_steps"] == 0  # waiting at an episode's start
    n = str(k + 2)
    whole = run(tmp_path / "whole", "--total-episodes", n, *TINY)
    assert whole.returncode == 0, whole.stderr
    p = run(tmp_path / "killed", "--resume", path, "--total-episodes", n)
    assert p.returncode == 0, p.stderr
    assert episodes(p.stdout) == episodes(whole.stdout)[k:]
    (other,) = glob.glob(str(tmp_path / "whole" / "runs" / "*" / "checkpoint.pt"))
    a, b = load(path), load(other)
    assert a["updates"] > 0
    for key in ("agent", "buffer", "env", "global_step", "updates", "rng"):
        assert_same_tensors(a[key], b[key], key)


@pytest.mark.parametrize("where", ["mid-episode", "mid-burst"])
def test_a_ctrl_c_in_the_sim_keeps_the_last_episode_and_resumes_exactly(trained, tmp_path, where):
    """Ctrl-C (or SIGTERM, as a session's end sends) 5 steps into episode 4, or at the third
    update of the warm-up's burst: the checkpoint of the last whole episode stays and the
    resume gives the uninterrupted run bit for bit (the checkpoint used to hold the car where
    it stopped and the updates cut short, so the resumed run parted from it)."""
    _, run_dir, out = trained
    lens = [n for _, _, n, _ in episodes(out)]
    assert lens[3] > 5
    target, call = (("envs.mdp:ResetFreeEnv.step", sum(lens[:3]) + 5) if where == "mid-episode"
                    else ("tdmpc2:EpisodeBuffer.sample", 3))
    p1 = interrupt_at("tdmpc2.py", tmp_path, target, call, "--total-episodes", "4", *TINY)
    assert p1.returncode == 130, p1.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    k = load(path)["episode"]
    burst = next(i for i, n in enumerate(np.cumsum(lens), 1) if n >= 40)  # --seed-steps 40
    assert k == (3 if where == "mid-episode" else burst - 1)
    assert f"resumes exactly from the end of episode {k}" in p1.stderr
    assert "Traceback" not in p1.stderr and episodes(p1.stdout) == episodes(out)[:k]
    assert_resume_completes(run, tmp_path, path, p1.stdout, out, run_dir,
                            ("agent", "buffer", "env", "global_step", "updates", "rng"))


def test_resume_continues_counters_and_buffer(trained, tmp_path):
    _, run_dir, out = trained
    src = os.path.join(run_dir, "checkpoint.pt")
    first = load(src)
    # resume a copy of the run folder, from another working folder
    shutil.copytree(run_dir, tmp_path / "runs" / os.path.basename(run_dir))
    path = tmp_path / "runs" / os.path.basename(run_dir) / "checkpoint.pt"
    p = run(tmp_path, "--resume", str(path), "--total-episodes", "5", "--batch-size", "999")
    assert p.returncode == 0, p.stderr
    assert "resuming" in p.stdout and re.search(r"^episode 5/5", p.stdout, re.M)
    assert glob.glob(str(tmp_path / "runs" / "*")) == [str(path.parent)]
    ck = load(path)
    assert ck["episode"] == 5 and ck["global_step"] == first["global_step"] + lengths(p.stdout)[0]
    assert ck["updates"] == ck["global_step"] and ck["args"]["batch_size"] == 16
    assert ck["buffer"]["lengths"][:4] == first["buffer"]["lengths"]
    n = sum(first["buffer"]["lengths"])
    assert torch.equal(ck["buffer"]["obs"][:n], first["buffer"]["obs"])
    # TensorBoard keeps the checkpointed episodes and adds the new one
    assert len(scalars(str(path.parent), "charts/episodic_return")) == 5
    assert software_steps(str(path.parent)) == [0, first["global_step"]]  # each part's
    p2 = run(tmp_path, "--resume", str(path), "--total-episodes", "5")
    assert p2.returncode != 0 and p2.stderr.strip().startswith("error:")
    assert "raise --total-episodes" in p2.stderr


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

    assert mean_return() == mean_return()  # no exploration noise, seeded planner and env
    assert open(path, "rb").read() == before
    assert glob.glob(str(tmp_path / "runs" / f"{os.path.basename(run_dir)}_eval" / "events.*"))


def test_ctrl_c_saves_and_stops(tmp_path):
    proc, _, err = interrupt_after("tdmpc2.py", tmp_path, 2, *TINY)
    assert proc.returncode == 130
    assert "interrupted" in err and "--resume" in err
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "checkpoint.pt"))
    ck = load(path)
    assert ck["episode"] >= 2 and sum(ck["buffer"]["lengths"]) == ck["global_step"] + ck["episode"]


def test_bad_input_gives_one_line(trained, tmp_path):
    torch.save({"algo": "ppo", "obs_dim": 75, "act_dim": 2}, tmp_path / "ppo.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    good = os.path.join(trained[1], "checkpoint.pt")
    cases = [
        (["--total-episodes", "0"], "--total-episodes must be >= 1"),
        (["--model-size", "7"], "--model-size must be one of"),
        (["--latent-dim", "12"], "multiple of --simnorm-dim"),
        (["--num-elites", "600"], "--num-elites (600) must not exceed"),
        (["--plan-deadline-ms", "0"], "--plan-deadline-ms must be > 0"),
        (["--real", "--real-car.port", "/nonexistent/tty"], "/nonexistent/tty"),
        (["--resume", "missing.pt"], "does not exist"),
        (["--eval-checkpoint", "ppo.pt"], "ppo checkpoint, not a tdmpc2 one"),
        (["--eval-checkpoint", "junk.pt"], "junk.pt is not a checkpoint of this project"),
        (["--eval-checkpoint", good, "--env.num-beams", "10"], "observation/action size 75/2"),
    ]
    env = {**os.environ, "PYTHONPATH": REPO}
    procs = [subprocess.Popen([sys.executable, os.path.join(REPO, "tdmpc2.py"), *a],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for a, _ in cases]
    for (a, msg), proc in zip(cases, procs):
        out, err = proc.communicate(timeout=180)
        assert proc.returncode != 0, a
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], (a, err)
    assert not os.path.exists(tmp_path / "runs")  # nothing was started
