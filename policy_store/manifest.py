"""The archive manifest: the contract between the trainer and the edge service.

An archive is one directory holding `manifest.json` and the ONNX files its
entries reference. The schema is versioned `major.minor`: a reader refuses a
different major (the structure changed) and accepts any minor (fields were only
added; unknown fields are ignored, so an older reader still works).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from datetime import datetime
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Final

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from policy_store.errors import InvalidWeightsError, ManifestError, MissingFileError, UnsupportedSchemaError
from policy_store.weights import N_OBJECTIVES, weights_problem

SCHEMA_VERSION: Final = "1.0"
MANIFEST_NAME: Final = "manifest.json"
_VERSION_RE: Final = re.compile(r"^(\d+)\.(\d+)$")


def schema_major(version: str) -> int:
    """Major part of a `major.minor` version string (ValueError when malformed)."""
    m = _VERSION_RE.match(version)
    if m is None:
        raise ValueError(f"schema_version must look like 'major.minor', got {version!r}")
    return int(m.group(1))


SUPPORTED_MAJOR: Final = schema_major(SCHEMA_VERSION)


class _Model(BaseModel):
    # Frozen: a loaded archive is shared between threads and must not change under them.
    model_config = ConfigDict(frozen=True, extra="ignore")


class LayoutSpec(_Model):
    """One flat float32 vector: element names, units and bounds, in order."""

    names: list[str]
    units: list[str]
    low: list[float]
    high: list[float]

    @model_validator(mode="after")
    def _same_length(self) -> LayoutSpec:
        lengths = {k: len(getattr(self, k)) for k in self._vector_fields()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"layout vectors differ in length: {lengths}")
        if len(set(self.names)) != len(self.names):
            dup = sorted({n for n in self.names if self.names.count(n) > 1})
            raise ValueError(f"duplicate element names {dup}")
        bad = [self.names[i] for i, (lo, hi) in enumerate(zip(self.low, self.high, strict=True)) if not lo <= hi]
        if bad:
            raise ValueError(f"low > high (or NaN) for {bad}")
        return self

    def _vector_fields(self) -> tuple[str, ...]:
        return ("names", "units", "low", "high")

    @property
    def size(self) -> int:
        return len(self.names)


class ActionLayoutSpec(LayoutSpec):
    """The action layout also carries the physical range each [-1, 1] element maps onto."""

    physical_low: list[float]
    physical_high: list[float]

    def _vector_fields(self) -> tuple[str, ...]:
        return ("names", "units", "low", "high", "physical_low", "physical_high")


class Layouts(_Model):
    """The three layouts an archive was trained with."""

    observation: LayoutSpec
    action: ActionLayoutSpec
    objectives: list[str]

    @field_validator("objectives")
    @classmethod
    def _six_objectives(cls, v: list[str]) -> list[str]:
        if len(v) != N_OBJECTIVES:
            raise ValueError(f"expected {N_OBJECTIVES} objectives, got {len(v)}")
        if len(set(v)) != len(v):
            raise ValueError(f"duplicate objective names in {v}")
        return v


class ObjectiveEstimate(_Model):
    """Evaluated objective vector: mean and the half-width of its 95 % confidence interval."""

    mean: list[float]
    ci95: list[float]

    @field_validator("mean", "ci95")
    @classmethod
    def _six_finite(cls, v: list[float]) -> list[float]:
        if len(v) != N_OBJECTIVES:
            raise ValueError(f"expected {N_OBJECTIVES} values, got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"values must be finite, got {v}")
        return v

    @field_validator("ci95")
    @classmethod
    def _non_negative(cls, v: list[float]) -> list[float]:
        if any(x < 0 for x in v):
            raise ValueError(f"ci95 half-widths must be >= 0, got {v}")
        return v


class Entry(_Model):
    """One Pareto-front point: a policy file, the weights it is conditioned on, its evaluation."""

    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    file: str
    sha256: str = Field(pattern=r"^[0-9a-fA-F]{64}$")
    # Checked by `check_entry_weights` (InvalidWeightsError) rather than here (ManifestError),
    # so the caller can tell a broken front from a broken file.
    weights: list[float]
    objectives: ObjectiveEstimate
    kpis: dict[str, float | None] = {}
    episodes: int = Field(ge=1)

    @field_validator("file")
    @classmethod
    def _relative_inside(cls, v: str) -> str:
        if not v:
            raise ValueError("file must not be empty")
        if PurePosixPath(v).is_absolute() or PureWindowsPath(v).is_absolute() or PureWindowsPath(v).drive:
            raise ValueError(f"file must be relative to the archive directory, got {v!r}")
        if ".." in PurePosixPath(v.replace("\\", "/")).parts:
            raise ValueError(f"file must not contain '..', got {v!r}")
        return v

    @field_validator("sha256")
    @classmethod
    def _lower(cls, v: str) -> str:
        return v.lower()


class Manifest(_Model):
    """`manifest.json`."""

    schema_version: str
    created_at: datetime
    source_commit: str
    env_config_hash: str
    algorithm: str
    layouts: Layouts
    entries: list[Entry] = Field(min_length=1)
    training: dict[str, Any] = {}

    @field_validator("schema_version")
    @classmethod
    def _supported(cls, v: str) -> str:
        if schema_major(v) != SUPPORTED_MAJOR:
            raise ValueError(f"schema major {schema_major(v)} is not supported (this store reads {SCHEMA_VERSION})")
        return v

    @model_validator(mode="after")
    def _unique_ids(self) -> Manifest:
        ids = [e.id for e in self.entries]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate entry ids {dup}")
        return self


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _loc(loc: tuple[int | str, ...], raw: Any) -> str:
    """`entries[3](id='p3').objectives.mean` from pydantic's location tuple."""
    out = ""
    node = raw
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            try:
                node = node[part]
                if isinstance(node, dict) and isinstance(node.get("id"), str):
                    out += f"(id={node['id']!r})"
            except (IndexError, KeyError, TypeError):
                node = None
        else:
            out += f".{part}" if out else str(part)
            node = node.get(part) if isinstance(node, dict) else None
    return out or "manifest"


def check_entry_weights(manifest: Manifest, path: str | Path | None = None) -> None:
    """Every entry's weights: six finite, non-negative values summing to 1 (InvalidWeightsError)."""
    for i, e in enumerate(manifest.entries):
        reason = weights_problem(e.weights, require_sum_one=True)
        if reason is not None:
            raise InvalidWeightsError(f"entries[{i}](id={e.id!r}).weights: {reason}", path)


def parse_manifest(data: Any, path: str | Path | None = None) -> Manifest:
    """Validate already-decoded JSON. Checks the schema major first, so a future
    structure is reported as UnsupportedSchemaError rather than as field errors."""
    if not isinstance(data, dict):
        raise ManifestError(f"manifest must be a JSON object, got {type(data).__name__}", path)
    version = data.get("schema_version")
    if not isinstance(version, str):
        raise ManifestError(f"schema_version: missing or not a string (got {version!r})", path)
    try:
        major = schema_major(version)
    except ValueError as exc:
        raise ManifestError(f"schema_version: {exc}", path) from None
    if major != SUPPORTED_MAJOR:
        raise UnsupportedSchemaError(
            f"schema_version {version!r} has major {major}; this store reads major {SUPPORTED_MAJOR} "
            f"({SCHEMA_VERSION}, any minor)",
            path,
        )
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as exc:
        problems = [
            f"{_loc(tuple(err['loc']), data)}: {err['msg'].removeprefix('Value error, ')}" for err in exc.errors()
        ]
        more = f" (+{len(problems) - 5} more)" if len(problems) > 5 else ""
        raise ManifestError("; ".join(problems[:5]) + more, path) from None
    check_entry_weights(manifest, path)
    return manifest


def manifest_path(path: str | Path) -> Path:
    """The manifest file of an archive given as its directory or as the `.json` file itself."""
    p = Path(path)
    return p if p.suffix == ".json" and not p.is_dir() else p / MANIFEST_NAME


def read_manifest(path: str | Path) -> Manifest:
    """Read and validate `manifest.json` (path: the archive directory or the file)."""
    p = manifest_path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissingFileError("manifest not found", p) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"cannot read manifest: {exc}", p) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ManifestError(f"not valid JSON: {exc}", p) from None
    return parse_manifest(data, p)


def write_manifest(manifest: Manifest, path: str | Path) -> Path:
    """Validate and write atomically (temp file + rename): a reader never sees half a manifest.

    `path` is the archive directory or the manifest file. Returns the file written.
    """
    p = manifest_path(path)
    check_entry_weights(manifest, p)
    text = manifest.model_dump_json(indent=2)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".manifest.", suffix=".tmp", dir=p.parent)
    try:
        # mkstemp creates the file 0600; an archive is read by the service's own user
        # (in the container, not the one who exported it), like the ONNX files beside it.
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text + "\n")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p
