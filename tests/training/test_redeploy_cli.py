"""`apo-morl compare --redeploy-from`: what the command line refuses before any run starts."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from apo_morl.cli import app


def _compare(*args: str) -> tuple[int, str]:
    # A wide terminal, so that rich does not wrap the message inside its box.
    res = CliRunner().invoke(
        app, ["compare", "--budget", "smoke", "--seeds", "1", "--no-progress", *args], env={"COLUMNS": "400"}
    )
    return res.exit_code, res.output


@pytest.fixture
def source(tmp_path: Path) -> Path:
    (tmp_path / "src" / "raw").mkdir(parents=True)
    return tmp_path / "src"


def test_a_directory_without_raw_files_is_refused(tmp_path: Path) -> None:
    code, out = _compare("--algos", "scripted", "--redeploy-from", str(tmp_path), "--out", str(tmp_path / "o"))
    assert code == 2
    assert "has no raw/: give an earlier compare's --out" in out
    assert not (tmp_path / "o").exists()


def test_writing_over_the_source_is_refused(source: Path) -> None:
    code, out = _compare("--algos", "scripted", "--redeploy-from", str(source), "--out", str(source / ".." / "src"))
    assert code == 2
    assert "give another --out" in out
    assert list((source / "raw").iterdir()) == []


def test_a_config_override_is_refused(source: Path, tmp_path: Path) -> None:
    code, out = _compare(
        "--algos",
        "apo-morl",
        "--apo-set",
        "prior_coef=0.2",
        "--redeploy-from",
        str(source),
        "--out",
        str(tmp_path / "o"),
    )
    assert code == 2
    assert "--apo-set changes training; redeploying trains nothing" in out


def test_an_algorithm_without_a_rule_to_rebuild_is_refused_by_name(source: Path, tmp_path: Path) -> None:
    code, out = _compare("--algos", "scripted,ppo,sac", "--redeploy-from", str(source), "--out", str(tmp_path / "o"))
    assert code == 2
    assert "ppo, sac cannot be deployed again without training" in out
    assert "choose from scripted, apo-morl" in out
