"""Which code a run came from: the commit of the checkout it ran in.

The cell's configuration hash says which cell parameters a run used, not which code:
a fix in the controller or the cell's accounting leaves it alone (the comparison of
2026-12-25 ran on 09fa809 while a fix landed). Recorded beside the machine.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

#: The checkout this module lives in (an installed wheel has none).
_ROOT = Path(__file__).resolve().parent.parent


def code_commit(root: Path = _ROOT) -> str | None:
    """Short commit of the checkout at `root`, '+dirty' when tracked files differ from it; None outside git."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")
