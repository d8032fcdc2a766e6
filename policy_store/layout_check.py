"""Compare an archive's layouts with the caller's, and say how they differ.

A policy fed an observation in another order silently does the wrong thing, so
the store refuses any difference, and the message has to let an engineer fix the
export without diffing 49 names by hand.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from policy_store.errors import LayoutMismatchError
from policy_store.manifest import ActionLayoutSpec, Layouts, LayoutSpec

_MAX_LISTED = 5
# Bounds come from float32 arrays in the trainer; compare at float32 precision.
_REL_TOL = 1e-6
_ABS_TOL = 1e-6


def _brief(items: Sequence[str]) -> str:
    more = f", … (+{len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else ""
    return "[" + ", ".join(items[:_MAX_LISTED]) + more + "]"


def name_differences(expected: Sequence[str], actual: Sequence[str]) -> list[str]:
    """Missing names, unexpected names, and the first place the common names are out of order."""
    out: list[str] = []
    exp_set, act_set = set(expected), set(actual)
    missing = [n for n in expected if n not in act_set]
    extra = [n for n in actual if n not in exp_set]
    if missing:
        out.append(f"missing {_brief(missing)}")
    if extra:
        out.append(f"unexpected {_brief(extra)}")
    exp_common = [n for n in expected if n in act_set]
    act_common = [n for n in actual if n in exp_set]
    for e, a in zip(exp_common, act_common, strict=True):
        if e != a:
            out.append(f"order differs at index {list(actual).index(a)}: expected {e!r}, got {a!r}")
            break
    if len(expected) != len(actual):
        out.append(f"length {len(actual)}, expected {len(expected)}")
    return out


def _value_differences(
    what: str,
    names_e: Sequence[str],
    vals_e: Sequence[float | str],
    names_a: Sequence[str],
    vals_a: Sequence[float | str],
) -> list[str]:
    by_name = dict(zip(names_a, vals_a, strict=True))
    bad: list[str] = []
    for name, ve in zip(names_e, vals_e, strict=True):
        if name not in by_name:
            continue
        va = by_name[name]
        if isinstance(ve, str) or isinstance(va, str):
            same = ve == va
        else:
            same = math.isclose(ve, va, rel_tol=_REL_TOL, abs_tol=_ABS_TOL)
        if not same:
            fe = f"{ve!r}" if isinstance(ve, str) else f"{ve:.6g}"
            fa = f"{va!r}" if isinstance(va, str) else f"{va:.6g}"
            bad.append(f"{name!r}: expected {fe}, got {fa}")
    if not bad:
        return []
    more = f" (+{len(bad) - _MAX_LISTED} more)" if len(bad) > _MAX_LISTED else ""
    return [f"{what} differs for " + ", ".join(bad[:_MAX_LISTED]) + more]


def spec_differences(expected: LayoutSpec, actual: LayoutSpec) -> list[str]:
    """Name, length, unit and bound differences between two layouts (empty when equal)."""
    out = name_differences(expected.names, actual.names)
    attrs = ["units", "low", "high"]
    if isinstance(expected, ActionLayoutSpec) and isinstance(actual, ActionLayoutSpec):
        attrs += ["physical_low", "physical_high"]
    for attr in attrs:
        out += _value_differences(attr, expected.names, getattr(expected, attr), actual.names, getattr(actual, attr))
    return out


def layout_differences(expected: Layouts, actual: Layouts) -> list[str]:
    """One message per layout that differs, e.g. 'observation layout differs: missing [a]; ...'."""
    out: list[str] = []
    for kind in ("observation", "action"):
        diff = spec_differences(getattr(expected, kind), getattr(actual, kind))
        if diff:
            out.append(f"{kind} layout differs: " + "; ".join(diff))
    obj = name_differences(expected.objectives, actual.objectives)
    if obj:
        out.append("objectives differ: " + "; ".join(obj))
    return out


def check_layouts(expected: Layouts, actual: Layouts, path: str | Path | None = None) -> None:
    """Raise LayoutMismatchError (with the readable diff) unless the layouts are equal."""
    diff = layout_differences(expected, actual)
    if diff:
        raise LayoutMismatchError(diff, path)
