"""`apo-morl compare` writes raw JSON, tables and plots (the Ray path: test_compare_ray.py)."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from training.redeploy import RedeployError, deploy_rule, keep, redeploy_one

#: The algorithms of these tests' smoke comparison.
ALGOS = "apo-morl,apo-morl-utility,scripted,nsga2"


def _compare(out: Path, *extra: str, algos: str = ALGOS) -> subprocess.CompletedProcess[str]:
    """`apo-morl compare` on the smoke budget, 2 seeds, into `out`."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "compare",
            "--algos",
            algos,
            "--seeds",
            "2",
            "--budget",
            "smoke",
            "--out",
            str(out),
            "--no-progress",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )


@pytest.mark.slow
def test_compare_local_pool(tmp_path: Path) -> None:
    res = _compare(tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert len(list((tmp_path / "raw").glob("*.json"))) == 8
    md = (tmp_path / "results.md").read_text()
    assert "| apo-morl | 2 |" in md and "Mann-Whitney" in md and "Cohen's d" in md
    assert "apo-morl serves" in md and "with snapshot 0" in md
    # Wins, ties and losses against the scripted controller cover the 3 smoke preferences.
    m = re.search(r"\| apo-morl \| 2 \| (\d+) / (\d+) / (\d+) \|", md)
    assert m is not None and sum(int(x) for x in m.groups()) == 3, md
    assert "| scripted | 2 | (baseline) |" in md
    # The bars: nsga2 is judged, spea2 (not in this comparison) is not, 2 seeds miss the 10 asked for.
    assert "## The bars" in md and "| apo-morl | mean hypervolume >= nsga2's |" in md
    assert "| apo-morl | mean utility >= spea2's | spea2 not compared | not judged |" in md
    assert "| apo-morl | 10 training seeds | 2 | **missed** |" in md
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert {r["algorithm"] for r in rows} == {"apo-morl", "apo-morl-utility", "scripted", "nsga2"}
    for png in ("hv_boxplot.png", "convergence.png", "front_projections.png", "parallel_coordinates.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A second call finds every run done and only rebuilds the tables.
    again = _compare(tmp_path)
    assert again.returncode == 0
    # Deployed again without training, on the same cell, from the kept inputs alone (run.json,
    # learned snapshots, fronts; no checkpoints): every front exactly as measured.
    kept = tmp_path / "kept"
    written = keep(tmp_path, kept)
    assert not list(kept.rglob("checkpoint.pt")) and len(list((kept / "raw").glob("*.json"))) == 8
    assert kept / "kept" / "nsga2" / "seed1" / "nsga2_front.npz" in written and not (kept / "runs").exists()
    run = json.loads((kept / "kept" / "apo-morl" / "seed0" / "run.json").read_text())
    snapshots = torch.load(kept / "kept" / "apo-morl" / "seed0" / "snapshots.pt", weights_only=True)
    learned = {e["snapshot"] for e in run["archive"]} - {int(k) for k in run["constants"]}
    assert {int(k) for k in snapshots} == learned  # set points deploy from run.json's constants
    redeployed = tmp_path / "redeployed"
    res = _compare(redeployed, "--redeploy-from", str(kept))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    for src in sorted((tmp_path / "raw").glob("*.json")):
        old, new = json.loads(src.read_text()), json.loads((redeployed / "raw" / src.name).read_text())
        assert new["front"]["labels"] == old["front"]["labels"] and new["front"]["points"] == old["front"]["points"]
        assert new["redeployed"]["source"] == str(kept / "raw" / src.name) and new["redeployed"]["code_commit"]
        assert all(new[k] == old[k] for k in ("code_commit", "machine", "train_wall_s", "info"))
    assert "Deployed again without training" in (redeployed / "results.md").read_text()
    # A source whose run directory deploys another policy than its raw file names is refused.
    raw = json.loads((tmp_path / "raw" / "nsga2_seed0.json").read_text())
    raw["front"]["labels"][1] = "individual99"
    (tmp_path / "raw" / "nsga2_seed0.json").write_text(json.dumps(raw))
    with pytest.raises(RedeployError, match=r"deploys individual\d+ at preference 1, the source individual99"):
        redeploy_one("nsga2", 0, tmp_path, tmp_path / "tampered")
    assert not (tmp_path / "tampered" / "raw").exists()


def test_redeploy_refuses_what_it_cannot_rebuild(tmp_path: Path) -> None:
    (tmp_path / "src" / "raw").mkdir(parents=True)
    with pytest.raises(RedeployError, match="ppo cannot be deployed again without training"):
        deploy_rule("ppo", tmp_path / "src" / "runs", 0)
    with pytest.raises(RedeployError, match="spea2 seed 3 has not finished"):
        redeploy_one("spea2", 3, tmp_path / "src", tmp_path / "out")
    (tmp_path / "src" / "raw" / "scripted_seed0.json").write_text(json.dumps({"budget": "smoke"}))
    with pytest.raises(RedeployError, match="ran on the smoke budget, not small: give --budget smoke"):
        redeploy_one("scripted", 0, tmp_path / "src", tmp_path / "out", "small")
    # Runs the source has not finished are left out, by name; with none left there is nothing to tabulate.
    (tmp_path / "src" / "raw" / "scripted_seed0.json").unlink()
    res = _compare(tmp_path / "out", "--redeploy-from", str(tmp_path / "src"), algos="scripted")
    assert "has not finished 2 of the runs asked for; left out: scripted/0, scripted/1" in res.stderr
    assert res.returncode == 1 and "no finished runs of scripted" in res.stdout, res.stdout + res.stderr[-3000:]


def test_no_run_writes_interim_tables_from_the_finished_runs_only(tmp_path: Path) -> None:
    import shutil

    raw = Path(__file__).resolve().parents[2] / "docs" / "results" / "compare_small_interim_1225" / "raw"
    (tmp_path / "raw").mkdir()
    for algo in ("scripted", "spea2"):
        shutil.copy(raw / f"{algo}_seed0.json", tmp_path / "raw")
    res = _compare(tmp_path, "--no-run")  # asks for apo-morl, scripted and nsga2 on 2 seeds
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert not (tmp_path / "runs").exists()  # nothing trained
    md = (tmp_path / "results.md").read_text()
    assert "| scripted | 1 |" in md and "nsga2" not in md.split("## Hypervolume")[1].split("##")[0]
    assert "| apo-morl | 10 training seeds | 0 | not judged |" in md
