"""tools/plot.py's study tables on hand-made runs: the driving measures (Sec. IV-D's failure
modes), the driving-time bookkeeping of Fig. 1, the claim table's decision rules and the README
blocks it writes."""
import importlib.util
import os
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("plot", os.path.join(REPO, "tools", "plot.py"))
plot = sys.modules.get("plot")
if plot is None:
    plot = importlib.util.module_from_spec(spec)
    sys.modules["plot"] = plot  # its dataclasses look their module up
    spec.loader.exec_module(plot)


def curve(method, seed, returns, **kw):
    returns = np.asarray(returns, dtype=float)
    return plot.Run(method, seed, "", returns, np.arange(1, len(returns) + 1), 0, 1.0, 0, **kw)


def rows(md):
    return {l.split("|")[1].strip(): [c.strip() for c in l.split("|")[1:-1]]
            for l in md.splitlines() if l.startswith("| ") and not l.startswith("| method")
            and not l.startswith("| claim")}


def test_driven_before_counts_earlier_episodes_and_their_resets():
    # episodes of 10, 20 and 5 steps ending at global steps 10, 30, 35; the reset after the
    # first took 4 steps (logged at step 10), the one after the second 6 (at step 30)
    got = plot.driven_before(np.array([10, 30, 35]), np.array([10, 20, 5]), [(10, 4), (30, 6)])
    assert got.tolist() == [0, 14, 40]
    assert plot.driven_before(np.array([10]), np.zeros(0), []).size == 0  # no lengths logged


def test_fig1_picks_the_episodes_that_start_after_15_and_30_minutes():
    # 15 min at 20 ms a step = 45000 steps
    r = curve("sac", 1, np.ones(5), driven_before=np.array([0, 44999, 45000, 45010, 90000]))
    assert plot.episodes_after(r, 0, 2).tolist() == [0, 1]
    assert plot.episodes_after(r, 15, 3).tolist() == [2, 3, 4]
    assert plot.episodes_after(r, 30, 3).tolist() == [4]
    assert plot.episodes_after(r, 31, 3).size == 0
    # a mark the run never reaches: its panel shows the last episodes, said to be so
    assert [(e.tolist(), ok) for e, ok in (plot.fig1_episodes(r, 30, 3),
                                           plot.fig1_episodes(r, 31, 3))] == [
        ([4], True), ([2, 3, 4], False)]


def test_path_ends_are_marked_by_how_the_episode_ended():
    # episodes 2 and 4 drawn: 2 was 40 steps (a wall contact), 4 reached the 500-step limit; 7
    # has no logged length (a run cut short): not counted as a contact
    files = [f"/r/paths/episode_{e:04d}.npy" for e in (2, 4, 7)]
    lengths = np.array([500, 40, 500, plot.EPISODE_STEPS, 499])
    assert [plot.episode_number(f) for f in files] == [2, 4, 7]
    assert plot.contacts_of(files, lengths) == [True, False, False]
    assert plot.contacts_of(files[:1], np.array([500, 499])) == [True]


def test_driving_table_by_hand():
    n = 25  # the first 5 episodes are outside the last 20 and must not count
    kw = lambda slow, flips, speed: dict(  # noqa: E731
        slow_share=np.r_[np.ones(5), np.full(20, slow)],
        sign_changes=np.r_[np.full(5, 99.0), np.full(20, flips)],
        mean_speed=np.r_[np.zeros(5), np.full(20, speed)], lengths=np.full(n, 200.0))
    a = curve("sac", 1, np.r_[np.zeros(5), np.full(20, 100.0)], **kw(0.1, 4.0, 2.0))
    b = curve("sac", 2, np.r_[np.zeros(5), np.full(20, 300.0)], **kw(0.3, 8.0, 1.0))
    row = rows(plot.driving_table([a, b], "t"))["sac"]
    # return 200 ± 100; speed 1.5 ± 0.5; slow 20% ± 10; flips 6 ± 2 per episode, 3 ± 1 per 100
    assert row[1:] == ["1,2", "200 ± 100", "1.50 ± 0.50", "20 ± 10%", "6.0 ± 2.0", "3.0 ± 1.0"]


def study(sac_cross=100, ppo_level=50.0, n=200, seeds=(1, 2, 3, 4, 5)):
    """MPPI flat at 500; SAC rising from 0 to 1000, crossing 500 at about ``sac_cross``; PPO
    and PPO (Residual) flat at ``ppo_level``; SAC (Residual) flat at 1200 with little noise."""
    rng = np.random.default_rng(0)
    runs = []
    for s in seeds:
        e = np.arange(n)
        runs.append(curve("mppi", s, 500 + rng.normal(0, 5, n)))
        runs.append(curve("sac", s, np.clip((e - sac_cross) * 10 + 500, 0, 1000)
                          + rng.normal(0, 5, n)))
        runs.append(curve("ppo", s, ppo_level + rng.normal(0, 5, n)))
        runs.append(curve("ppo-residual", s, ppo_level + rng.normal(0, 5, n)))
        runs.append(curve("sac-residual", s, 1200 + rng.normal(0, 5, n)))
    return runs


def verdicts(md):
    return {l.split("|")[1].strip(): l.split("|")[3].strip() for l in md.splitlines()
            if l.startswith("| ") and not l.startswith("| claim")}


def test_claims_follow_their_rules():
    v = verdicts(plot.claims_table(study(), reps=200))
    assert v["PPO improves little with or without residual"] == "reproduced"
    assert v["SAC and TD-MPC2 surpass MPPI after about 100 episodes"] == \
        "reproduced for sac (tdmpc2 not measured)"
    assert v["SAC (Residual) is most stable and highest at the end"] == \
        "reproduced (without TD-MPC2)"
    assert v["TD-MPC2 has higher peaks and larger episode-to-episode variance"] == "not measured"
    assert v["real world: only TD-MPC2 beats MPPI"] == "not measured"  # no gap sweep
    # SAC crossing at episode 20 is not "after about 100"; PPO above MPPI does not "improve
    # little"
    v = verdicts(plot.claims_table(study(sac_cross=20, ppo_level=800.0), reps=200))
    assert v["SAC and TD-MPC2 surpass MPPI after about 100 episodes"].startswith("not reproduced")
    assert v["PPO improves little with or without residual"] == "not reproduced"


def test_real_world_claims_from_the_gap_sweep():
    plain = study()
    gap = study(ppo_level=50.0)
    slow = dict(slow_share=np.full(200, 0.6), sign_changes=np.zeros(200),
                lengths=np.full(200, 100.0))
    gap = [curve(r.method, r.seed, r.returns, **slow) if r.method == "sac" else r for r in gap]
    v = verdicts(plot.claims_table(plain, gap, reps=200))
    # SAC beats MPPI in this gap sweep and there is no TD-MPC2: "only TD-MPC2" is not measured,
    # and its figures say that the others cap it at partly
    assert v["real world: only TD-MPC2 beats MPPI"] == "not measured"
    md = plot.claims_table(plain, gap, reps=200)
    figs = next(l for l in md.splitlines() if "only TD-MPC2" in l).split("|")[4]
    assert figs.startswith(" no gap runs of tdmpc2; the others: sac: P = 1.00")
    assert figs.rstrip().endswith("(at best partly: sac, sac-residual already beat MPPI)")
    gap_low = [r for r in gap if r.method in ("mppi", "ppo")]  # none beats MPPI: no cap
    md = plot.claims_table(plain, gap_low, reps=200)
    figs = next(l for l in md.splitlines() if "only TD-MPC2" in l).split("|")[4]
    assert "at best" not in figs and "ppo: P = 0.00" in figs
    assert v["real world: SAC becomes conservative, barely moving or oscillating"] == "reproduced"
    # SAC (Residual) at 1200 beats SAC, PPO (Residual) ties PPO: one of the two pairs helps
    assert v["real world: residual learning helps little"] == "partly (ppo, sac only)"
    gap = [r for r in gap if r.method != "sac-residual"]  # PPO's pair alone: no help
    v = verdicts(plot.claims_table(plain, gap, reps=200))
    assert v["real world: residual learning helps little"] == "reproduced (ppo only)"


def test_readme_blocks_are_rewritten_between_their_markers(tmp_path):
    f = tmp_path / "README.md"
    f.write_text("a\n<!-- plot:claims -->\nold\n<!-- /plot:claims -->\nb\n<!-- plot:x -->\nkeep\n")
    assert plot.write_blocks(str(f), {"claims": "| new |\n", "x": "lost?", "y": "none"}) == 1
    assert f.read_text() == ("a\n<!-- plot:claims -->\n| new |\n<!-- /plot:claims -->\nb\n"
                             "<!-- plot:x -->\nkeep\n")  # an unclosed marker is left alone
    assert plot.write_blocks(str(f), {"claims": "| again |\n"}, "(written at abc1234)") == 1
    assert f.read_text().startswith("a\n<!-- plot:claims -->\n| again |\n\n(written at "
                                    "abc1234)\n<!-- /plot:claims -->\nb\n")  # the stamp follows


def test_a_missing_readme_is_one_line(tmp_path):
    with pytest.raises(SystemExit) as e:
        plot.main([str(tmp_path), "--readme", str(tmp_path / "nope.md")])
    assert str(e.value).startswith("error: --readme")


def test_the_readme_stamp_names_the_commit_the_rebuild_started_from(tmp_path):
    # a checkout whose README and figure table are tracked and stale: the rebuild rewrites both,
    # and its stamp must name the clean commit it read, not mark its own output "-dirty"
    import json
    import subprocess

    from torch.utils.tensorboard import SummaryWriter

    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)

    def git(*cmd):
        return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c",
                               "user.email=t@t", *cmd], capture_output=True, text=True,
                              check=True).stdout.strip()
    readme = repo / "README.md"
    readme.write_text("x\n<!-- plot:stats_sweep_sim -->\nold\n<!-- /plot:stats_sweep_sim -->\n")
    (repo / "docs" / "sweep_sim_table.md").write_text("old\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD")[:7]
    run = tmp_path / "sweep_sim" / "sac__s1"  # the sweep lies outside the checkout
    w = SummaryWriter(str(run / "runs" / "ResetFreeRacing-v0__sac__1__1"))
    for k in range(1, 41):
        w.add_scalar("charts/episodic_return", float(k), 100 * k)
    w.close()
    (run / "done.json").write_text(json.dumps({"seconds": 60.0, "rc": 0}))
    argv = [str(tmp_path / "sweep_sim"), "--out", str(repo / "docs"), "--readme", str(readme),
            "--bootstrap-reps", "20"]
    plot.main(argv)
    assert (repo / "docs" / "sweep_sim_table.md").read_text() != "old\n"  # it did rewrite
    assert f"(written by tools/plot.py at {head} on " in readme.read_text()
    git("commit", "-q", "-am", "two")
    readme.write_text(readme.read_text() + "a hand edit\n")  # not committed: the stamp says so
    plot.main(argv)
    assert f"(written by tools/plot.py at {git('rev-parse', 'HEAD')[:7]}-dirty on " in \
        readme.read_text()


def test_a_verdict_on_fewer_seeds_than_the_study_runs_is_marked_provisional():
    # TD-MPC2 (3 seeds in the study) with 1 finished run, peaking and varying most; SAC with 4
    # of its 5: the claims that rest on them say so, the PPO claim (5 seeds each) does not
    rng = np.random.default_rng(1)
    runs = [r for r in study() if not (r.method == "sac" and r.seed == 5)]
    runs.append(curve("tdmpc2", 1, 1500 * (np.arange(200) % 2) + rng.normal(0, 5, 200)))
    v = verdicts(plot.claims_table(runs, reps=200))
    assert v["PPO improves little with or without residual"] == "reproduced"
    assert v["TD-MPC2 has higher peaks and larger episode-to-episode variance"] == \
        "reproduced (provisional: sac 4 of 5, tdmpc2 1 of 3 seeds)"
    assert v["SAC and TD-MPC2 surpass MPPI after about 100 episodes"].endswith(
        "(provisional: sac 4 of 5, tdmpc2 1 of 3 seeds)")
    runs += [curve("tdmpc2", s, 1500 * (np.arange(200) % 2) + rng.normal(0, 5, 200))
             for s in (2, 3)]
    v = verdicts(plot.claims_table([r for r in runs if r.method != "sac"], reps=200))
    assert v["TD-MPC2 has higher peaks and larger episode-to-episode variance"] == "reproduced"


def test_a_resumed_runs_wall_clock_is_the_sum_of_its_attempts(tmp_path):
    # two attempts of one run (a hard kill between them, so the sweep counted only the last,
    # 300 s): 600 s and 300 s of events, 3400 s apart; the table's wall-clock is 900 s
    import json

    from torch.utils.tensorboard import SummaryWriter
    run = tmp_path / "sweep_sim" / "tdmpc2__s1"
    tb = run / "runs" / "ResetFreeRacing-v0__tdmpc2__1__1"
    for part, (t0, t1, episodes) in enumerate([(1000.0, 1600.0, (1, 2)), (5000.0, 5300.0, (3,))]):
        w = SummaryWriter(str(tb), filename_suffix=f".{part}")
        for k, t in zip(episodes, np.linspace(t0, t1, len(episodes) + 1)[1:]):
            w.add_scalar("charts/episodic_return", 10.0 * k, 100 * k, walltime=t)
        w.add_text("hyperparameters", "config", 100 * episodes[0], walltime=t0)  # its start
        w.close()
    (run / "done.json").write_text(json.dumps({"seconds": 300.0, "rc": 0}))
    (r,) = plot.load_sweep(str(tmp_path / "sweep_sim"))
    assert r.returns.tolist() == [10.0, 20.0, 30.0] and r.seconds == pytest.approx(900.0)
    (run / "done.json").write_text(json.dumps({"seconds": 1000.0, "rc": 0}))  # it counted all
    assert plot.load_sweep(str(tmp_path / "sweep_sim"))[0].seconds == pytest.approx(1000.0)


def test_inference_table_by_hand(tmp_path):
    # MPPI: 12 episodes on a circle of radius 2.5 in a 3 m arena (0.5 m from the wall), the last
    # 10 drawn; two of them end early (wall contacts). TD-MPC2: an inference run of 3 episodes on
    # a circle of radius 1 (2 m from the wall), returns 100, 200, 300, the last one 40 steps long
    from torch.utils.tensorboard import SummaryWriter
    t = np.linspace(0, 2 * np.pi, 50)

    def paths(folder, n, r):
        os.makedirs(folder / "paths")
        for k in range(1, n + 1):
            np.save(folder / "paths" / f"episode_{k:04d}.npy",
                    np.c_[r * np.cos(t), r * np.sin(t), t])

    paths(tmp_path / "mppi", 12, 2.5)
    lens = np.full(12, 500.0)
    lens[[0, 2, 11]] = 30  # episode 1 is outside the last 10: its contact must not count
    mppi = curve("mppi", 1, np.arange(12) * 10.0, lengths=lens)
    mppi.folder = str(tmp_path / "mppi")
    ev = tmp_path / "td" / "run_eval"
    paths(ev, 3, 1.0)
    w = SummaryWriter(str(ev))
    for k, (ret, n) in enumerate([(100, 500), (200, 500), (300, 40)], 1):
        w.add_scalar("eval/episodic_return", ret, k)
        w.add_scalar("eval/episodic_length", n, k)
    w.close()
    td = curve("tdmpc2", 2, np.zeros(5), eval_folders=[str(ev)])
    no_eval = curve("tdmpc2", 3, np.zeros(5))  # no inference run: not a row's seed
    got = rows(plot.inference_table([mppi, td, no_eval], "t", 3.0))
    # MPPI's last 10 returns: 20..110, mean 65; contacts at episodes 3 and 12
    assert got["mppi"][1:] == ["1", "10", "65 ± 0", "2 of 10", "0.50 ± 0.00"]
    assert got["tdmpc2"][1:] == ["2", "3", "200 ± 0", "1 of 3", "2.00 ± 0.00"]
