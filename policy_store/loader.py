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
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from policy_store.archive import LoadedArchive
from policy_store.errors import (
    ArchiveError,
    GraphLoadError,
    GraphShapeError,
    NonFiniteOutputError,
    OutputOutOfBoundsError,
)
from policy_store.index import LayoutsLike, check_file, check_manifest, coerce_layouts, identity, matrices
from policy_store.manifest import Layouts, LayoutSpec
from policy_store.session import LoadedEntry, create_session
from policy_store.weights import N_OBJECTIVES

#: Warm-up actions may exceed [-1, 1] by float32 rounding of a final tanh/scale, no more.
BOUND_TOLERANCE = 1e-6
WEIGHTS_FIELD = "weights"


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


def release_free_memory() -> None:
    """Hand the heap freed by parsing back to the OS (glibc only; a no-op elsewhere).

    Loading churns through tens of MB of protobuf buffers; without this the
    process keeps them resident after every hot swap.
    """
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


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
    c = check_manifest(path, expected_layouts, expected_config_hash)
    manifest, groups = c.manifest, c.groups
    layouts = manifest.layouts

    sessions: dict[str, ort.InferenceSession] = {}
    for file, (p, entries) in groups.items():
        before = check_file(p, entries)
        try:
            session = create_session(p, enable_cpu_mem_arena=enable_cpu_mem_arena)
        except Exception as exc:  # onnxruntime's exceptions share no public base class
            raise GraphLoadError(f"ONNX Runtime cannot load the graph: {exc}", p) from None
        # ORT read the file again: make sure it is still the file that was checksummed.
        if identity(p) != before:
            raise ArchiveError("file changed on disk while loading (device, inode, size or mtime differ)", p)
        _check_io(session, layouts, p)
        sessions[file] = session

    w_index = weight_field_index(layouts.observation)
    obs = reference_observation(layouts.observation)
    loaded = tuple(LoadedEntry(e, sessions[e.file], layouts.observation.size, w_index) for e in manifest.entries)
    for le in loaded:
        _warm_up(le, obs, layouts.action.size, groups[le.file][0])

    weights, means = matrices(manifest, c.mpath)
    release_free_memory()
    return LoadedArchive(
        path=c.root,
        manifest=manifest,
        archive_id=c.archive_id,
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
