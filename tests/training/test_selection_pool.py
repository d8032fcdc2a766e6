"""Selection episodes on worker processes give what one process gives, in seed order."""

from __future__ import annotations

import numpy as np
import torch

from sim_client.config import CellConfig
from sim_client.scripted import scripted_action
from training.nets import Actor
from training.selection_pool import SelectionPool

SEEDS = [20000, 20001]


def _actor_spec() -> tuple[object, ...]:
    # An actor whose output is the scripted set point: the torch path, at the scripted pace.
    torch.manual_seed(3)
    actor = Actor((32, 32)).make_constant(scripted_action().astype(np.float64))
    return ("actor", (32, 32), {k: v.detach().numpy() for k, v in actor.state_dict().items()})


def test_two_workers_reproduce_one_process_seed_by_seed() -> None:
    cfg = CellConfig()
    w = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
    specs = [("constant", scripted_action()), _actor_spec()]
    serial, pooled = SelectionPool(cfg, workers=1), SelectionPool(cfg, workers=2)
    try:
        for spec in specs:
            one, two = serial.run(spec, w, SEEDS), pooled.run(spec, w, SEEDS)
            assert len(two) == len(SEEDS)
            for (s1, k1, n1), (s2, k2, n2) in zip(one, two, strict=True):
                np.testing.assert_array_equal(s1, s2)
                assert n1 == n2 > 0
                assert k1["collisions"] == k2["collisions"] and k1["placements"] == k2["placements"]
            # Different seeds are different episodes, so matching pairs mean seed order.
            assert not np.array_equal(two[0][0], two[1][0])
    finally:
        serial.close()
        pooled.close()
