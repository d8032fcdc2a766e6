"""Issue 11's bars, judged from a comparison summary: met, missed, or not judged when a rival is absent."""

from __future__ import annotations

from typing import Any

from training.bars import judge, markdown


def _row(runs: int, hv: float, utility: float, **extra: Any) -> dict[str, Any]:
    return {"runs": runs, "hv_mean": hv, "utility_mean": utility, **extra}


def _summary(**apo: Any) -> dict[str, Any]:
    row = _row(10, 0.15, 0.76, vs_scripted={"win": 9, "tie": 6, "loss": 0}, hv_vs_scripted_p=0.001)
    row.update(collisions=0, evaluation_episodes=1500)
    row.update(apo)
    return {
        "algorithms": {
            "apo-morl": row,
            "scripted": _row(10, 0.10, 0.73),
            "spea2": _row(10, 0.13, 0.75),
            "nsga2": _row(10, 0.11, 0.74),
            "moead": _row(10, 0.10, 0.72),
        }
    }


def _verdicts(summary: dict[str, Any]) -> dict[tuple[str, str], bool | None]:
    return {(b.rule, b.bar): b.met for b in judge(summary)}


def test_a_run_that_clears_every_bar_misses_none() -> None:
    bars = judge(_summary())
    assert bars and all(b.met is True for b in bars), [b for b in bars if b.met is not True]


def test_one_loss_or_seven_wins_is_a_miss() -> None:
    v = _verdicts(_summary(vs_scripted={"win": 7, "tie": 7, "loss": 1}))
    assert v[("apo-morl", "no preference significantly worse than scripted")] is False
    assert v[("apo-morl", "significantly better than scripted at >= 8 of 15 preferences")] is False


def test_losing_to_a_rival_on_utility_or_hypervolume_is_a_miss() -> None:
    v = _verdicts(_summary(utility_mean=0.745, hv_mean=0.12))
    assert v[("apo-morl", "mean utility >= spea2's")] is False
    assert v[("apo-morl", "mean utility >= nsga2's")] is True
    assert v[("apo-morl", "mean hypervolume >= spea2's")] is False


def test_a_significant_hypervolume_difference_in_scripted_favour_is_a_miss() -> None:
    v = _verdicts(_summary(hv_mean=0.05))
    assert v[("apo-morl", "hypervolume against scripted: Mann-Whitney p < 0.05")] is False


def test_a_missing_rival_is_not_judged_and_too_few_seeds_is_a_miss() -> None:
    s = _summary()
    del s["algorithms"]["nsga2"]
    s["algorithms"]["spea2"]["runs"] = 5
    v = _verdicts(s)
    assert v[("apo-morl", "mean utility >= nsga2's")] is None
    assert v[("nsga2", "10 training seeds")] is None
    assert v[("spea2", "10 training seeds")] is False
    md = "\n".join(markdown(judge(s)))
    assert "| spea2 | 10 training seeds | 5 | **missed** |" in md and "not judged" in md


def test_a_collision_is_a_miss() -> None:
    v = _verdicts(_summary(collisions=1))
    assert v[("apo-morl", "0 collisions over every evaluation episode")] is False


def test_wins_out_of_another_number_of_preferences_are_not_judged() -> None:
    bar = "significantly better than scripted at >= 8 of 15 preferences"
    v = _verdicts(_summary(vs_scripted={"win": 9, "tie": 21, "loss": 0}))
    assert v[("apo-morl", bar)] is None
    assert next(b for b in judge(_summary(vs_scripted={"win": 3, "tie": 0, "loss": 0})) if b.bar == bar).measured == (
        "3 wins of 3 preferences"
    )
