"""The store is a runtime dependency of the edge service: no torch, no other package of this repository."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_no_torch_and_no_sibling_packages_at_import() -> None:
    code = (
        "import sys, policy_store, policy_store.cli, policy_store.bench, policy_store.synthetic\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'sim_client', 'training', 'service'))\n"
        "print(bad)\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False
    )
    assert res.returncode == 0, res.stdout + res.stderr
