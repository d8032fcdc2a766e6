"""Production context -> preference weights: a small, pure, documented rule table.

Objective order: throughput, cycle_time, energy, precision, wear, safety.
Start from the base weights (uniform 1/6), multiply one objective per rule that
fires, normalise, and lift every weight to the floor (0.05) so no objective is
ever ignored. The adapter then smooths between updates,
w = alpha * w_prev + (1 - alpha) * w_context (alpha = 0.7), and re-applies the
floor, so a flickering signal does not make the store hop across the front.

Default rules (docs/policy_store.md gives the reasons):

| condition                          | objective  | x     | alone gives   |
|------------------------------------|------------|-------|---------------|
| energy_price == "peak"             | energy     | 1.5   | w3 = 0.231    |
| energy_price == "off_peak"         | energy     | 1/1.5 | w3 = 0.114    |
|                                    | throughput | 1.2   | w1 = 0.205    |
| demand_ratio > 1.1                 | throughput | 1.3   | w1 = 0.206    |
| maintenance_due                    | wear       | 1.4   | w5 = 0.219    |
| quality_audit                      | precision  | 5     | w4 = 0.5      |
| people_present                     | safety     | 3     | w6 = 0.375    |
| 08 <= hour < 16 (production peak)  | throughput | 10/3  | w1 = 0.4      |
| hour >= 22 or hour < 6 (night)     | energy     | 10/3  | w3 = 0.4      |
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

OBJECTIVES: Final = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
N: Final = len(OBJECTIVES)
_INDEX: Final = {name: i for i, name in enumerate(OBJECTIVES)}

EnergyPrice = Literal["peak", "off_peak", "normal"]


class ProductionContext(BaseModel):
    """What the plant tells the controller. Defaults are the neutral context."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    demand_ratio: float = Field(default=1.0, ge=0.0, allow_inf_nan=False, description="production demand / target")
    energy_price: EnergyPrice = "normal"
    quality_audit: bool = False
    maintenance_due: bool = False
    people_present: bool = False
    hour: float | None = Field(
        default=None, ge=0.0, lt=24.0, description="shift clock, h; None disables the hour rules"
    )


def in_window(hour: float, window: tuple[float, float]) -> bool:
    """start <= hour < end, wrapping past midnight when start > end (22 -> 6)."""
    start, end = window
    return start <= hour < end if start <= end else (hour >= start or hour < end)


class ContextRules(BaseModel):
    """The rule table; override any field, e.g. `ContextRules(people_safety=4.0)` or from a dict."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    base: tuple[float, float, float, float, float, float] = (1 / 6,) * 6
    high_demand_threshold: float = Field(default=1.1, ge=0.0)
    high_demand_throughput: float = Field(default=1.3, gt=0.0)
    peak_price_energy: float = Field(default=1.5, gt=0.0)
    off_peak_price_energy: float = Field(default=1 / 1.5, gt=0.0)
    off_peak_price_throughput: float = Field(default=1.2, gt=0.0)
    maintenance_wear: float = Field(default=1.4, gt=0.0)
    quality_audit_precision: float = Field(default=5.0, gt=0.0)
    people_safety: float = Field(default=3.0, gt=0.0)
    production_peak_hours: tuple[float, float] = (8.0, 16.0)
    production_peak_throughput: float = Field(default=10 / 3, gt=0.0)
    night_hours: tuple[float, float] = (22.0, 6.0)
    night_energy: float = Field(default=10 / 3, gt=0.0)
    floor: float = Field(default=0.05, ge=0.0, lt=1.0 / N)
    alpha: float = Field(default=0.7, ge=0.0, lt=1.0)

    @field_validator("base")
    @classmethod
    def _positive(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not all(np.isfinite(x) and x > 0 for x in v):
            raise ValueError(f"base weights must be finite and > 0, got {v}")
        return v

    @model_validator(mode="after")
    def _finite(self) -> ContextRules:
        for name, value in self:
            vals = value if isinstance(value, tuple) else (value,)
            if any(isinstance(x, float) and not np.isfinite(x) for x in vals):
                raise ValueError(f"{name} must be finite")
        for name in ("production_peak_hours", "night_hours"):
            if not all(0.0 <= h <= 24.0 for h in getattr(self, name)):
                raise ValueError(f"{name} must be hours in [0, 24]")
        return self


DEFAULT_RULES: Final = ContextRules()


@dataclass(frozen=True, slots=True)
class AppliedRule:
    """One rule that fired: why, which objective, by how much."""

    rule: str
    objective: str
    multiplier: float


def explain(context: ProductionContext, rules: ContextRules = DEFAULT_RULES) -> list[AppliedRule]:
    """The rules this context triggers, in table order."""
    r = rules
    out: list[AppliedRule] = []
    if context.energy_price == "peak":
        out.append(AppliedRule("energy_price=peak", "energy", r.peak_price_energy))
    elif context.energy_price == "off_peak":
        out.append(AppliedRule("energy_price=off_peak", "energy", r.off_peak_price_energy))
        out.append(AppliedRule("energy_price=off_peak", "throughput", r.off_peak_price_throughput))
    if context.demand_ratio > r.high_demand_threshold:
        out.append(AppliedRule(f"demand_ratio>{r.high_demand_threshold:g}", "throughput", r.high_demand_throughput))
    if context.maintenance_due:
        out.append(AppliedRule("maintenance_due", "wear", r.maintenance_wear))
    if context.quality_audit:
        out.append(AppliedRule("quality_audit", "precision", r.quality_audit_precision))
    if context.people_present:
        out.append(AppliedRule("people_present", "safety", r.people_safety))
    if context.hour is not None:
        if in_window(context.hour, r.production_peak_hours):
            out.append(AppliedRule("production_peak_hours", "throughput", r.production_peak_throughput))
        if in_window(context.hour, r.night_hours):
            out.append(AppliedRule("night_hours", "energy", r.night_energy))
    return out


def apply_floor(weights: NDArray[np.float64], floor: float) -> NDArray[np.float64]:
    """Normalise to sum 1 with every weight >= floor, keeping the ratios of the unclamped ones.

    Clamp the weights below the floor, share the rest among the others, repeat
    (at most N rounds: each round clamps at least one more or stops).
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (N,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"cannot floor weights {w}")
    if floor * N >= 1.0:
        raise ValueError(f"floor {floor} leaves nothing to share among {N} objectives")
    clamped = np.zeros(N, dtype=bool)
    v = w / w.sum()
    for _ in range(N):
        free_sum = float(w[~clamped].sum())
        rest = 1.0 - floor * int(clamped.sum())
        v = np.where(clamped, floor, w * (rest / free_sum))
        below = ~clamped & (v < floor)
        if not below.any():
            break
        clamped |= below
    return v


def context_weights(
    context: ProductionContext | Mapping[str, Any], rules: ContextRules | Mapping[str, Any] = DEFAULT_RULES
) -> NDArray[np.float64]:
    """The six weights this context asks for (no smoothing): floored, summing to 1."""
    ctx = context if isinstance(context, ProductionContext) else ProductionContext.model_validate(context)
    r = rules if isinstance(rules, ContextRules) else ContextRules.model_validate(rules)
    w = np.array(r.base, dtype=np.float64)
    for applied in explain(ctx, r):
        w[_INDEX[applied.objective]] *= applied.multiplier
    return apply_floor(w, r.floor)


class ContextAdapter:
    """Stateful: smooths successive context weights. Not thread-safe (one control loop owns it)."""

    def __init__(self, rules: ContextRules | Mapping[str, Any] | None = None) -> None:
        self.rules = rules if isinstance(rules, ContextRules) else ContextRules.model_validate(rules or {})
        self._weights: NDArray[np.float64] | None = None

    @property
    def weights(self) -> NDArray[np.float64] | None:
        """The last weights returned (None before the first update or after reset)."""
        return None if self._weights is None else self._weights.copy()

    def update(self, context: ProductionContext | Mapping[str, Any]) -> NDArray[np.float64]:
        """New smoothed weights. The first update after construction or reset takes the context as is."""
        target = context_weights(context, self.rules)
        if self._weights is None:
            w = target
        else:
            a = self.rules.alpha
            w = apply_floor(a * self._weights + (1.0 - a) * target, self.rules.floor)
        self._weights = w
        return w.copy()

    def reset(self) -> None:
        """Forget the previous weights (the next update is not smoothed)."""
        self._weights = None
