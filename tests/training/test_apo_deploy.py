"""The comparison's deployment of an APO-MORL archive (training.baselines.apo.make_deploy)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import layout
from training.baselines.apo import make_deploy
from training.export import random_observations
from training.nets import Actor

AT_BOUND = np.array([0.2594, -0.8767, -0.4384, -1.0, -0.5907], dtype=np.float32)


def test_a_set_point_is_deployed_as_the_action_the_race_ran() -> None:
    snapshots = {4: Actor().make_constant(AT_BOUND.astype(np.float64)).state_dict(), 9: Actor().state_dict()}
    w = np.full(6, 1 / 6)
    entries = [
        {"snapshot": 4, "weights": w.tolist(), "mean": [0.6] * 6, "label": "setpoint3", "weight_blind": True},
        {"snapshot": 9, "weights": [0.75, 0.05, 0.05, 0.05, 0.05, 0.05], "mean": [0.5] * 6, "label": "rl-e9"},
    ]
    obs = random_observations(1)[0]
    exact = make_deploy(entries, snapshots, (256, 256, 256), "nearest", {4: AT_BOUND})(w)
    np.testing.assert_array_equal(exact.policy.act(obs), AT_BOUND)
    # Without run.json's constants the snapshot's prior stops 0.001 short of the bound.
    short = make_deploy(entries, snapshots, (256, 256, 256), "nearest")(w)
    assert short.policy.act(obs)[3] == pytest.approx(-0.999, abs=1e-6)
    learned = make_deploy(entries, snapshots, (256, 256, 256), "nearest", {4: AT_BOUND})(
        np.array(entries[1]["weights"])
    )
    assert learned.label.endswith("rl-e9") and learned.policy.act(obs).shape == (layout.ACTION.size,)
