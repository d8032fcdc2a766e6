"""Load an archive and validate all of it before anything can go live.

Order of checks (cheap and most telling first): manifest schema and fields,
environment config hash, layouts against the caller's, entry weights, every
file present, every checksum, every graph loads with the right input/output,
one warm-up inference per entry. ONNX Runtime reads each file itself (half the
resident memory of building from bytes); the file's identity (device, inode,
size, mtime) must be the same before hashing and after the session is built.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray
from pydantic import ValidationError

from policy_store.archive import LoadedArchive
from policy_store.errors import (
    ArchiveError,
    ChecksumMismatchError,
    ConfigMismatchError,
    GraphLoadError,
    GraphShapeError,
    ManifestError,
    MissingFileError,
    NonFiniteOutputError,
    OutputOutOfBoundsError,
)
from policy_store.layout_check import check_layouts
from policy_store.manifest import MANIFEST_NAME, Entry, Layouts, LayoutSpec, Manifest, parse_manifest, sha256_file
from policy_store.session import LoadedEntry, create_session
from policy_store.weights import N_OBJECTIVES

#: Warm-up actions may exceed [-1, 1] by float32 rounding of a final tanh/scale, no more.
BOUND_TOLERANCE = 1e-6
WEIGHTS_FIELD = "weights"

LayoutsLike = Layouts | Mapping[str, Any]


def coerce_layouts(layouts: LayoutsLike) -> Layouts:
    """Accept a `Layouts` or its dict form (e.g. `sim_client.layout.layouts_dict()`)."""
    if isinstance(layouts, Layouts):
        return layouts
    try:
        return Layouts.model_validate(dict(layouts))
    except ValidationError as exc:
        raise ValueError(f"expected layouts are invalid: {exc}") from None


def weight_field_index(observation: LayoutSpec) -> slice | NDArray[np.intp] | None:
    """Where `weights.0 .. weights.5` sit in the observation (a slice when contiguous)."""
    names = [f"{WEIGHTS_FIELD}.{j}" for j in range(N_OBJECTIVES)]
    pos = {n: i for i, n in enumerate(observation.names)}
    if not all(n in pos for n in names):
        return None
    idx = [pos[n] for n in names]
    if idx == list(range(idx[0], idx[0] + N_OBJECTIVES)):
        return slice(idx[0], idx[0] + N_OBJECTIVES)
    return np.array(idx, dtype=np.intp)


def reference_observation(observation: LayoutSpec) -> NDArray[np.float32]:
    """Midpoint of the observation bounds: an in-distribution input every policy must handle."""
    low = np.asarray(observation.low, dtype=np.float64)
    high = np.asarray(observation.high, dtype=np.float64)
    return ((low + high) / 2.0).astype(np.float32)


def _check_io(session: ort.InferenceSession, layouts: Layouts, path: Path) -> None:
    """One float32 input [batch, n_obs] and one float32 output [batch, n_action]."""
    for kind, args, n in (
        ("input", session.get_inputs(), layouts.observation.size),
        ("output", session.get_outputs(), layouts.action.size),
    ):
        if len(args) != 1:
            raise GraphShapeError(f"graph has {len(args)} {kind}s ({[a.name for a in args]}), expected 1", path)
        a = args[0]
        if a.type != "tensor(float)":
            raise GraphShapeError(f"{kind} {a.name!r} is {a.type}, expected tensor(float) (float32)", path)
        shape = list(a.shape)
        ok = len(shape) == 2 and (shape[0] is None or isinstance(shape[0], str) or shape[0] == 1) and shape[1] == n
        if not ok:
            raise GraphShapeError(
                f"{kind} {a.name!r} has shape {shape}, expected [batch, {n}] "
                f"({'observation' if kind == 'input' else 'action'} layout has {n} elements)",
                path,
            )


def _identity(p: Path) -> tuple[int, int, int, int]:
    st = p.stat()
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def release_free_memory() -> None:
    """Hand the heap freed by parsing back to the OS (glibc only; a no-op elsewhere).

    Loading churns through tens of MB of protobuf buffers; without this the
    process keeps them resident after every hot swap.
    """
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _read_manifest(root: Path) -> tuple[Manifest, str, Path]:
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


def _resolve_files(root: Path, manifest: Manifest, mpath: Path) -> dict[str, tuple[Path, list[Entry]]]:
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


def _offenders(out: NDArray[np.float32], mask: NDArray[np.bool_]) -> str:
    idx = np.flatnonzero(mask)
    shown = ", ".join(f"[{i}] = {out[i]:.4g}" for i in idx[:5])
    return shown + (f" (+{len(idx) - 5} more)" if len(idx) > 5 else "")


def _warm_up(entry: LoadedEntry, obs: NDArray[np.float32], n_action: int, path: Path) -> None:
    try:
        out = entry.act(obs)
    except Exception as exc:  # ORT raises its own exception types
        raise GraphLoadError(f"entry {entry.id!r}: warm-up inference failed: {exc}", path) from None
    if out.shape != (n_action,):
        raise GraphShapeError(f"entry {entry.id!r}: warm-up output shape {out.shape}, expected ({n_action},)", path)
    if not np.all(np.isfinite(out)):
        raise NonFiniteOutputError(
            f"entry {entry.id!r}: warm-up action is not finite at {_offenders(out, ~np.isfinite(out))}", path
        )
    outside = np.abs(out) > 1.0 + BOUND_TOLERANCE
    if np.any(outside):
        raise OutputOutOfBoundsError(
            f"entry {entry.id!r}: warm-up action outside [-1, 1] at {_offenders(out, outside)}", path
        )


def load_archive(
    path: str | Path,
    expected_layouts: LayoutsLike,
    expected_config_hash: str | None = None,
    *,
    enable_cpu_mem_arena: bool = False,
) -> LoadedArchive:
    """Fully validate and preload the archive at `path` (its directory or its manifest).

    Raises an ArchiveError subclass naming the file and the reason; returns a
    LoadedArchive whose every session has already run once.
    """
    t0 = time.perf_counter()
    root = Path(path)
    if root.name == MANIFEST_NAME and root.is_file():
        root = root.parent
    if not root.is_dir():
        raise MissingFileError("archive directory not found", root)
    expected = coerce_layouts(expected_layouts)
    manifest, archive_id, mpath = _read_manifest(root)
    if expected_config_hash is not None and manifest.env_config_hash != expected_config_hash:
        raise ConfigMismatchError(
            f"env_config_hash {manifest.env_config_hash!r} differs from the expected {expected_config_hash!r}", mpath
        )
    check_layouts(expected, manifest.layouts, mpath)
    layouts = manifest.layouts
    groups = _resolve_files(root, manifest, mpath)

    sessions: dict[str, ort.InferenceSession] = {}
    for file, (p, entries) in groups.items():
        try:
            before = _identity(p)
            actual = sha256_file(p)
        except OSError as exc:
            raise ArchiveError(f"cannot read policy file: {exc}", p) from None
        wrong = [e for e in entries if e.sha256 != actual]
        if wrong:
            raise ChecksumMismatchError(p, wrong[0].sha256, actual, [e.id for e in wrong])
        try:
            session = create_session(p, enable_cpu_mem_arena=enable_cpu_mem_arena)
        except Exception as exc:  # onnxruntime's exceptions share no public base class
            raise GraphLoadError(f"ONNX Runtime cannot load the graph: {exc}", p) from None
        # ORT read the file again: make sure it is still the file that was checksummed.
        if _identity(p) != before:
            raise ArchiveError("file changed on disk while loading (device, inode, size or mtime differ)", p)
        _check_io(session, layouts, p)
        sessions[file] = session

    w_index = weight_field_index(layouts.observation)
    obs = reference_observation(layouts.observation)
    loaded = tuple(LoadedEntry(e, sessions[e.file], layouts.observation.size, w_index) for e in manifest.entries)
    for le in loaded:
        _warm_up(le, obs, layouts.action.size, groups[le.file][0])

    weights = np.array([e.weights for e in manifest.entries], dtype=np.float64)
    means = np.array([e.objectives.mean for e in manifest.entries], dtype=np.float64)
    if not (np.all(np.isfinite(weights)) and np.all(np.isfinite(means))):  # guarded upstream; belt and braces
        raise ManifestError("non-finite weights or objective means", mpath)
    release_free_memory()
    return LoadedArchive(
        path=root,
        manifest=manifest,
        archive_id=archive_id,
        entries=loaded,
        sessions=sessions,
        weight_matrix=weights,
        objective_matrix=means,
        loaded_at=datetime.now(UTC),
        load_seconds=time.perf_counter() - t0,
    )


__all__ = [
    "BOUND_TOLERANCE",
    "LayoutsLike",
    "coerce_layouts",
    "load_archive",
    "reference_observation",
    "weight_field_index",
]
