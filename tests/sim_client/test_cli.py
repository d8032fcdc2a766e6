"""`apo-morl sim ...` end to end in a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apo_morl", *args], capture_output=True, text=True, timeout=600, check=False
    )


def test_sim_run_prints_kpis_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "kpis.json"
    res = _cli("sim", "run", "--controller", "scripted", "--episodes", "1", "--seed", "1000", "--json", str(out))
    assert res.returncode == 0, res.stderr
    assert "parts/h" in res.stdout and "J/placement" in res.stdout
    payload = json.loads(out.read_text())
    assert len(payload["episodes"]) == 1
    agg = payload["aggregate"]
    for key in (
        "cycle_time_s",
        "placements_per_hour",
        "success_rate_overall",
        "classification_accuracy",
        "placement_error_mm",
        "placement_error_p95_mm",
        "energy_per_placement_j",
        "collisions",
        "min_separation_m",
    ):
        assert key in agg


def test_sim_run_rejects_unknown_controller() -> None:
    res = _cli("sim", "run", "--controller", "magic", "--episodes", "1")
    assert res.returncode != 0
    assert "unknown controller" in (res.stderr + res.stdout)


def test_sim_render_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "cell.png"
    res = _cli("sim", "render", "--out", str(out), "--time", "1", "--width", "320", "--height", "240")
    assert res.returncode == 0, res.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    img = Image.open(out)
    assert img.size == (320, 240)
    colors = img.getcolors(maxcolors=320 * 240)  # getdata() is deprecated from Pillow 13
    assert colors is not None and len(colors) > 50  # a real scene, not a blank frame


def test_sim_bench_reports_steps_per_second(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    res = _cli("sim", "bench", "--episodes", "1", "--full-scene-ticks", "40", "--json", str(out))
    assert res.returncode == 0, res.stderr
    payload = json.loads(out.read_text())
    assert payload["episodes"]["steps_per_s"] > 0
    assert payload["full_scene"]["steps_per_s"] > 0
