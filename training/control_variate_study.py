"""Which certified estimate predicts an archive's fresh means: the plain mean or the control variate.

`python -m training.control_variate_study ARCHIVE --assessment FILE --out FILE`
runs, as `apo-morl assess` does (deployed timing and safety filter, each entry on
its own weights), every distinct policy of an exported archive and the scripted set
point on the certification's held-out seeds, and the scripted set point on the
reference block. From those episodes it builds both estimates that
training.certify can store (the plain mean, and the control variate) with the
certification's own code, and judges each against the fresh means of a recorded
assessment (`apo-morl assess --out`) of the same archive: the share of entry x
objective pairs inside the CI, and the error. The fresh means do not depend on the
stored estimates, so a recorded assessment serves. The episodes are kept in the
output file, and a second run with the same file reuses them. docs/training.md
("The control variate") has the result of 2026-12-24.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from sim_client.layout import OBJECTIVES
from training.assess import SCRIPTED, _episodes, weight_blind
from training.certify import ControlVariate, _estimate
from training.seeds import CERTIFICATION_SEEDS, REFERENCE_SEEDS


def distinct(archive: Path) -> dict[str, str]:
    """Entry id -> the id of the entry that runs for it (weight-blind graphs shared), as assess counts."""
    from policy_store import PolicyStore
    from sim_client.config import CellConfig
    from sim_client.layout import layouts_dict

    loaded = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash()).load(archive)
    rep: dict[str, str] = {}
    first: dict[str, str] = {}
    for e in loaded.entries:
        rep[e.id] = first.setdefault(e.file if weight_blind(e) else e.id, e.id)
    return rep


def judge(
    cert: dict[str, np.ndarray], reference: np.ndarray, fresh: dict[str, list[float]], rep: dict[str, str]
) -> dict[str, Any]:
    """Both estimates of every entry against its fresh mean."""
    cv = ControlVariate(cert[SCRIPTED], reference)
    out: dict[str, Any] = {"shift_removed": cv.shift.tolist()}
    for name, control in (("plain", None), ("control_variate", cv)):
        inside, errors, widths = np.zeros(len(OBJECTIVES)), [], []
        for entry, unit in rep.items():
            est = _estimate([(s, {}, 0) for s in cert[unit]], len(cert[unit]), control)
            err = np.asarray(fresh[entry]) - np.asarray(est["mean"])
            inside += np.abs(err) <= np.asarray(est["ci95"])
            errors.append(err)
            widths.append(est["ci95"])
        e = np.asarray(errors)
        out[name] = {
            "inside": int(inside.sum()),
            "pairs": e.size,
            "share": float(inside.sum() / e.size),
            "per_objective": {o: float(x / len(rep)) for o, x in zip(OBJECTIVES, inside, strict=True)},
            "mean_error": dict(zip(OBJECTIVES, e.mean(axis=0).tolist(), strict=True)),
            "rms_error": float(np.sqrt((e**2).mean())),
            "median_half_width": dict(zip(OBJECTIVES, np.median(widths, axis=0).tolist(), strict=True)),
        }
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("archive", type=Path)
    ap.add_argument("--assessment", type=Path, required=True, help="apo-morl assess --out JSON of this archive")
    ap.add_argument("--out", type=Path, required=True, help="result JSON (its episodes are reused if present)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)

    assessment = json.loads(args.assessment.read_text())
    fresh = assessment["fresh_mean"]
    rep = distinct(args.archive)
    missing = sorted(set(rep) - set(fresh))
    if missing:
        raise SystemExit(f"{args.assessment} has no fresh mean for {missing[:3]}: assess this archive first")
    data: dict[str, Any] = json.loads(args.out.read_text()) if args.out.exists() else {}
    episodes: dict[str, list[list[float]]] = data.get("episodes", {})
    jobs = {f"cert/{u}": (u, list(CERTIFICATION_SEEDS)) for u in [SCRIPTED, *dict.fromkeys(rep.values())]}
    jobs[f"reference/{SCRIPTED}"] = (SCRIPTED, list(REFERENCE_SEEDS))
    todo = {k: v for k, v in jobs.items() if k not in episodes}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {k: pool.submit(_episodes, str(args.archive), u, seeds) for k, (u, seeds) in todo.items()}
        for k, fut in futures.items():
            episodes[k] = fut.result()["scores"]
            print(f"{k}: {len(episodes[k])} episodes", flush=True)
    cert = {k.split("/", 1)[1]: np.asarray(v) for k, v in episodes.items() if k.startswith("cert/")}
    result = judge(cert, np.asarray(episodes[f"reference/{SCRIPTED}"]), fresh, rep)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "archive": str(args.archive),
                "assessment": str(args.assessment),
                "fresh_seeds": [assessment["seeds"][0], assessment["seeds"][-1]],
                "certification_seeds": [CERTIFICATION_SEEDS[0], CERTIFICATION_SEEDS[-1]],
                "reference_seeds": [REFERENCE_SEEDS[0], REFERENCE_SEEDS[-1]],
                **result,
                "episodes": episodes,
            },
            indent=1,
        )
    )
    for name in ("plain", "control_variate"):
        r = result[name]
        print(
            f"{name:<16} inside {r['inside']}/{r['pairs']} ({100 * r['share']:.1f} %), RMS error {r['rms_error']:.4f}; "
            + ", ".join(f"{o} {100 * v:.0f} %" for o, v in r["per_objective"].items())
        )
    print(
        "shift removed: " + ", ".join(f"{o} {x:+.4f}" for o, x in zip(OBJECTIVES, result["shift_removed"], strict=True))
    )


if __name__ == "__main__":
    main()
