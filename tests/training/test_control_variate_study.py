"""The control-variate study judges both estimates against recorded fresh means."""

from __future__ import annotations

import numpy as np

from training.assess import SCRIPTED
from training.control_variate_study import judge


def test_a_shared_block_shift_misses_with_the_plain_mean_and_not_with_the_control_variate() -> None:
    rng = np.random.default_rng(0)
    true = {SCRIPTED: 0.45, "a": 0.5, "b": 0.6}
    common = rng.normal(0.0, 0.01, (30, 6)) + 0.015  # the held-out block sits +0.015 high for everyone
    cert = {k: m + common + rng.normal(0.0, 0.002, (30, 6)) for k, m in true.items()}
    reference = 0.45 + rng.normal(0.0, 0.01, (2000, 6))  # a long-run mean known to 0.0002
    fresh = {"a": [0.5] * 6, "b": [0.6] * 6, "b2": [0.6] * 6}
    out = judge(cert, reference, fresh, {"a": "a", "b": "b", "b2": "b"})
    assert out["plain"]["pairs"] == 18 and out["plain"]["inside"] == 0
    assert (
        out["control_variate"]["inside"] >= 14
        and out["control_variate"]["rms_error"] < 0.003 < out["plain"]["rms_error"]
    )
    assert np.allclose(out["shift_removed"], 0.015, atol=0.005)
