"""Context rules: each moves the weights the documented way; floor and sum always hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from policy_store import OBJECTIVES, ContextAdapter, ContextRules, ProductionContext, context_weights, explain
from policy_store.context import apply_floor

IDX = {name: i for i, name in enumerate(OBJECTIVES)}
NEUTRAL = context_weights(ProductionContext())
FLOOR = 0.05


def _valid(w: np.ndarray, floor: float = FLOOR) -> None:
    assert w.shape == (6,)
    assert math.isclose(float(w.sum()), 1.0, abs_tol=1e-12)
    assert float(w.min()) >= floor - 1e-12


def test_neutral_context_is_uniform() -> None:
    np.testing.assert_allclose(NEUTRAL, np.full(6, 1 / 6))
    assert explain(ProductionContext()) == []


@pytest.mark.parametrize(
    ("context", "up", "down", "value"),
    [
        ({"energy_price": "peak"}, "energy", None, 1.5 / 6.5),
        ({"energy_price": "off_peak"}, "throughput", "energy", None),
        ({"demand_ratio": 1.2}, "throughput", None, 1.3 / 6.3),
        ({"maintenance_due": True}, "wear", None, 1.4 / 6.4),
        ({"quality_audit": True}, "precision", None, 0.5),  # the article's "quality audit: w4 = 0.5"
        ({"people_present": True}, "safety", None, 0.375),
        ({"hour": 8.0}, "throughput", None, 0.4),  # the article's "peak 08-16 h: w1 = 0.4"
        ({"hour": 15.99}, "throughput", None, 0.4),
        ({"hour": 22.0}, "energy", None, 0.4),  # the article's "off-peak 22-06 h: w3 = 0.4"
        ({"hour": 3.5}, "energy", None, 0.4),
    ],
)
def test_each_rule_moves_its_objective(context: dict, up: str, down: str | None, value: float | None) -> None:
    w = context_weights(context)
    _valid(w)
    assert w[IDX[up]] > NEUTRAL[IDX[up]]
    if down is not None:
        assert w[IDX[down]] < NEUTRAL[IDX[down]]
    if value is not None:
        assert w[IDX[up]] == pytest.approx(value, abs=1e-12)
    others = [j for j in range(6) if j not in (IDX[up], IDX.get(down or "", -1))]
    assert np.allclose(w[others], w[others[0]])  # the rest share the remainder equally


@pytest.mark.parametrize("hour", [6.0, 7.99, 16.0, 21.99])
def test_hours_outside_both_windows_change_nothing(hour: float) -> None:
    np.testing.assert_allclose(context_weights({"hour": hour}), NEUTRAL)


def test_demand_threshold_is_strict() -> None:
    np.testing.assert_allclose(context_weights({"demand_ratio": 1.1}), NEUTRAL)
    assert context_weights({"demand_ratio": 1.1000001})[IDX["throughput"]] > NEUTRAL[IDX["throughput"]]


def test_floor_lifts_starved_objectives() -> None:
    w = context_weights({"quality_audit": True}, ContextRules(quality_audit_precision=50.0))  # 50/55 before the floor
    _valid(w)
    np.testing.assert_allclose(w, [0.05, 0.05, 0.05, 0.75, 0.05, 0.05])
    np.testing.assert_allclose(apply_floor(np.array([1.0, 0, 0, 0, 0, 0]), 0.05), [0.75, 0.05, 0.05, 0.05, 0.05, 0.05])


def test_rules_are_overridable() -> None:
    rules = ContextRules(people_safety=9.0)
    w = context_weights({"people_present": True}, rules)
    assert w[IDX["safety"]] == pytest.approx(9 / 14)
    w = context_weights({"people_present": True}, {"people_safety": 100.0, "floor": 0.1})  # plain dict
    _valid(w, 0.1)
    assert w.min() == pytest.approx(0.1)
    with pytest.raises(ValidationError):
        ContextRules(floor=0.2)  # 6 x 0.2 > 1
    with pytest.raises(ValidationError):
        ContextRules(alpha=1.0)
    with pytest.raises(ValidationError):
        ContextRules(not_a_rule=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        ProductionContext(hour=24.0)
    with pytest.raises(ValidationError):
        ProductionContext(demand_ratio=-1.0)


def test_adapter_smoothing_and_reset() -> None:
    ad = ContextAdapter()
    assert ad.weights is None
    first = ad.update(ProductionContext())
    np.testing.assert_allclose(first, NEUTRAL)  # no history: taken as is
    audit = context_weights({"quality_audit": True})
    second = ad.update({"quality_audit": True})
    np.testing.assert_allclose(second, 0.7 * NEUTRAL + 0.3 * audit)
    assert NEUTRAL[IDX["precision"]] < second[IDX["precision"]] < audit[IDX["precision"]]
    for _ in range(60):
        w = ad.update({"quality_audit": True})
    np.testing.assert_allclose(w, audit, atol=1e-8)  # converges to the context weights
    ad.reset()
    assert ad.weights is None
    np.testing.assert_allclose(ad.update(ProductionContext()), NEUTRAL)


contexts = st.builds(
    ProductionContext,
    demand_ratio=st.floats(0.0, 10.0),
    energy_price=st.sampled_from(["peak", "off_peak", "normal"]),
    quality_audit=st.booleans(),
    maintenance_due=st.booleans(),
    people_present=st.booleans(),
    hour=st.none() | st.floats(0.0, 24.0, exclude_max=True),
)
rules = st.builds(
    ContextRules,
    quality_audit_precision=st.floats(0.01, 1000.0),
    people_safety=st.floats(0.01, 1000.0),
    production_peak_throughput=st.floats(0.01, 1000.0),
    floor=st.floats(0.0, 0.16),
    alpha=st.floats(0.0, 0.99),
)


@settings(max_examples=300, deadline=None)
@given(context=contexts, r=rules)
def test_floor_and_sum_hold_for_any_context(context: ProductionContext, r: ContextRules) -> None:
    _valid(context_weights(context, r), r.floor)


@settings(max_examples=100, deadline=None)
@given(seq=st.lists(contexts, min_size=1, max_size=30), r=rules)
def test_floor_and_sum_hold_after_every_update(seq: list[ProductionContext], r: ContextRules) -> None:
    ad = ContextAdapter(r)
    for c in seq:
        _valid(ad.update(c), r.floor)


def _reference(c: ProductionContext) -> np.ndarray:
    """The module docstring's rule table, written out independently of `explain`."""
    w = np.full(6, 1 / 6)
    if c.energy_price == "peak":
        w[IDX["energy"]] *= 1.5
    if c.energy_price == "off_peak":
        w[IDX["energy"]] /= 1.5
        w[IDX["throughput"]] *= 1.2
    if c.demand_ratio > 1.1:
        w[IDX["throughput"]] *= 1.3
    if c.maintenance_due:
        w[IDX["wear"]] *= 1.4
    if c.quality_audit:
        w[IDX["precision"]] *= 5.0
    if c.people_present:
        w[IDX["safety"]] *= 3.0
    if c.hour is not None and 8 <= c.hour < 16:
        w[IDX["throughput"]] *= 10 / 3
    if c.hour is not None and (c.hour >= 22 or c.hour < 6):
        w[IDX["energy"]] *= 10 / 3
    return apply_floor(w, FLOOR)


@settings(max_examples=300, deadline=None)
@given(context=contexts)
def test_weights_follow_the_documented_rule_table(context: ProductionContext) -> None:
    np.testing.assert_allclose(context_weights(context), _reference(context), rtol=1e-12, atol=1e-15)
