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
