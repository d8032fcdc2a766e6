"""A validated, preloaded archive: immutable once built, safe to share between threads."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from types import MappingProxyType

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from policy_store.errors import UnknownEntryError
from policy_store.manifest import Manifest
from policy_store.selection import Selector
from policy_store.session import LoadedEntry
from policy_store.weights import WeightsLike


@dataclass(frozen=True, eq=False)
class LoadedArchive:
    """Manifest, entries (manifest order), one session per distinct file, and the selection matrices.

    `archive_id` is a prefix of the manifest's sha256: the same bytes give the
    same id, so logs can tell two loads of one archive from two archives.
    """

    path: Path
    manifest: Manifest
    archive_id: str
    entries: tuple[LoadedEntry, ...]
    sessions: Mapping[str, ort.InferenceSession]
    weight_matrix: NDArray[np.float64]  # (n_entries, 6), read-only
    objective_matrix: NDArray[np.float64]  # (n_entries, 6) objective means, read-only
    loaded_at: datetime
    load_seconds: float
    by_id: Mapping[str, LoadedEntry] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "by_id", MappingProxyType({e.id: e for e in self.entries}))
        object.__setattr__(self, "sessions", MappingProxyType(dict(self.sessions)))
        for m in (self.weight_matrix, self.objective_matrix):
            m.setflags(write=False)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.entries]

    @property
    def created_at(self) -> datetime:
        return self.manifest.created_at

    def entry(self, entry_id: str) -> LoadedEntry:
        """The entry with this id (UnknownEntryError lists a few valid ids)."""
        try:
            return self.by_id[entry_id]
        except KeyError:
            known = ", ".join(sorted(self.by_id)[:5])
            raise UnknownEntryError(
                f"no entry {entry_id!r} in archive {self.archive_id} ({len(self.entries)} entries: {known}, …)",
                self.path,
            ) from None

    def selector(self, distance_weights: WeightsLike | None = None) -> Selector:
        """A Selector over this archive's entries (indices are positions in `entries`)."""
        return Selector(self.ids, self.weight_matrix, self.objective_matrix, distance_weights)

    def __repr__(self) -> str:
        return (
            f"LoadedArchive(id={self.archive_id}, path={str(self.path)!r}, entries={len(self.entries)}, "
            f"files={len(self.sessions)}, created_at={self.created_at.isoformat()})"
        )
