"""The check that a cell change leaves episodes alone: same code, same episodes; a change is found."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from training.episode_diff import compare, distinct_entries, run

ARCHIVE = Path(__file__).resolve().parents[2] / "policy_store" / "default_archive"


def test_the_same_code_plays_the_same_episodes_and_a_changed_score_is_reported() -> None:
    ids = distinct_entries(ARCHIVE)
    assert ids[0] == "scripted" and len(ids) == len(set(ids)) > 1
    ids = ids[:2]  # the scripted set point and one archive policy: two episodes a run
    first = run(ARCHIVE, [61004], workers=1, entries=ids)
    again = run(ARCHIVE, [61004], workers=1, entries=ids)
    assert compare(first, again) == {"episodes": len(ids), "identical": len(ids), "changed": []}
    moved = copy.deepcopy(again)
    moved["scripted"][0]["scores"][3] += 0.017
    d = compare(first, moved)
    assert d["identical"] == len(ids) - 1
    assert d["changed"][0]["policy"] == "scripted" and d["changed"][0]["max_score_change"] == pytest.approx(0.017)


def test_runs_of_other_policies_or_seeds_are_refused() -> None:
    a = {"scripted": [{"seed": 1, "scores": [0.5], "kpis": {}}]}
    with pytest.raises(ValueError, match="different policies"):
        compare(a, {"g00": a["scripted"]})
    with pytest.raises(ValueError, match="not the same episodes"):
        compare(a, {"scripted": [{"seed": 2, "scores": [0.5], "kpis": {}}]})
