"""The ONNX checks of an archive, run in a child process (`python -m policy_store.check`).

For a process that must not import ONNX Runtime (the edge service's interface
process): `check_sessions` runs `load_archive` in a short-lived child, which
builds every session and warms every entry up, and raises the ArchiveError the
child met with the same message. The child's memory goes with it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from policy_store.errors import ArchiveError, rebuild
from policy_store.index import LayoutsLike, coerce_layouts

#: s for the child: importing ONNX Runtime and building the sessions on a busy box.
CHECK_TIMEOUT = 120.0
_ROOT = Path(__file__).resolve().parent.parent  # where `policy_store` is importable from


def check_sessions(path: str | Path, expected_layouts: LayoutsLike, expected_config_hash: str | None = None) -> None:
    """`load_archive(path, ...)` in a child process; its ArchiveError here, or None when the archive loads."""
    request = {
        "path": str(path),
        "layouts": coerce_layouts(expected_layouts).model_dump(mode="json"),
        "config_hash": expected_config_hash,
    }
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(_ROOT), os.environ.get("PYTHONPATH")]))}
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "policy_store.check"],
            input=json.dumps(request),
            capture_output=True,
            text=True,
            timeout=CHECK_TIMEOUT,
            env=env,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise ArchiveError(f"checking the graphs took longer than {CHECK_TIMEOUT:g} s", path) from None
    try:
        result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = " ".join(proc.stderr.split())[-300:]
        raise ArchiveError(f"the graph check failed (exit {proc.returncode}): {tail}", path) from None
    if not result["ok"]:
        raise rebuild(result["kind"], result["reason"], result["path"])


def _child() -> int:
    from policy_store.loader import load_archive

    request = json.loads(sys.stdin.read())
    try:
        load_archive(request["path"], request["layouts"], request["config_hash"])
        result: dict[str, Any] = {"ok": True}
    except ArchiveError as exc:
        path = str(exc.path) if exc.path is not None else None
        result = {"ok": False, "kind": type(exc).__name__, "reason": exc.reason, "path": path}
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(_child())
