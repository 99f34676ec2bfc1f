"""tools/calibrate.py: the per-cell measures, the criterion and a real (tiny) resumable run."""
import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "tools"))
import calibrate  # noqa: E402


def cell(seed, records, radius=3.0, tyre="linear", setting="plain"):
    return {"setting": setting, "radius": radius, "tyre": tyre, "seed": seed,
            "episodes": len(records), "seconds": 1.0, "commit": "abc", "records": records}


def rec(ret, length, speed, collision, reset=0, capped=False):
    return {"return": ret, "length": length, "mean_speed": speed, "collision": collision,
            "reset_steps": reset, "reset_capped": capped}


def test_summary_measures_against_hand_computed_values():
    cells = [cell(1, [rec(1000.0, 400, 2.5, True, 20), rec(1400.0, 500, 2.8, False, 0)]),
             cell(2, [rec(10.0, 100, 0.1, True, 40, True), rec(1300.0, 500, 2.6, False, 10)])]
    (row,) = calibrate.summarise(cells)
    assert row["collision_share"] == pytest.approx(0.5)
    # speed weighted by steps: (2.5*400 + 2.8*500 + 0.1*100 + 2.6*500) / 1500
    assert row["mean_speed"] == pytest.approx((1000 + 1400 + 10 + 1300) / 1500)
    assert row["mean_return"] == pytest.approx((1000 + 1400 + 10 + 1300) / 4)
    assert row["parked"] == 1 and row["reset_capped"] == 1
    assert row["reset_median"] == pytest.approx(15.0)
    seed2 = row["per_seed"][1]
    assert seed2["seed"] == 2 and seed2["parked_share"] == pytest.approx(0.5)
    assert seed2["mean_speed"] == pytest.approx((0.1 * 100 + 2.6 * 500) / 600)


def test_criterion_names_each_failed_clause_and_passes_a_good_row():
    good = [rec(1200.0, 500, 2.6, i % 5 == 0) for i in range(20)]  # 20% collisions
    (row,) = calibrate.summarise([cell(s, good) for s in (1, 2, 3)])
    assert calibrate.criterion(row) == []
    never = [rec(1450.0, 500, 2.9, False) for _ in range(20)]  # never touches, no headroom
    (row,) = calibrate.summarise([cell(s, good) for s in (1, 2)] + [cell(3, never)])
    failed = calibrate.criterion(row)
    assert any("seed 3 collisions 0%" in f for f in failed)
    always = [rec(30.0, 15, 2.0, True) for _ in range(20)]
    (row,) = calibrate.summarise([cell(s, always) for s in (1, 2, 3)])
    assert any("collisions 100%" in f for f in calibrate.criterion(row))
    parked = good[:-1] + [rec(5.0, 500, 0.01, False)]
    (row,) = calibrate.summarise([cell(s, parked) for s in (1, 2, 3)])
    assert any("parked" in f for f in calibrate.criterion(row))
    capped = good[:-1] + [rec(1200.0, 500, 2.6, False, 1000, True)]
    (row,) = calibrate.summarise([cell(1, capped), cell(2, good), cell(3, good)])
    assert calibrate.criterion(row) == ["1 capped resets"]


def test_pick_is_the_smallest_radius_that_meets_the_criterion():
    good = [rec(1200.0, 500, 2.6, i % 5 == 0) for i in range(20)]
    bad = [rec(30.0, 15, 2.0, True) for _ in range(20)]
    cells = ([cell(s, bad, radius=2.0) for s in (1, 2, 3)]
             + [cell(s, good, radius=r) for s in (1, 2, 3) for r in (3.0, 2.5)]
             + [cell(s, good, radius=2.25, tyre="saturating") for s in (1, 2, 3)])
    assert calibrate.pick(calibrate.summarise(cells))["radius"] == 2.5


def test_a_tiny_calibration_runs_resumes_and_reports(tmp_path):
    out = str(tmp_path / "cal")
    argv = ["--out", out, "--radii", "3.0", "--tyres", "linear", "--seeds", "4",
            "--episodes", "2", "--workers", "1"]
    assert calibrate.main(argv) == 0
    path = os.path.join(out, "cells", "plain__R3.00__linear__s4.json")
    with open(path) as f:
        data = json.load(f)
    assert len(data["records"]) == 2 and data["radius"] == 3.0
    for r in data["records"]:
        assert 1 <= r["length"] <= 500 and r["reset_steps"] >= 0
        assert r["collision"] == (r["length"] < 500)  # an episode ends in the wall or at 500
    mtime = os.path.getmtime(path)
    assert calibrate.main(argv) == 0  # a finished cell is not redone
    assert os.path.getmtime(path) == mtime
    assert os.path.isfile(os.path.join(out, "calibration.png"))
    with open(os.path.join(out, "calibration.md")) as f:
        assert "| plain | 3.00 | linear | 1 x 2 |" in f.read()


def test_bad_override_is_one_clear_line(capsys):
    with pytest.raises(SystemExit):
        calibrate.parse(["--mppi", "w_nothing=1"])
    assert "expected FIELD=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calibrate.parse(["--mppi", "w_clear=abc"])
    assert "is not a float" in capsys.readouterr().err
    assert calibrate.parse(["--mppi", "reset_until_restartable=false"]).mppi == {
        "reset_until_restartable": False}


def test_ablation_table_shows_each_switch_against_its_reference(tmp_path):
    def write(sub, records):
        os.makedirs(tmp_path / sub / "cells")
        with open(tmp_path / sub / "cells" / "c.json", "w") as f:
            json.dump(cell(1, records), f)
    write("reset__all_on", [rec(100.0, 50, 2.0, True, 40), rec(100.0, 50, 2.0, True, 60)])
    write("reset__reset_face_0", [rec(100.0, 50, 2.0, True, 90), rec(100.0, 50, 2.0, True, 1000,
                                                                     True)])
    table = calibrate.ablation_table(str(tmp_path)).splitlines()
    assert table[2].startswith("| nothing (reference) | plain linear | 1 x 2 |")
    assert "| 50 / 59 / 60 | 0 |" in table[2]
    # median 545 is +495 on the reference's 50; the capped reset is counted
    assert table[3].startswith("| reset_face_0 |") and "545 (+495)" in table[3]
    assert "/ 1000 | 1 |" in table[3]
    # each seed's mean return, and the commit the cells were run at
    assert "| 100 (+0) | 100 |" in table[3] and table[3].endswith(f"| {cell(1, [])['commit']} |")
