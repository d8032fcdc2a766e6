"""A validated, preloaded archive: immutable once built, safe to share between threads."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

from policy_store.index import ArchiveIndex

if TYPE_CHECKING:  # annotations only: importing this module must not import ONNX Runtime
    import onnxruntime as ort

    from policy_store.session import LoadedEntry


@dataclass(frozen=True, eq=False, repr=False)
class LoadedArchive(ArchiveIndex):
    """An `ArchiveIndex` whose entries have their sessions: one per distinct file, each warmed up.

    `archive_id` is a prefix of the manifest's sha256: the same bytes give the
    same id, so logs can tell two loads of one archive from two archives.
    """

    entries: tuple[LoadedEntry, ...]
    sessions: Mapping[str, ort.InferenceSession] = field(kw_only=True)
    by_id: Mapping[str, LoadedEntry] = field(init=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "sessions", MappingProxyType(dict(self.sessions)))

    def entry(self, entry_id: str) -> LoadedEntry:
        """The entry with this id (UnknownEntryError lists a few valid ids)."""
        entry: LoadedEntry = super().entry(entry_id)  # type: ignore[assignment]
        return entry
