"""Typed, human-readable errors of the policy store.

Every error raised while reading, validating or serving an archive is an
`ArchiveError`: callers (the edge service, the trainer's export step) catch one
type, log `str(err)` and know both *which file* and *why*.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


class ArchiveError(Exception):
    """Base class. `path` is the offending file (None when no file is involved)."""

    def __init__(self, reason: str, path: str | Path | None = None) -> None:
        self.reason = reason
        self.path: Path | None = Path(path) if path is not None else None
        super().__init__(f"{self.path}: {reason}" if self.path is not None else reason)


class MissingFileError(ArchiveError):
    """The manifest or a file it references does not exist."""


class ChecksumMismatchError(ArchiveError):
    """A file's sha256 differs from the one the manifest declares."""

    def __init__(self, path: str | Path, expected: str, actual: str, entry_ids: Sequence[str] = ()) -> None:
        self.expected = expected
        self.actual = actual
        who = f" (entries {', '.join(entry_ids)})" if entry_ids else ""
        super().__init__(f"sha256 mismatch{who}: manifest says {expected[:12]}…, file has {actual[:12]}…", path)


class UnsupportedSchemaError(ArchiveError):
    """The manifest's schema major version is not the one this store reads."""


class ManifestError(ArchiveError):
    """The manifest is not valid JSON or does not follow the schema."""


class ConfigMismatchError(ArchiveError):
    """The archive was trained for another environment configuration."""


class LayoutMismatchError(ArchiveError):
    """The archive's observation/action/objective layouts differ from the caller's."""

    def __init__(self, differences: Sequence[str], path: str | Path | None = None) -> None:
        self.differences = list(differences)
        super().__init__("; ".join(self.differences), path)


class GraphLoadError(ArchiveError):
    """ONNX Runtime cannot load or run the graph."""


class GraphShapeError(ArchiveError):
    """The graph's input/output count, dtype or shape does not match the layouts."""


class NonFiniteOutputError(ArchiveError):
    """The warm-up inference produced NaN or infinite actions."""


class OutputOutOfBoundsError(ArchiveError):
    """The warm-up inference produced actions outside [-1, 1]."""


class InvalidWeightsError(ArchiveError):
    """A preference weight vector is unusable (manifest entry or requested weights)."""


class UnknownEntryError(ArchiveError):
    """No entry with this id in the active archive."""


class NoActiveArchiveError(ArchiveError):
    """The store has not loaded an archive yet."""


class NothingToRollBackError(ArchiveError):
    """rollback() with no previous archive kept."""


__all__ = [
    "ArchiveError",
    "ChecksumMismatchError",
    "ConfigMismatchError",
    "GraphLoadError",
    "GraphShapeError",
    "InvalidWeightsError",
    "LayoutMismatchError",
    "ManifestError",
    "MissingFileError",
    "NoActiveArchiveError",
    "NonFiniteOutputError",
    "NothingToRollBackError",
    "OutputOutOfBoundsError",
    "UnknownEntryError",
    "UnsupportedSchemaError",
]


def rebuild(kind: str, reason: str, path: str | Path | None) -> ArchiveError:
    """The ArchiveError `kind` (a class name above) with this reason and path, e.g. from another process.

    Its message is the one the original had: `str()` is built from reason and path alone.
    """
    cls = globals().get(kind)
    if not (isinstance(cls, type) and issubclass(cls, ArchiveError)):
        cls = ArchiveError
    err = cls.__new__(cls)
    ArchiveError.__init__(err, reason, path)
    return err
