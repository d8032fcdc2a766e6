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


def test_a_manifest_store_selects_like_a_full_one_without_importing_onnxruntime(tmp_path: Path) -> None:
    from policy_store.synthetic import build_archive, synthetic_layouts

    layouts = synthetic_layouts()
    build_archive(tmp_path / "a", 12, layouts, seed=3)
    code = (
        "import json, sys\n"
        "import numpy as np\n"
        "from policy_store import ManifestStore\n"
        "from policy_store.synthetic import synthetic_layouts\n"
        f"store = ManifestStore(synthetic_layouts())\n"
        f"store.load({str(tmp_path / 'a')!r})\n"
        "rng = np.random.default_rng(0)\n"
        "picks = [store.select(w, m).id for w in rng.dirichlet(np.ones(6), 50) for m in ('nearest', 'utility')]\n"
        "print(json.dumps(picks))\n"
        "assert not [m for m in sys.modules if m.split('.')[0] == 'onnxruntime']\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False
    )
    assert res.returncode == 0, res.stdout + res.stderr
    import json

    import numpy as np

    from policy_store import PolicyStore

    full = PolicyStore(layouts)
    full.load(tmp_path / "a")
    rng = np.random.default_rng(0)
    expected = [full.select(w, m).id for w in rng.dirichlet(np.ones(6), 50) for m in ("nearest", "utility")]
    assert json.loads(res.stdout) == expected


def test_read_archive_refuses_what_load_archive_refuses_before_the_graphs(tmp_path: Path) -> None:
    import pytest

    from policy_store import ChecksumMismatchError, load_archive, read_archive
    from policy_store.synthetic import build_archive, synthetic_layouts

    layouts = synthetic_layouts()
    a = tmp_path / "a"
    build_archive(a, 3, layouts)
    p = next(a.rglob("*.onnx"))
    p.write_bytes(p.read_bytes() + b"\0")
    with pytest.raises(ChecksumMismatchError) as lite:
        read_archive(a, layouts)
    with pytest.raises(ChecksumMismatchError) as full:
        load_archive(a, layouts)
    assert str(lite.value) == str(full.value)
