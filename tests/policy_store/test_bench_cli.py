"""`store` bench command: runs at small sizes and writes the expected JSON."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from policy_store.cli import app

from .conftest import ArchiveFactory

SMALL = ["--select-calls", "300", "--infer-calls", "200", "--loads", "2", "--no-pin-cpu"]


def test_bench_store_synthetic_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    res = CliRunner().invoke(
        app, ["store", "--entries", "6", "--files", "3", "--hidden", "32,32", *SMALL, "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "select(), nearest" in res.output and "load + validate" in res.output
    r = json.loads(out.read_text())
    for key in (
        "machine", "settings", "archive", "select_us", "inference_ms", "inference_switching_ms", "arena",
        "load_validate_s", "rss_mb", "torch", "targets", "meets_targets", "timestamp",
    ):  # fmt: skip
        assert key in r, key
    for mode in ("nearest", "utility"):
        s = r["select_us"][mode]
        assert s["n"] == 300 and 0 < s["p50"] <= s["p99"] <= s["max"]
    assert r["inference_ms"]["n"] == 200
    assert r["archive"] == {**r["archive"], "entries": 6, "files": 3, "n_obs": 49, "n_action": 10, "hidden": [32, 32]}
    assert len(r["load_validate_s"]["runs_s"]) == 2 and r["load_validate_s"]["median_s"] > 0
    assert r["settings"]["session"]["intra_op_num_threads"] == 1
    assert r["settings"]["session"]["enable_cpu_mem_arena"] is False
    t = r["torch"]
    if t is not None and "p50" in t:  # torch is optional at runtime
        assert t["max_abs_diff_vs_ort"] < 1e-4 and t["ratio_p50_torch_over_ort"] > 0


def test_bench_store_on_an_existing_archive(make_archive: ArchiveFactory, tmp_path: Path) -> None:
    arch = make_archive(n_entries=3)
    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["store", "--archive", str(arch), "--no-torch", *SMALL, "--json", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["archive"]["entries"] == 3 and r["archive"]["n_obs"] == 16
    assert r["torch"] == {"skipped": "--no-torch"}


def test_bench_store_rejects_bad_hidden() -> None:
    res = CliRunner().invoke(app, ["store", "--hidden", "a,b"])
    assert res.exit_code != 0
