"""The policy store: the active archive, atomic hot swap, rollback, pinning, selection.

Concurrency model: everything `select()` needs (archive, its selector, the pin)
lives in one immutable `_State`, and `select()` reads `self._state` exactly
once. Writers (load, rollback, pin, unpin) build a new `_State` and publish it
with one attribute assignment, which is atomic in CPython. A reader therefore
sees the old archive or the new one, never a mix; writers serialise on a lock
so two swaps cannot lose each other's history. Validation of a new archive runs
outside the lock, beside the serving one.

Selection needs only the manifest (the entries' weights and objective means).
`PolicyStore(..., sessions=False)` (or `ManifestStore`) keeps archives read by
`read_archive`: every check but the ONNX ones, no ONNX Runtime in the process,
entries that select and pin but cannot act. The edge service's interface process
uses one; its control core loads the same archive with sessions (and so runs the
ONNX checks) before the interface makes it active.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from policy_store.errors import NoActiveArchiveError, NothingToRollBackError
from policy_store.index import ArchiveEntry, ArchiveIndex, LayoutsLike, coerce_layouts, read_archive
from policy_store.selection import MODES, Mode, Selector, check_distance_weights
from policy_store.weights import WeightsLike, request_vector

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class _State:
    archive: ArchiveIndex
    selector: Selector
    version: int
    pinned: ArchiveEntry | None = None


class Selection:
    """What select() chose, and from which archive (read once, so the two always agree).

    A plain slotted class, not a frozen dataclass: it is built on every select()
    and a frozen dataclass costs ~2 µs more. Treat it as read-only.
    """

    __slots__ = ("_request", "archive", "entry", "mode", "version")

    def __init__(
        self, entry: ArchiveEntry, archive: ArchiveIndex, version: int, mode: str, request: NDArray[np.float64]
    ) -> None:
        self.entry = entry
        self.archive = archive
        self.version = version
        self.mode = mode  # "nearest", "utility" or "pinned"
        self._request = request  # [w, sum(w)]

    @property
    def id(self) -> str:
        return self.entry.id

    @property
    def weights(self) -> NDArray[np.float64]:
        """The requested weights, normalised to sum 1."""
        n = len(self._request) - 1
        out: NDArray[np.float64] = self._request[:n] / self._request[n]
        return out

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """Run the selected policy (a Selection is itself a Policy)."""
        return self.entry.act(obs)

    def __repr__(self) -> str:
        return f"Selection(id={self.id!r}, mode={self.mode!r}, archive={self.archive.archive_id}, v{self.version})"


@dataclass(frozen=True, slots=True)
class PreparedArchive:
    """A validated, preloaded archive that is not active yet (`PolicyStore.prepare`)."""

    archive: ArchiveIndex
    selector: Selector


@dataclass(frozen=True, slots=True)
class ArchiveRecord:
    """One retained archive, as history() reports it."""

    version: int
    archive_id: str
    path: Path
    created_at: datetime
    loaded_at: datetime
    entries: int
    active: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "archive_id": self.archive_id,
            "path": str(self.path),
            "created_at": self.created_at.isoformat(),
            "loaded_at": self.loaded_at.isoformat(),
            "entries": self.entries,
            "active": self.active,
        }


class PolicyStore:
    """Holds the active archive and up to `history` previous ones for rollback.

    With `sessions=True` (the default) archives are loaded by `load_archive`: fully
    validated, every entry able to act (`LoadedArchive`). With `sessions=False` they
    are read by `read_archive`: manifest, layouts and checksums only (`ArchiveIndex`),
    enough to select, pin, roll back and report, and ONNX Runtime is never imported.
    """

    def __init__(
        self,
        expected_layouts: LayoutsLike,
        expected_config_hash: str | None = None,
        history: int = 5,
        *,
        mode: Mode = "nearest",
        distance_weights: WeightsLike | None = None,
        sessions: bool = True,
    ) -> None:
        if history < 0:
            raise ValueError("history must be >= 0")
        if mode not in MODES:
            raise ValueError(f"unknown selection mode {mode!r}; available: {', '.join(MODES)}")
        self.expected_layouts = coerce_layouts(expected_layouts)
        self.expected_config_hash = expected_config_hash
        self.mode: Mode = mode
        self.distance_weights = check_distance_weights(distance_weights)
        self.sessions = sessions
        self._state: _State | None = None
        self._previous: deque[_State] = deque(maxlen=history)  # maxlen 0 keeps nothing
        self._write_lock = threading.Lock()
        self._versions = 0

    # --- reading (lock-free) -------------------------------------------------

    @property
    def active(self) -> ArchiveIndex:
        """The serving archive (NoActiveArchiveError before the first load)."""
        return self._current().archive

    @property
    def version(self) -> int:
        """Load counter of the active archive (1 for the first load)."""
        return self._current().version

    @property
    def pinned(self) -> str | None:
        s = self._state
        return s.pinned.id if s is not None and s.pinned is not None else None

    def _current(self) -> _State:
        s = self._state
        if s is None:
            raise NoActiveArchiveError("no archive loaded yet")
        return s

    def select(self, weights: WeightsLike, mode: Mode | None = None) -> Selection:
        """The entry for these preference weights (the pinned one while pinned).

        Weights are validated even while pinned, so a bad caller is caught the same way
        whatever the operator did. Reads the active state once.
        """
        s = self._state
        if s is None:
            raise NoActiveArchiveError("no archive loaded yet")
        if s.pinned is not None:
            return Selection(s.pinned, s.archive, s.version, "pinned", request_vector(weights))
        m = mode or self.mode
        i, w = s.selector.choose(weights, m)
        return Selection(s.archive.entries[i], s.archive, s.version, m, w)

    def history(self) -> list[ArchiveRecord]:
        """The active archive first, then the ones rollback() would restore, most recent first."""
        s = self._state
        states = ([s] if s is not None else []) + list(reversed(self._previous))
        return [
            ArchiveRecord(
                version=x.version,
                archive_id=x.archive.archive_id,
                path=x.archive.path,
                created_at=x.archive.created_at,
                loaded_at=x.archive.loaded_at,
                entries=len(x.archive.entries),
                active=x is s,
            )
            for x in states
        ]

    # --- writing (serialised) ------------------------------------------------

    def load(self, path: str | Path) -> ArchiveIndex:
        """Validate and preload a new archive, then make it active in one assignment.

        On any failure the active archive is untouched and the ArchiveError propagates.
        A pin survives the swap when the new archive has an entry with the same id;
        otherwise it is dropped (logged), since that policy no longer exists.
        """
        return self.activate(self.prepare(path))

    def prepare(self, path: str | Path) -> PreparedArchive:
        """The validation half of `load`: check and preload `path` beside the serving archive.

        Changes nothing, so a caller can record the change (audit) before it `activate`s.
        """
        archive = self.read(path)
        return PreparedArchive(archive, archive.selector(self.distance_weights))

    def read(self, path: str | Path) -> ArchiveIndex:
        """The archive at `path`, checked (and loaded, with sessions) as this store keeps them."""
        if not self.sessions:
            return read_archive(path, self.expected_layouts, self.expected_config_hash)
        from policy_store.loader import load_archive  # ONNX Runtime: only for a store that runs entries

        return load_archive(path, self.expected_layouts, self.expected_config_hash)

    def activate(self, prepared: PreparedArchive) -> ArchiveIndex:
        """The swap half of `load`: make a prepared archive the active one."""
        archive, selector = prepared.archive, prepared.selector
        with self._write_lock:
            old = self._state
            self._versions += 1
            pinned = None
            if old is not None and old.pinned is not None:
                pinned = archive.by_id.get(old.pinned.id)
                if pinned is None:
                    log.warning("pin %r dropped: not in the new archive %s", old.pinned.id, archive.archive_id)
            new = _State(archive, selector, self._versions, pinned)
            if old is not None:
                self._previous.append(_State(old.archive, old.selector, old.version))
            self._state = new  # the swap
        log.info(
            "archive %s (v%d, %d entries, %d files) active from %s, validated in %.2f s",
            archive.archive_id,
            new.version,
            len(archive.entries),
            len(archive.files),
            archive.path,
            archive.load_seconds,
        )
        return archive

    def rollback(self) -> ArchiveIndex:
        """Make the previous archive active again (the current one is discarded). Clears the pin."""
        with self._write_lock:
            if not self._previous:
                raise NothingToRollBackError("no previous archive to roll back to")
            prev = self._previous.pop()
            self._state = prev
        log.info("rolled back to archive %s (v%d)", prev.archive.archive_id, prev.version)
        return prev.archive

    def pin(self, entry_id: str) -> ArchiveEntry:
        """Serve this entry whatever the weights, until unpin() (UnknownEntryError if absent)."""
        with self._write_lock:
            s = self._current()
            entry = s.archive.entry(entry_id)
            self._state = _State(s.archive, s.selector, s.version, entry)
        return entry

    def unpin(self) -> None:
        """Back to selection by weights (no-op when nothing is pinned)."""
        with self._write_lock:
            s = self._state
            if s is not None and s.pinned is not None:
                self._state = _State(s.archive, s.selector, s.version, None)


class ManifestStore(PolicyStore):
    """A `PolicyStore` that reads archives without sessions (`sessions=False`): selection from the manifest."""

    def __init__(
        self,
        expected_layouts: LayoutsLike,
        expected_config_hash: str | None = None,
        history: int = 5,
        *,
        mode: Mode = "nearest",
        distance_weights: WeightsLike | None = None,
    ) -> None:
        super().__init__(
            expected_layouts,
            expected_config_hash,
            history,
            mode=mode,
            distance_weights=distance_weights,
            sessions=False,
        )
