"""The state file: what a restart restores (archive, priorities with their source, context, pin).

Written atomically (temporary file, fsync, rename, fsync of the directory) after a change is
audited and applied and before it is acknowledged, so an acknowledged change is on disk. The
run state is not kept: after a restart the cell is stopped until an operator starts it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policy_store import ProductionContext
from service.state import CellState
from sim_client import layout

STATE_FILE = "state.json"
FORMAT = 1
#: How the embedded default archive is named in the file (its path moves with the installation).
EMBEDDED = "embedded"
SOURCES = ("rest", "opcua", "ui", "context", "default")


class PersistError(RuntimeError):
    """The state file could not be written."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"state file not written: {reason}")
        self.reason = reason


@dataclass(frozen=True)
class SavedState:
    """The state file's content."""

    archive: str
    """the archive directory it was activated from, or EMBEDDED."""
    archive_id: str
    weights: tuple[float, ...]
    source: str
    context: ProductionContext
    pinned: str | None
    version: int

    def public(self) -> dict[str, Any]:
        return {
            "archive": self.archive,
            "archive_id": self.archive_id,
            "weights": list(self.weights),
            "source": self.source,
            "context": self.context.model_dump(),
            "pinned": self.pinned,
            "version": self.version,
        }


@dataclass
class Restore:
    """Start-up's plan: the archive to load, what to apply once it runs, and what was lost on the way."""

    saved: SavedState | None
    archive: Path
    lost: list[tuple[str, str]] = field(default_factory=list)
    """(what, why) for each thing not restored; `what` is archive, pin, priorities or everything."""
    discarded: bool = False
    """the operator asked to start without the saved state (--discard-state)."""


def state_path(data_dir: Path) -> Path:
    return data_dir / STATE_FILE


def archive_ref(path: Path, embedded: Path | None) -> str:
    """How the state file names an archive directory: EMBEDDED for the embedded one, else its path."""
    if embedded is not None and path.resolve() == embedded.resolve():
        return EMBEDDED
    return str(path.resolve())


def save(data_dir: Path, state: CellState, archive: str) -> None:
    """Write the state file atomically; raises PersistError."""
    doc = {
        "format": FORMAT,
        "archive": archive,
        "archive_id": state.archive,
        "weights": list(state.weights),
        "source": state.source,
        "context": state.context.model_dump(),
        "pinned": state.pinned,
        "version": state.version,
    }
    target = state_path(data_dir)
    tmp = target.with_name(f".{STATE_FILE}.tmp")
    try:
        with tmp.open("w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        fd = os.open(data_dir, os.O_RDONLY)  # the rename itself reaches the disk
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise PersistError(f"{target}: {exc.strerror or exc}") from exc


def load(data_dir: Path) -> SavedState | None:
    """The saved state, None when there is none (a first start); ValueError says what is wrong with it."""
    path = state_path(data_dir)
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"{path} is not readable: {exc.strerror or exc}") from exc
    try:
        doc = json.loads(raw)
        if doc.get("format") != FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT}")
        weights = tuple(float(w) for w in doc["weights"])
        if len(weights) != layout.N_OBJECTIVES or not all(math.isfinite(w) and w >= 0 for w in weights):
            raise ValueError(f"weights {doc['weights']!r}")
        if doc["source"] not in SOURCES:
            raise ValueError(f"source {doc['source']!r}")
        pinned = doc["pinned"]
        return SavedState(
            archive=str(doc["archive"]),
            archive_id=str(doc["archive_id"]),
            weights=weights,
            source=doc["source"],
            context=ProductionContext.model_validate(doc["context"]),
            pinned=None if pinned is None else str(pinned),
            version=int(doc["version"]),
        )
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path} is not a valid state file: {exc}") from exc


def plan(data_dir: Path, fallback: Path, embedded: Path, restore: bool) -> Restore:
    """Which archive to load at start-up: the saved one when it still exists, else `fallback`."""
    if not restore:
        return Restore(None, fallback, discarded=state_path(data_dir).exists())
    try:
        saved = load(data_dir)
    except ValueError as exc:
        return Restore(None, fallback, [("everything", str(exc))])
    if saved is None:
        return Restore(None, fallback)
    archive = embedded if saved.archive == EMBEDDED else Path(saved.archive)
    if not archive.is_dir():
        return Restore(saved, fallback, [("archive", f"archive {saved.archive_id}: its directory {archive} is gone")])
    return Restore(saved, archive)
