"""Manifest schema: round trip, versioning, field errors that name the field, weight checks."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from policy_store import (
    SCHEMA_VERSION,
    ArchiveError,
    InvalidWeightsError,
    ManifestError,
    MissingFileError,
    UnsupportedSchemaError,
    read_manifest,
    sha256_file,
    write_manifest,
)
from policy_store.manifest import MANIFEST_NAME, Entry, parse_manifest

from .conftest import ArchiveFactory, edit_manifest


def _raw(archive: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((archive / MANIFEST_NAME).read_text())
    return data


def test_round_trip_and_checksums(make_archive: ArchiveFactory, tmp_path: Path) -> None:
    arch = make_archive(n_entries=3)
    m = read_manifest(arch)
    assert m.schema_version == SCHEMA_VERSION
    assert [e.id for e in m.entries] == ["p000", "p001", "p002"]
    for e in m.entries:
        assert sha256_file(arch / e.file) == e.sha256
        assert math.isclose(sum(e.weights), 1.0, abs_tol=1e-9)
    out = write_manifest(m, tmp_path / "copy")
    assert out == tmp_path / "copy" / MANIFEST_NAME
    assert read_manifest(out) == m
    assert read_manifest(arch / MANIFEST_NAME) == m  # the file itself works too


def test_written_manifest_is_readable_by_other_users(make_archive: ArchiveFactory, tmp_path: Path) -> None:
    # The service in the container runs as its own user, not the one who exported.
    out = write_manifest(read_manifest(make_archive(n_entries=1)), tmp_path / "copy")
    assert out.stat().st_mode & 0o777 == 0o644


def test_sim_client_style_layouts_with_extra_keys_are_accepted(make_archive: ArchiveFactory) -> None:
    """Layout dicts carry a 'kind' key and future minors may add fields: unknown keys are ignored."""
    arch = make_archive()

    def add(d: dict[str, Any]) -> None:
        d["layouts"]["observation"]["kind"] = "observation"
        d["future_field"] = {"x": 1}
        d["schema_version"] = "1.9"

    edit_manifest(arch, add)
    assert read_manifest(arch).schema_version == "1.9"


def test_major_version_refused_before_field_checks(make_archive: ArchiveFactory) -> None:
    arch = make_archive()
    edit_manifest(arch, lambda d: d.update(schema_version="2.0", entries="a new structure"))
    with pytest.raises(UnsupportedSchemaError, match=r"major 2.*reads major 1") as exc:
        read_manifest(arch)
    assert exc.value.path == arch / MANIFEST_NAME


@pytest.mark.parametrize("version", ["1", "v1.0", "", 1.0])
def test_malformed_version(make_archive: ArchiveFactory, version: object) -> None:
    arch = make_archive()
    edit_manifest(arch, lambda d: d.update(schema_version=version))
    with pytest.raises(ManifestError, match="schema_version"):
        read_manifest(arch)


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d["entries"][1].update(id="has space"), r"entries\[1\]\(id='has space'\)\.id"),
        (lambda d: d["entries"][0].update(id=""), r"entries\[0\]\(id=''\)\.id"),
        (lambda d: d["entries"][1].update(id="p000"), "duplicate entry ids"),
        (lambda d: d["entries"][0].update(file="../outside.onnx"), r"entries\[0\]\(id='p000'\)\.file.*'\.\.'"),
        (lambda d: d["entries"][0].update(file="/abs/p.onnx"), r"\.file.*relative"),
        (lambda d: d["entries"][0].update(sha256="abc"), r"entries\[0\]\(id='p000'\)\.sha256"),
        (lambda d: d["entries"][0].update(episodes=0), r"\.episodes"),
        (lambda d: d["entries"][2]["objectives"].update(mean=[0.1] * 5), r"entries\[2\].*objectives\.mean.*6"),
        (lambda d: d["entries"][0]["objectives"].update(ci95=[-0.1] + [0.1] * 5), r"objectives\.ci95.*>= 0"),
        (lambda d: d["entries"][0]["objectives"].update(mean=[math.inf] + [0.1] * 5), r"objectives\.mean.*finite"),
        (lambda d: d.update(entries=[]), "entries"),
        (lambda d: d.pop("created_at"), "created_at"),
        (lambda d: d["layouts"].update(objectives=["a", "b"]), r"layouts\.objectives.*6"),
        (lambda d: d["layouts"]["observation"]["low"].pop(), r"layouts\.observation.*length"),
        (lambda d: d["layouts"]["action"]["physical_high"].pop(), r"layouts\.action.*length"),
    ],
)
def test_field_errors_name_the_field(make_archive: ArchiveFactory, mutate: Any, field: str) -> None:
    arch = make_archive()
    edit_manifest(arch, mutate)
    with pytest.raises(ManifestError, match=field) as exc:
        read_manifest(arch)
    assert isinstance(exc.value, ArchiveError)
    assert str(arch / MANIFEST_NAME) in str(exc.value)


@pytest.mark.parametrize(
    ("weights", "reason"),
    [
        ([0.5, 0.5, 0.5, 0.0, 0.0, 0.0], "weights sum to 1.5, not 1"),
        ([-0.2, 0.4, 0.2, 0.2, 0.2, 0.2], "negative weight at index"),
        ([math.nan, 0.2, 0.2, 0.2, 0.2, 0.2], "non-finite"),
        ([0.0] * 6, "all weights are zero"),
        ([0.5, 0.5], "expected 6 weights, got 2"),
    ],
)
def test_invalid_entry_weights(make_archive: ArchiveFactory, weights: list[float], reason: str) -> None:
    arch = make_archive()
    edit_manifest(arch, lambda d: d["entries"][1].update(weights=weights))
    with pytest.raises(InvalidWeightsError, match=rf"entries\[1\]\(id='p001'\)\.weights: {reason}"):
        read_manifest(arch)


def test_weights_sum_tolerance(make_archive: ArchiveFactory) -> None:
    arch = make_archive()
    edit_manifest(arch, lambda d: d["entries"][0].update(weights=[1 / 6 + 1e-7] + [1 / 6] * 5))
    read_manifest(arch)  # within 1e-6


def test_missing_and_garbage_manifest(tmp_path: Path) -> None:
    with pytest.raises(MissingFileError, match="manifest not found"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        read_manifest(tmp_path)
    with pytest.raises(ManifestError, match="JSON object"):
        parse_manifest([1, 2])


def test_write_manifest_refuses_bad_weights(make_archive: ArchiveFactory, tmp_path: Path) -> None:
    m = read_manifest(make_archive())
    bad = m.model_copy(update={"entries": [m.entries[0].model_copy(update={"weights": [0.3] * 6})]})
    with pytest.raises(InvalidWeightsError):
        write_manifest(bad, tmp_path / "out")
    assert not (tmp_path / "out" / MANIFEST_NAME).exists()


def test_sha256_normalised_to_lower_case(make_archive: ArchiveFactory) -> None:
    arch = make_archive()
    raw = _raw(arch)
    edit_manifest(arch, lambda d: d["entries"][0].update(sha256=raw["entries"][0]["sha256"].upper()))
    assert read_manifest(arch).entries[0].sha256 == raw["entries"][0]["sha256"]


def test_entry_model_is_frozen(make_archive: ArchiveFactory) -> None:
    e: Entry = read_manifest(make_archive()).entries[0]
    with pytest.raises(ValueError, match="frozen"):
        e.id = "other"  # type: ignore[misc]  # on purpose: the model is frozen, the assignment must raise
