"""tools/plot.py's statistics (rliable): IQM of the seeds' last-20 returns, bootstrap CIs and the
probability of improvement over MPPI, on hand-made runs with hand-computed answers."""
import importlib.util
import os
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("plot", os.path.join(REPO, "tools", "plot.py"))
plot = importlib.util.module_from_spec(spec)
sys.modules["plot"] = plot  # its dataclasses look their module up
spec.loader.exec_module(plot)


def run(method, seed, last20, first=1e6):
    """A run of 30 episodes: 10 wild ones first (that the last-20 mean must ignore), then 20
    whose mean is ``last20``."""
    returns = np.r_[np.full(10, first), last20 + np.linspace(-5, 5, 20)]
    return plot.Run(method, seed, "", returns, np.arange(30), 0, 1.0, 0)


def rows(md):
    return {l.split("|")[1].strip(): [c.strip() for c in l.split("|")[1:-1]]
            for l in md.splitlines() if l.startswith("| ") and not l.startswith("| method")}


def test_iqm_and_probability_of_improvement_by_hand():
    runs = ([run("sac", s, x) for s, x in zip(range(1, 6), [10, 20, 30, 40, 1000])]
            + [run("mppi", s, 5.0) for s in range(1, 6)]
            + [run("ppo", s, x) for s, x in zip(range(1, 6), [1, 2, 3, 4, 5])]
            + [run("tdmpc2", s, x) for s, x in zip(range(1, 4), [5.0, 5.0, 5.0])])
    r = rows(plot.stats_table(runs, "t", reps=500))
    # IQM of 5 seeds drops one from each end: (20 + 30 + 40) / 3; the outlier does not count
    assert r["sac"][3].startswith("30.0 [")
    assert r["sac"][2] == "1: 10, 2: 20, 3: 30, 4: 40, 5: 1000"  # every seed listed
    lo, hi = map(float, r["sac"][3].split("[")[1].rstrip("]").split(","))
    assert 10.0 <= lo <= 30.0 <= hi <= 1000.0 and lo < hi
    # every SAC seed beats every MPPI seed: P = 1, and no resample changes that
    assert r["sac"][4] == "1.00 [1.00, 1.00]"
    # PPO: 4 of 5 seeds below MPPI's 5.0 and one tied: P = (0 + 0.5) / 5
    assert r["ppo"][4].startswith("0.10 [")
    # identical scores: P = 0.5 (rliable's rule), the IQM is the value itself
    assert r["tdmpc2"][4] == "0.50 [0.50, 0.50]" and r["tdmpc2"][3] == "5.0 [5.0, 5.0]"
    assert r["mppi"][4] == "-"


def test_bootstrap_is_reproducible_and_needs_no_mppi():
    # 7 distinct seeds: two unseeded bootstraps of 300 resamples would differ (rliable draws
    # from numpy's global RNG, whatever random_state it is given)
    many = ([run("sac", s, x) for s, x in zip(range(1, 8), [3.0, 9.0, 1.0, 7.0, 4.0, 12.0, 6.0])]
            + [run("mppi", s, x) for s, x in zip(range(1, 8), [5.0, 2.0, 8.0, 4.5, 6.5, 3.5, 9.5])])
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a = plot.stats_table(many, "t", reps=300)
    assert (np.random.get_state()[1] == before).all()  # the global RNG is left as it was
    np.random.rand()  # whatever the global RNG's state, the same table
    assert plot.stats_table(many, "t", reps=300) == a
    assert plot.stats_table(many, "t", reps=300, seed=1) != a  # the seed is what fixes it
    # the claim table's P(X > Y) likewise (it drew from the global RNG until 2026-12-17)
    sac, mppi = [r for r in many if r.method == "sac"], [r for r in many if r.method == "mppi"]
    np.random.seed(123)
    p = plot.poi(sac, mppi, reps=300)
    assert (np.random.get_state()[1] == before).all()
    np.random.rand()
    assert plot.poi(sac, mppi, reps=300) == p
    assert plot.poi(sac, mppi, reps=300, seed=1) != p
    runs = [run("sac", s, x) for s, x in zip(range(1, 5), [3.0, 9.0, 1.0, 7.0])]
    a = plot.stats_table(runs, "t", reps=300)
    assert rows(a)["sac"][4] == "-"  # no baseline in the sweep: no probability of improvement
    # 4 seeds: IQM trims one from each end, (3 + 7) / 2
    assert rows(a)["sac"][3].startswith("5.0 [")


@pytest.mark.parametrize("bad", [["--bootstrap-reps", "0"], ["--smooth", "0"]])
def test_bad_settings_are_one_line(bad, tmp_path):
    with pytest.raises(SystemExit) as e:
        plot.main([str(tmp_path), *bad])
    assert str(e.value).startswith("error:")
