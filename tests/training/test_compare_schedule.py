"""The comparison's scheduler starts a run that reuses another's as soon as that one finishes."""

from __future__ import annotations

from typing import Any

from training.compare import next_task, run_machines


def test_dependent_waits_for_its_own_seed_only() -> None:
    queue = [("apo-morl-utility", 0), ("apo-morl-utility", 1), ("spea2", 0)]
    # apo-morl seed 0 is still running, seed 1 has finished.
    unfinished = {*queue, ("apo-morl", 0)}
    assert next_task(queue, unfinished) == ("apo-morl-utility", 1)


def test_dependent_jumps_the_queue_once_ready() -> None:
    queue = [("spea2", 0), ("nsga2", 0), ("apo-morl", 1), ("apo-morl-utility", 0)]
    assert next_task(queue, set(queue)) == ("apo-morl-utility", 0)


def test_blocked_dependents_leave_the_rest_to_run() -> None:
    queue = [("apo-morl-utility", 0), ("scripted", 0)]
    assert next_task(queue, {*queue, ("apo-morl", 0)}) == ("scripted", 0)
    assert next_task(queue[:1], {queue[0], ("apo-morl", 0)}) is None


def test_queue_order_is_kept_otherwise() -> None:
    queue = [("apo-morl", 0), ("scripted", 0), ("apo-morl", 1)]
    assert next_task(queue, set(queue)) == ("apo-morl", 0)
    assert next_task([], set()) is None


def test_the_tables_name_each_cpu_the_runs_trained_on() -> None:
    epyc = {"cpu": "AMD EPYC", "simd": "avx2"}
    runs: list[dict[str, Any]] = [
        {"machine": epyc},
        {"machine": epyc},
        {"machine": {"cpu": "Xeon", "simd": "avx512f"}},
        {"machine": {}},
    ]
    assert run_machines(runs) == ["AMD EPYC (avx2): 2 runs", "CPU not recorded: 1 runs", "Xeon (avx512f): 1 runs"]
