"""A run records the commit of the checkout it ran in, and says when that checkout was edited."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from training.provenance import code_commit

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True).stdout.strip()


def test_a_clean_checkout_gives_its_commit_and_an_edited_one_says_dirty(tmp_path: Path) -> None:
    _git(tmp_path, "init", "-q")
    (tmp_path / "cell.py").write_text("GAP = 0.008\n")
    _git(tmp_path, "add", "cell.py")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "cell")
    head = _git(tmp_path, "rev-parse", "--short=12", "HEAD")
    assert code_commit(tmp_path) == head
    (tmp_path / "notes.txt").write_text("untracked files do not change the code\n")
    assert code_commit(tmp_path) == head
    (tmp_path / "cell.py").write_text("GAP = 0.010\n")
    assert code_commit(tmp_path) == head + "+dirty"


def test_outside_a_checkout_there_is_no_commit(tmp_path: Path) -> None:
    assert code_commit(tmp_path) is None
