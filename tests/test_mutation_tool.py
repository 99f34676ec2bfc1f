"""tools/mutation.py without running mutmut (a dev tool, not installed in CI): its targets
point at code and tests that exist, and its fast selections hold no end-to-end run."""
import importlib.util
import os
import re
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("mutation", os.path.join(REPO, "tools", "mutation.py"))
mutation = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mutation)


@pytest.mark.parametrize("target", sorted(mutation.TARGETS))
def test_targets_name_existing_files_and_functions(target):
    path, tests, patterns = mutation.TARGETS[target]
    assert os.path.isfile(os.path.join(REPO, path))
    files = [t for t in tests if t.endswith(".py")]
    assert files and all(os.path.isfile(os.path.join(REPO, t)) for t in files)
    source = open(os.path.join(REPO, path)).read()
    for p in patterns or []:  # mutmut names: module.x_function / module.xǁClassǁmethod
        m = re.match(r"[\w.]+\.x(?:ǁ(\w+)ǁ(?:(\w+?)__mutmut_)?\*|_(\w*?)(?:__mutmut_)?\*)$", p)
        assert m, p
        cls, method, fn = m.groups()
        if cls:  # the class, and the method inside it
            assert f"class {cls}" in source, p
            body = re.split(rf"\nclass {cls}\b", source, maxsplit=1)[1].split("\nclass ", 1)[0]
            assert not method or f"    def {method}(" in body, p
        else:
            assert not fn or f"def {fn}(" in source, p
    cfg = mutation.setup_cfg(path, tests)
    assert f"only_mutate =\n    {path}\n" in cfg and "[mutmut]" in cfg


@pytest.mark.parametrize("target", ["sac", "ppo", "tdmpc2"])
def test_learner_selections_are_unit_tests_only(target):
    _, tests, _ = mutation.TARGETS[target]
    # collection only: seconds, but minutes on a starved machine
    p = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-o", "addopts=",
                        *tests], cwd=REPO, capture_output=True, text=True, timeout=600)
    names = [x for x in p.stdout.splitlines() if "::" in x]
    assert len(names) >= 8, p.stdout
    slow = ("training", "resume", "ctrl_c", "eval_", "bad_input", "residual_with", "hard_target",
            "buffer_holds", "checkpoint_of")
    assert not [n for n in names if any(s in n for s in slow)]


def test_unknown_target_is_one_line():
    p = subprocess.run([sys.executable, os.path.join(REPO, "tools", "mutation.py"), "nosuch"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and p.stderr.strip().splitlines() == [
        f"error: unknown target 'nosuch'; choose from {', '.join(mutation.TARGETS)}"]


def test_report_tables_saved_results_with_their_survivors(tmp_path, monkeypatch):
    r = {"target": "mdp", "file": "envs/mdp.py", "killed": 425, "counted": 443, "timeouts": 2,
         "score": 100.0 * 425 / 443, "message": 1, "score_behaviour": 100.0 * 425 / 442,
         "seconds": 138.0, "load": 3.5, "commit": "abc1234", "date": "2026-12-17",
         "survivors": [["envs.mdp.xǁResetFreeEnvǁstep__mutmut_12", "survived", False,
                        ["-    a = x.reshape(-1)", "+    a = x.reshape(-2)"]]]}
    text = mutation.report([r])
    row = [x for x in text.splitlines() if x.startswith("| `mdp`")]
    assert row == ["| `mdp` | `envs/mdp.py` | abc1234 | 2026-12-17 | 443 | 425 (2 by timeout) | "
                   "95.9% | 96.2% | 2.3 min (3.5) |"]
    assert "- survived: `envs.mdp.xǁResetFreeEnvǁstep__mutmut_12`" in text
    assert "  `+ a = x.reshape(-2)`" in text
    # saved and loaded back as the report reads them
    monkeypatch.setattr(mutation, "RESULTS", str(tmp_path))
    mutation.save(r)
    assert mutation.load_results(["mdp"]) == [r]
    with pytest.raises(SystemExit, match="no saved result for sim"):
        mutation.load_results(["sim"])
