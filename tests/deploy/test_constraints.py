"""deploy/constraints-runtime.txt pins the whole runtime closure, at the versions of the venv the tests run in."""

from __future__ import annotations

from tests.deploy import constraints as c


def test_pins_are_exact_and_commented() -> None:
    text = c.CONSTRAINTS.read_text()
    assert "python -m tests.deploy.constraints" in text, "the file must say how to regenerate it"
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    assert lines and all(ln.count("==") == 1 and ";" not in ln for ln in lines), lines


def test_pins_match_this_venv() -> None:
    """Every runtime dependency (and theirs) pinned, nothing else, each at the version installed here.

    Fails after a dependency change in pyproject.toml or an upgrade of the venv: regenerate with
    `.venv/bin/python -m tests.deploy.constraints > deploy/constraints-runtime.txt`.
    """
    pinned, installed = c.read(), c.runtime_closure()
    assert pinned == installed, {
        "missing": sorted(set(installed) - set(pinned)),
        "extra": sorted(set(pinned) - set(installed)),
        "differ": {n: (pinned[n], installed[n]) for n in set(pinned) & set(installed) if pinned[n] != installed[n]},
    }
    assert pinned["mujoco"] == installed["mujoco"]  # the one that drifted (4.0.1 -> 4.1.0) between two builds
