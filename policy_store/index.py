"""An archive checked from its manifest and files alone: no ONNX Runtime.

`read_archive` runs every check that needs no session, in the loader's order:
manifest schema and fields, environment config hash, layouts against the
caller's, entry weights, every file present and inside the archive, every
checksum. What it returns (`ArchiveIndex`) is enough to select an entry (the
entries' conditioning weights and objective means), pin one, list them and
audit a change. `load_archive` (policy_store.loader) runs the same checks, then
builds the sessions and warms every entry up; a process that only selects (the
edge service's interface process) never imports ONNX Runtime.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from policy_store.errors import (
    ArchiveError,
    ChecksumMismatchError,
    ConfigMismatchError,
    ManifestError,
    MissingFileError,
    UnknownEntryError,
)
from policy_store.layout_check import check_layouts
from policy_store.manifest import MANIFEST_NAME, Entry, Layouts, Manifest, parse_manifest, sha256_file
from policy_store.selection import Selector
from policy_store.weights import WeightsLike

LayoutsLike = Layouts | Mapping[str, Any]
Identity = tuple[int, int, int, int]


def coerce_layouts(layouts: LayoutsLike) -> Layouts:
    """Accept a `Layouts` or its dict form (e.g. `sim_client.layout.layouts_dict()`)."""
    if isinstance(layouts, Layouts):
        return layouts
    try:
        return Layouts.model_validate(dict(layouts))
    except ValidationError as exc:
        raise ValueError(f"expected layouts are invalid: {exc}") from None


class ArchiveEntry:
    """One archive entry as its manifest describes it: id, file, conditioning weights.

    `LoadedEntry` (policy_store.session) adds its ONNX session; an entry of an
    archive read without sessions (`read_archive`) cannot act.
    """

    __slots__ = ("entry", "file", "weights")

    def __init__(self, entry: Entry) -> None:
        self.entry = entry
        self.file = entry.file
        w = np.asarray(entry.weights, dtype=np.float64)
        w.setflags(write=False)
        self.weights: NDArray[np.float64] = w

    @property
    def id(self) -> str:
        return self.entry.id

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        raise TypeError(f"entry {self.id!r} was read without an ONNX session (manifest only): it cannot act")

    def __repr__(self) -> str:
        return f"ArchiveEntry(id={self.id!r}, file={self.file!r}, weights={self.entry.weights})"


@dataclass(frozen=True, eq=False)
class ArchiveIndex:
    """Manifest, entries (manifest order) and the selection matrices of a checked archive.

    `archive_id` is a prefix of the manifest's sha256: the same bytes give the
    same id, so logs can tell two loads of one archive from two archives.
    """

    path: Path
    manifest: Manifest
    archive_id: str
    entries: tuple[ArchiveEntry, ...]
    weight_matrix: NDArray[np.float64]  # (n_entries, 6), read-only
    objective_matrix: NDArray[np.float64]  # (n_entries, 6) objective means, read-only
    loaded_at: datetime
    load_seconds: float
    by_id: Mapping[str, ArchiveEntry] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "by_id", MappingProxyType({e.id: e for e in self.entries}))
        for m in (self.weight_matrix, self.objective_matrix):
            m.setflags(write=False)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.entries]

    @property
    def files(self) -> list[str]:
        """The distinct policy files, in manifest order."""
        return list(dict.fromkeys(e.file for e in self.entries))

    @property
    def created_at(self) -> datetime:
        return self.manifest.created_at

    def entry(self, entry_id: str) -> ArchiveEntry:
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
            f"{type(self).__name__}(id={self.archive_id}, path={str(self.path)!r}, entries={len(self.entries)}, "
            f"files={len(self.files)}, created_at={self.created_at.isoformat()})"
        )


# --- the checks ----------------------------------------------------------------------------


def identity(p: Path) -> Identity:
    st = p.stat()
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def read_manifest_file(root: Path) -> tuple[Manifest, str, Path]:
    """The parsed manifest of the archive directory `root`, its archive id and its path."""
    mpath = root / MANIFEST_NAME
    try:
        raw = mpath.read_bytes()
    except FileNotFoundError:
        raise MissingFileError("manifest not found", mpath) from None
    except OSError as exc:
        raise ManifestError(f"cannot read manifest: {exc}", mpath) from None
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ManifestError(f"not valid JSON: {exc}", mpath) from None
    return parse_manifest(data, mpath), hashlib.sha256(raw).hexdigest()[:12], mpath


def resolve_files(root: Path, manifest: Manifest, mpath: Path) -> dict[str, tuple[Path, list[Entry]]]:
    """Group entries by file, refuse paths escaping the archive (symlinks), require presence."""
    groups: dict[str, tuple[Path, list[Entry]]] = {}
    base = root.resolve()
    for e in manifest.entries:
        if e.file not in groups:
            p = root / e.file
            try:
                inside = p.resolve().is_relative_to(base)
            except (OSError, RuntimeError) as exc:  # symlink loops: RuntimeError before Python 3.13
                raise ManifestError(f"entry {e.id!r}: cannot resolve file {e.file!r}: {exc}", mpath) from None
            if not inside:
                raise ManifestError(f"entry {e.id!r}: file {e.file!r} resolves outside the archive", mpath)
            groups[e.file] = (p, [])
        groups[e.file][1].append(e)
    for p, entries in groups.values():
        if not p.is_file():
            raise MissingFileError(f"policy file missing (entries {', '.join(x.id for x in entries)})", p)
    return groups


def check_file(p: Path, entries: list[Entry]) -> Identity:
    """The file's checksum against its entries'; returns its identity as of before the hashing."""
    try:
        before = identity(p)
        actual = sha256_file(p)
    except OSError as exc:
        raise ArchiveError(f"cannot read policy file: {exc}", p) from None
    wrong = [e for e in entries if e.sha256 != actual]
    if wrong:
        raise ChecksumMismatchError(p, wrong[0].sha256, actual, [e.id for e in wrong])
    return before


@dataclass(frozen=True)
class Checked:
    """What the manifest-level checks found: the loader goes on from here to the sessions."""

    root: Path
    manifest: Manifest
    archive_id: str
    mpath: Path
    groups: dict[str, tuple[Path, list[Entry]]]


def archive_root(path: str | Path) -> Path:
    root = Path(path)
    if root.name == MANIFEST_NAME and root.is_file():
        root = root.parent
    if not root.is_dir():
        raise MissingFileError("archive directory not found", root)
    return root


def check_manifest(path: str | Path, expected_layouts: LayoutsLike, expected_config_hash: str | None) -> Checked:
    """Manifest schema and fields, config hash, layouts, files present (not yet their checksums)."""
    root = archive_root(path)
    expected = coerce_layouts(expected_layouts)
    manifest, archive_id, mpath = read_manifest_file(root)
    if expected_config_hash is not None and manifest.env_config_hash != expected_config_hash:
        raise ConfigMismatchError(
            f"env_config_hash {manifest.env_config_hash!r} differs from the expected {expected_config_hash!r}", mpath
        )
    check_layouts(expected, manifest.layouts, mpath)
    return Checked(root, manifest, archive_id, mpath, resolve_files(root, manifest, mpath))


def matrices(manifest: Manifest, mpath: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The entries' conditioning weights and objective means, (n, 6) each."""
    weights = np.array([e.weights for e in manifest.entries], dtype=np.float64)
    means = np.array([e.objectives.mean for e in manifest.entries], dtype=np.float64)
    if not (np.all(np.isfinite(weights)) and np.all(np.isfinite(means))):  # guarded upstream; belt and braces
        raise ManifestError("non-finite weights or objective means", mpath)
    return weights, means


def read_archive(
    path: str | Path, expected_layouts: LayoutsLike, expected_config_hash: str | None = None
) -> ArchiveIndex:
    """Every check of `load_archive` that needs no ONNX Runtime, and the entries to select from.

    Raises the same ArchiveError subclasses with the same messages as `load_archive`;
    what it cannot find out (a file that is no graph, wrong input/output shapes, a
    warm-up action that is not finite or out of bounds) is left to whoever builds the
    sessions.
    """
    t0 = time.perf_counter()
    c = check_manifest(path, expected_layouts, expected_config_hash)
    for p, entries in c.groups.values():
        check_file(p, entries)
    weights, means = matrices(c.manifest, c.mpath)
    return ArchiveIndex(
        path=c.root,
        manifest=c.manifest,
        archive_id=c.archive_id,
        entries=tuple(ArchiveEntry(e) for e in c.manifest.entries),
        weight_matrix=weights,
        objective_matrix=means,
        loaded_at=datetime.now(UTC),
        load_seconds=time.perf_counter() - t0,
    )


__all__ = ["ArchiveEntry", "ArchiveIndex", "LayoutsLike", "coerce_layouts", "read_archive"]
