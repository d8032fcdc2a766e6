"""The cell's state as one versioned record, and the commands that change it.

The runtime owns the one `CellState`; every change replaces it with a new record whose
`version` is one higher. The record is immutable and plain (numbers, strings, a context
model), so the same type can later cross a process boundary between the control loop
and the interfaces unchanged: commands in, records out.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

from policy_store import ProductionContext

#: Who set the requested weights: an interface's explicit weights, the context rules, or a pin
#: (`pin` is what `in_force` reports while an entry is pinned; the weights stay and apply on unpin);
#: `default` until anyone sets them (uniform weights).
Source = Literal["rest", "opcua", "ui", "context", "pin", "default"]
RunState = Literal["running", "stopped", "estop"]


@dataclass(frozen=True)
class CellState:
    """What the cell runs and why: one record, replaced (never mutated) on every change."""

    version: int
    weights: tuple[float, ...]
    """requested weights, normalised to sum 1, in objective order."""
    source: Source
    """who set `weights` (never `pin`: a pin does not change the weights)."""
    context: ProductionContext
    entry: str
    """the entry selected for the record (active from the next tick)."""
    pinned: str | None
    run: RunState
    archive: str
    """id of the active archive."""

    @property
    def estop(self) -> bool:
        return self.run == "estop"

    @property
    def in_force(self) -> Source:
        """What decides the active entry now: the pin while there is one, else the weights' source."""
        return "pin" if self.pinned is not None else self.source

    def next(self, **changes: Any) -> CellState:
        """The record after a change: the given fields replaced and the version one higher."""
        return replace(self, version=self.version + 1, **changes)

    def public(self) -> dict[str, Any]:
        """The record as JSON (audit rows, the state file, responses)."""
        return {
            "version": self.version,
            "weights": list(self.weights),
            "source": self.source,
            "in_force": self.in_force,
            "context": self.context.model_dump(),
            "entry": self.entry,
            "pinned": self.pinned,
            "run": self.run,
            "estop": self.estop,
            "archive": self.archive,
        }
