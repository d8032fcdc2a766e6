"""What the seed decides in precision: every placement's error by part kind, and other definitions.

`python -m training.placement_study ARCHIVE --first 72000 --seeds 40 --out FILE`
runs the scripted set point and each distinct policy of an exported archive
(as `apo-morl assess` does: deployed timing and safety filter, each entry on its
own weights) on consecutive seeds, records every placement's part kind and its
position and pose errors, and reports the policy / seed / residual split of the
precision score under several definitions (docs/objectives.md). Use a retired
seed block: the study is not a calibration. `--no-camera-noise` runs the same
episodes with the camera's position and yaw noise at zero (the archive is still
checked against today's cell), to see how much of the split the noise makes.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from training.variance import two_way_split


class Placement(NamedTuple):
    """One correct placement: the part's kind, its position error and its pose error (mm)."""

    kind: str
    position_mm: float
    pose_mm: float


Episode = list[Placement]
#: A definition turns an episode's placements (and every kind's mean pose error) into an error, mm.
Definition = Callable[[Episode, dict[str, float]], float]

DEFINITIONS: dict[str, Definition] = {
    "mean pose error (the score)": lambda ep, _: float(np.mean([p.pose_mm for p in ep])),
    "median pose error": lambda ep, _: float(np.median([p.pose_mm for p in ep])),
    "mean position error": lambda ep, _: float(np.mean([p.position_mm for p in ep])),
    "mean of the kinds' means": lambda ep, _: float(
        np.mean([np.mean([p.pose_mm for p in ep if p.kind == k]) for k in sorted({p.kind for p in ep})])
    ),
    "relative to the kind's mean": lambda ep, by_kind: float(np.mean([p.pose_mm / by_kind[p.kind] for p in ep])),
}


def kind_means(episodes: Sequence[Episode]) -> dict[str, float]:
    """Mean pose error of each part kind over all episodes."""
    kinds = sorted({p.kind for ep in episodes for p in ep})
    return {k: float(np.mean([p.pose_mm for ep in episodes for p in ep if p.kind == k])) for k in kinds}


def seed_shares(table: Sequence[Sequence[Episode]], worst_mm: float) -> dict[str, dict[str, float]]:
    """Policy / seed / residual shares of 1 - error / worst_mm under each definition, over a (policies, seeds) table."""
    by_kind = kind_means([ep for row in table for ep in row])
    out = {}
    for name, f in DEFINITIONS.items():
        # (The shares do not change with the scale: the relative definition needs none.)
        scores = np.array([[1.0 - f(ep, by_kind) / worst_mm for ep in row] for row in table])
        split = two_way_split(scores)
        out[name] = {"policy": split.policy, "seed": split.seed, "residual": split.residual}
    return out


def _placements(archive: str, entry_id: str, seeds: Sequence[int], camera_noise: bool = True) -> list[Episode]:
    from policy_store import PolicyStore
    from sim_client.cell import Cell
    from sim_client.config import CellConfig
    from sim_client.control import DeployedPolicy
    from sim_client.layout import OBJECTIVES, layouts_dict
    from sim_client.scripted import scripted_action
    from training.baselines.evolutionary import FixedAction

    cell = Cell(CellConfig() if camera_noise else CellConfig(sensor_noise=0.0, yaw_noise_deg=0.0))
    policy: Any
    if entry_id == "scripted":
        policy, weights = FixedAction(scripted_action()), np.full(len(OBJECTIVES), 1.0 / len(OBJECTIVES))
    else:
        store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
        entry = next(e for e in store.load(archive).entries if e.id == entry_id)
        policy, weights = entry, entry.weights
    stack = DeployedPolicy(cell)
    episodes = []
    for seed in seeds:
        stack.run_episode(policy, seed, weights)
        k = cell.kpi
        episodes.append([Placement(*t) for t in zip(k.placed_kinds, k.pos_errors_mm, k.pose_errors_mm, strict=True)])
    return episodes


def study(archive: Path, seeds: Sequence[int], workers: int = 2, camera_noise: bool = True) -> dict[str, Any]:
    """Placements of the scripted set point and the archive's distinct policies on `seeds`, and the splits."""
    from policy_store import PolicyStore
    from sim_client.config import CellConfig
    from sim_client.layout import layouts_dict
    from training.assess import weight_blind

    store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
    ids, seen = ["scripted"], set()
    for e in store.load(archive).entries:
        key = e.file if weight_blind(e) else e.id
        if key not in seen:
            seen.add(key)
            ids.append(e.id)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        n = len(ids)
        table = list(pool.map(_placements, [str(archive)] * n, ids, [list(seeds)] * n, [camera_noise] * n))
    flat = [ep for row in table for ep in row]
    kinds = kind_means(flat)
    counts = {k: sorted({sum(p.kind == k for p in ep) for ep in flat}) for k in kinds}
    return {
        "archive": str(archive),
        "policies": ids,
        "seeds": list(seeds),
        "camera_noise": camera_noise,
        "pose_error_by_kind_mm": kinds,
        "placements_per_episode_by_kind": counts,
        "seed_share": seed_shares(table, CellConfig().scales.precision_worst),
    }


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive", type=Path)
    ap.add_argument("--first", type=int, default=72_000, help="first seed (default: the retired 72 000 block)")
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-camera-noise", action="store_true", help="the camera's position and yaw noise at zero")
    ap.add_argument("--out", type=Path, help="write the report here as JSON")
    args = ap.parse_args(argv)
    report = study(args.archive, range(args.first, args.first + args.seeds), args.workers, not args.no_camera_noise)
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
