"""Does a change to the cell change episodes? Run the same policies on the same seeds, then compare.

Run the file by its path, with PYTHONPATH naming the checkout whose cell to play (a
worktree of the commit before the change, then this one), so that only the cell differs:

    PYTHONPATH=/work/old python training/episode_diff.py run policy_store/default_archive \
        --first 61000 --seeds 10 --out old.json
    PYTHONPATH=. python training/episode_diff.py run policy_store/default_archive \
        --first 61000 --seeds 10 --out new.json
    python training/episode_diff.py compare old.json new.json

`run` plays the scripted set point and one entry per distinct ONNX file of an archive, as
deployed (training.evaluate.run_episodes), and writes every episode's scores and KPIs;
`compare` counts the episodes that are identical to the bit and lists the others. It
measured the cell fix of 2026-12-25 (docs/training.md, "The comparison stays on the cell").
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

SCRIPTED = "scripted"


def distinct_entries(archive: Path) -> list[str]:
    """The scripted set point and the first entry of each distinct ONNX file of `archive`."""
    manifest = json.loads((archive / "manifest.json").read_text())
    seen: set[str] = set()
    ids = [SCRIPTED]
    for e in manifest["entries"]:
        if e["file"] not in seen:
            seen.add(e["file"])
            ids.append(e["id"])
    return ids


def _episodes(archive: str, entry_id: str, seeds: Sequence[int]) -> list[dict[str, Any]]:
    # Written out rather than taken from training.assess: this runs against an older
    # checkout's packages too, so it may use only what those already had (run_episodes,
    # PolicyStore, FixedAction), not a helper added since.
    from policy_store import PolicyStore
    from sim_client.cell import Cell
    from sim_client.config import CellConfig
    from sim_client.layout import layouts_dict
    from sim_client.scripted import scripted_action
    from training.baselines.evolutionary import FixedAction
    from training.evaluate import run_episodes

    cell = Cell(CellConfig())
    if entry_id == SCRIPTED:
        policy: Any = FixedAction(scripted_action())
        weights = np.full(6, 1.0 / 6.0)
    else:
        store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
        policy = next(e for e in store.load(archive).entries if e.id == entry_id)
        weights = policy.weights
    return [
        {"seed": s, "scores": sc.tolist(), "kpis": k}
        for s, (sc, k) in zip(seeds, run_episodes(policy, weights, seeds, cell), strict=True)
    ]


def run(
    archive: Path, seeds: Sequence[int], workers: int = 1, entries: Sequence[str] | None = None
) -> dict[str, list[dict[str, Any]]]:
    """Every episode of the scripted set point and of the archive's distinct policies (or of
    `entries`) on `seeds`."""
    ids = list(entries) if entries is not None else distinct_entries(archive)
    with ProcessPoolExecutor(workers) as ex:
        out = ex.map(_episodes, [str(archive)] * len(ids), ids, [list(seeds)] * len(ids))
        return dict(zip(ids, out, strict=True))


def compare(old: dict[str, list[dict[str, Any]]], new: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Identical episodes (scores and KPIs to the bit) and, for the others, the largest score change."""
    if old.keys() != new.keys():
        raise ValueError(f"the two runs played different policies: {sorted(old)} and {sorted(new)}")
    same, changed = 0, []
    for pid, episodes in old.items():
        for a, b in zip(episodes, new[pid], strict=True):
            if a["seed"] != b["seed"]:
                raise ValueError(f"{pid}: seed {a['seed']} against {b['seed']}: not the same episodes")
            if a == b:
                same += 1
                continue
            delta = float(np.max(np.abs(np.subtract(b["scores"], a["scores"]))))
            changed.append({"policy": pid, "seed": a["seed"], "max_score_change": delta})
    return {"episodes": same + len(changed), "identical": same, "changed": changed}


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="play the policies and write their episodes")
    r.add_argument("archive", type=Path)
    r.add_argument("--first", type=int, required=True, help="first episode seed")
    r.add_argument("--seeds", type=int, default=10)
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare", help="count identical episodes of two runs")
    c.add_argument("old", type=Path)
    c.add_argument("new", type=Path)
    a = p.parse_args(argv)
    if a.cmd == "run":
        res = run(a.archive, range(a.first, a.first + a.seeds), a.workers)
        a.out.write_text(json.dumps(res, default=float))
        import sim_client

        where = Path(sim_client.__file__).resolve().parent
        print(f"{sum(len(v) for v in res.values())} episodes of {len(res)} policies in {a.out}; cell from {where}")
    else:
        d = compare(json.loads(a.old.read_text()), json.loads(a.new.read_text()))
        print(f"{d['identical']} of {d['episodes']} episodes identical")
        for ch in d["changed"]:
            print(f"  {ch['policy']} seed {ch['seed']}: largest score change {ch['max_score_change']:.4f}")


if __name__ == "__main__":
    main()
