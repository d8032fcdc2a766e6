"""The latency benchmark: its numpy floor computes what ONNX Runtime computes, and a short run reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.bench import _graph_program, _numpy_forward, format_table, summarise
from tests.service.conftest import make_archive

DEFAULT_ARCHIVE = Path(__file__).resolve().parents[2] / "policy_store" / "default_archive"


def test_numpy_forward_matches_onnxruntime(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", 1)
    path = next((archive / "policies").glob("*.onnx"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(3).uniform(-2, 2, size=(16, sess.get_inputs()[0].shape[1])).astype(np.float32)
    want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    got = _numpy_forward(_graph_program(path))(x)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_numpy_forward_runs_the_trained_actor_graph(tmp_path: Path) -> None:
    """The trainer's actor is a DAG (a set-point branch on the weights plus a residual on the state)."""
    torch = pytest.importorskip("torch")
    from training.export import export_actor
    from training.nets import Actor

    torch.manual_seed(4)
    path = tmp_path / "actor.onnx"
    export_actor(Actor(), path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(4).uniform(0, 1, size=(8, sess.get_inputs()[0].shape[1])).astype(np.float32)
    want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    np.testing.assert_allclose(_numpy_forward(_graph_program(path))(x), want, atol=1e-5)


def test_numpy_forward_runs_a_constant_set_point_graph() -> None:
    """The default archive's set points are exported as constants (Shape, Concat, Expand)."""
    path = sorted(DEFAULT_ARCHIVE.glob("*.onnx"))[0]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 5):
        x = np.random.default_rng(5).uniform(0, 1, size=(batch, sess.get_inputs()[0].shape[1])).astype(np.float32)
        want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
        got = _numpy_forward(_graph_program(path))(x)
        assert got.shape == want.shape == (batch, 5)
        np.testing.assert_allclose(got, want, atol=1e-7)


def test_summarise_percentiles() -> None:
    s = summarise(np.arange(1, 1001) / 1000.0)  # 1 ms .. 1000 ms
    assert s["n"] == 1000
    assert s["max"] == 1000.0
    assert abs(s["p50"] - 500.5) < 1e-9
    assert 990 < s["p99"] < 991
    assert summarise([]) == {"n": 0}


def test_short_run_reports_every_series(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", 8)
    out = tmp_path / "lat.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "bench",
            "latency",
            "--archive",
            str(archive),
            "--duration",
            "6",
            "--warmup",
            "1",
            "--subscribers",
            "2",
            "--rate",
            "10",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "switch, OPC UA" in r.stdout and "missed deadlines" in r.stdout
    res = json.loads(out.read_text())
    assert res["inference_ms"]["onnxruntime"]["n"] == 20_000
    assert res["tick_compute_ms"]["n"] >= 80  # about 120 ticks in 6 s
    assert res["switch_rest_ms"]["n"] >= 3 and res["switch_opcua_ms"]["n"] >= 3
    assert 0 < res["switch_rest_ms"]["max"] < 1000
    assert res["rest_request_ms"]["n"] >= 50 and res["rest_errors"] == 0
    assert len(res["opcua_notifications_per_subscriber"]) == 2
    assert min(res["opcua_notifications_per_subscriber"]) > 50
    assert 50 < res["rss_mb"]["max"] < 2048
    assert "inference, ONNX Runtime" in format_table(res)
