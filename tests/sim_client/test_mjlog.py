"""MuJoCo's warnings reach logging and no MUJOCO_LOG.TXT is written."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim_client.mjlog import route_warnings_to_logging

MODEL = """<mujoco><worldbody><body><joint name="j"/><geom size=".1"/></body></worldbody>
<actuator><motor joint="j"/></actuator></mujoco>"""


def test_a_nan_control_is_logged_not_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)
    route_warnings_to_logging()
    m = mujoco.MjModel.from_xml_string(MODEL)
    d = mujoco.MjData(m)
    d.ctrl[0] = np.nan
    with caplog.at_level(logging.WARNING, logger="mujoco"):
        mujoco.mj_step(m, d)
    assert any("Nan, Inf or huge value in CTRL" in r.getMessage() for r in caplog.records)
    assert d.warning[mujoco.mjtWarning.mjWARN_BADCTRL].number == 1  # MuJoCo still counts it
    assert list(tmp_path.iterdir()) == []


def test_the_cli_installs_the_handler(tmp_path: Path) -> None:
    code = (
        "import sys, mujoco, numpy as np; sys.argv = ['apo-morl', '--help'];"
        "import apo_morl.cli as c\ntry:\n    c.main()\nexcept SystemExit:\n    pass\n"
        f"m = mujoco.MjModel.from_xml_string('''{MODEL}'''); d = mujoco.MjData(m); d.ctrl[0] = np.nan;"
        "mujoco.mj_step(m, d)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert "Nan, Inf or huge value in CTRL" in r.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
