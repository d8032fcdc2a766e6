"""One validator for what REST and OPC UA clients may write: priorities and the production context.

Every refusal is an `InputError` carrying a `Kind` and the field it concerns. `STATUS`
maps each kind to the REST status and the OPC UA StatusCode it answers with, so neither
interface has to read the message text to decide.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from policy_store import ProductionContext
from sim_client import layout

#: A vector of weights is relative (REST, SetPriorities, the Weights node): it is normalised
#: to sum 1, so [3, 1, 1, 2, 1, 2] is as good as its shares, which is what an MES sends. Each
#: element is bounded so that the sum stays finite ([1e308] * 6 overflowed it).
MAX_WEIGHT = 1e6
#: One objective's node holds a share of the whole: [0, 1].
MAX_SHARE = 1.0


class Kind(StrEnum):
    """What was wrong with an input."""

    missing = "missing"
    """a required value is absent"""
    type = "type"
    """a value of the wrong type (a string for a number)"""
    shape = "shape"
    """the wrong number of values"""
    not_finite = "not_finite"
    """NaN or infinity"""
    out_of_range = "out_of_range"
    """a number outside its range"""
    all_zero = "all_zero"
    """weights that are all zero"""
    unknown_value = "unknown_value"
    """a value outside a fixed set (energy_price "free")"""
    unknown_field = "unknown_field"
    """a field the model does not have (a typo'd `wieghts`)"""
    unknown_entry = "unknown_entry"
    """no archive entry with that id"""
    conflict = "conflict"
    """not allowed in the current state (start while the e-stop is latched)"""


class Status(NamedTuple):
    http: int
    opcua: int  # an asyncua StatusCodes value


# OPC UA codes from Part 4, 7.34 (asyncua.ua.StatusCodes); numeric so this module imports no asyncua.
_BAD_TYPE_MISMATCH = 0x80740000
_BAD_OUT_OF_RANGE = 0x803C0000
_BAD_INVALID_ARGUMENT = 0x80AB0000
_BAD_ARGUMENTS_MISSING = 0x80760000
_BAD_INVALID_STATE = 0x80AF0000

#: The one table from a refusal to what each interface answers.
STATUS: dict[Kind, Status] = {
    Kind.missing: Status(422, _BAD_ARGUMENTS_MISSING),
    Kind.type: Status(422, _BAD_TYPE_MISMATCH),
    Kind.shape: Status(422, _BAD_INVALID_ARGUMENT),
    Kind.not_finite: Status(422, _BAD_OUT_OF_RANGE),
    Kind.out_of_range: Status(422, _BAD_OUT_OF_RANGE),
    Kind.all_zero: Status(422, _BAD_OUT_OF_RANGE),
    Kind.unknown_value: Status(422, _BAD_OUT_OF_RANGE),
    Kind.unknown_field: Status(422, _BAD_INVALID_ARGUMENT),
    Kind.unknown_entry: Status(404, _BAD_INVALID_ARGUMENT),
    Kind.conflict: Status(409, _BAD_INVALID_STATE),
}


class InputError(ValueError):
    """A request the service refuses; the message says exactly why, `kind` and `field` say what."""

    def __init__(self, message: str, kind: Kind = Kind.conflict, field: str | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.field = field

    @property
    def status(self) -> Status:
        return STATUS[self.kind]


def check_weights(weights: Sequence[float] | NDArray[np.floating]) -> NDArray[np.float64]:
    """Six finite weights in [0, MAX_WEIGHT], not all zero; returns them normalised to sum 1."""
    n = layout.N_OBJECTIVES
    if isinstance(weights, str | bytes) or not hasattr(weights, "__len__"):
        raise InputError(f"weights must be a list of {n} numbers", Kind.type, "weights")
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"weights must be {n} numbers: {exc}", Kind.type, "weights") from exc
    if w.shape != (n,):
        raise InputError(
            f"weights must have {n} values ({', '.join(layout.OBJECTIVES)}), got {w.size}", Kind.shape, "weights"
        )
    if not np.all(np.isfinite(w)):
        raise InputError("weights must be finite (no NaN or infinity)", Kind.not_finite, "weights")
    if np.any(w < 0):
        bad = [layout.OBJECTIVES[i] for i in np.flatnonzero(w < 0)]
        raise InputError(f"weights must be non-negative; negative: {', '.join(bad)}", Kind.out_of_range, "weights")
    if np.any(w > MAX_WEIGHT):
        bad = [layout.OBJECTIVES[i] for i in np.flatnonzero(w > MAX_WEIGHT)]
        raise InputError(
            f"weights must each be at most {MAX_WEIGHT:g} (they are relative); too large: {', '.join(bad)}",
            Kind.out_of_range,
            "weights",
        )
    total = float(w.sum())
    if total <= 0:
        raise InputError("weights must not all be zero", Kind.all_zero, "weights")
    out = w / total
    if not (np.all(np.isfinite(out)) and math.isclose(float(out.sum()), 1.0, rel_tol=1e-9)):
        # Sub-normal weights lose their ratios when divided; refuse rather than store noise.
        raise InputError("weights are too small to normalise; scale them up", Kind.out_of_range, "weights")
    return out


def check_weight_share(current: NDArray[np.float64], index: int, value: Any) -> NDArray[np.float64]:
    """`current` with one objective's share set to `value` (an OPC UA node write), checked.

    The value is a share, in [0, 1]; the result is the vector the runtime will normalise.
    """
    field = layout.OBJECTIVES[index]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{field} must be a number", Kind.type, field)
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"{field} must be finite (no NaN or infinity)", Kind.not_finite, field)
    if not 0.0 <= v <= MAX_SHARE:
        raise InputError(f"{field} must lie in [0, {MAX_SHARE:g}], got {v:g}", Kind.out_of_range, field)
    w = np.array(current, dtype=np.float64)
    w[index] = v
    check_weights(w)
    return w


MAX_SEPARATION = 100.0  # m: beyond any cell's scanner range
FIELD_SEP = "separation"


def check_separation(value: Any) -> float | None:
    """A safety scanner's separation distance in m, in [0, MAX_SEPARATION]; None or a negative: no reading."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(
            "separation must be a number of metres (negative or null: no reading)", Kind.type, "separation"
        )
    v = float(value)
    if not math.isfinite(v):
        raise InputError("separation must be finite (no NaN or infinity)", Kind.not_finite, FIELD_SEP)
    if v < 0.0:
        return None
    if v > MAX_SEPARATION:
        raise InputError(
            f"separation must lie in [0, {MAX_SEPARATION:g}] m, got {v:g}", Kind.out_of_range, "separation"
        )
    return v


# pydantic error types -> our kinds (pydantic_core error type names).
_PYDANTIC_KINDS: dict[str, Kind] = {
    "missing": Kind.missing,
    "extra_forbidden": Kind.unknown_field,
    "finite_number": Kind.not_finite,
    "greater_than": Kind.out_of_range,
    "greater_than_equal": Kind.out_of_range,
    "less_than": Kind.out_of_range,
    "less_than_equal": Kind.out_of_range,
    "literal_error": Kind.unknown_value,
    "enum": Kind.unknown_value,
    "too_short": Kind.shape,
    "too_long": Kind.shape,
}


def kind_of(error_type: str) -> Kind:
    """Our kind for a pydantic error type (anything about parsing a value is a type error)."""
    return _PYDANTIC_KINDS.get(error_type, Kind.type)


def check_context(fields: Mapping[str, Any]) -> ProductionContext:
    """A production context from field values, refused with the first bad field named."""
    for name, value in fields.items():
        # pydantic's ge/lt let NaN through on some fields and report others oddly; say it plainly.
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(f"{name} must be finite (no NaN or infinity)", Kind.not_finite, name)
    try:
        return ProductionContext(**fields)
    except ValidationError as exc:
        err = exc.errors(include_input=False)[0]
        field = ".".join(str(p) for p in err["loc"]) or "context"
        raise InputError(f"{field}: {err['msg']}", kind_of(err["type"]), field) from None
