"""Small real archives (tiny MLPs, real ONNX Runtime sessions) and helpers to corrupt them."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import onnx
import pytest

from policy_store import Layouts, PolicyStore
from policy_store.manifest import MANIFEST_NAME
from policy_store.synthetic import build_archive, synthetic_layouts, write_mlp

HIDDEN = (16, 16)


@pytest.fixture()
def layouts() -> Layouts:
    return synthetic_layouts(n_obs=16, n_action=4)


ArchiveFactory = Callable[..., Path]


@pytest.fixture()
def make_archive(tmp_path: Path, layouts: Layouts) -> ArchiveFactory:
    """make_archive(name, n_entries=4, **build_archive kwargs) -> archive directory."""

    def make(name: str = "arch", n_entries: int = 4, **kw: Any) -> Path:
        kw.setdefault("layouts", layouts)
        kw.setdefault("hidden", HIDDEN)
        d = tmp_path / name
        build_archive(d, n_entries, **kw)
        return d

    return make


@pytest.fixture()
def store(layouts: Layouts, make_archive: ArchiveFactory) -> PolicyStore:
    """A store serving a good archive (ids g000..g003)."""
    s = PolicyStore(layouts)
    s.load(make_archive("good", id_prefix="g"))
    return s


def edit_manifest(archive: Path, mutate: Callable[[dict[str, Any]], object]) -> None:
    """Apply `mutate` to the raw manifest JSON (no validation, so anything can be broken)."""
    p = archive / MANIFEST_NAME
    data = json.loads(p.read_text())
    mutate(data)
    p.write_text(json.dumps(data, indent=2))


def replace_model(archive: Path, entry_index: int, model: onnx.ModelProto) -> str:
    """Overwrite an entry's ONNX file with `model` and fix the checksums, so only the graph is wrong."""
    data = json.loads((archive / MANIFEST_NAME).read_text())
    file = data["entries"][entry_index]["file"]
    digest = write_mlp(archive / file, model)

    def fix(d: dict[str, Any]) -> None:
        for e in d["entries"]:
            if e["file"] == file:
                e["sha256"] = digest

    edit_manifest(archive, fix)
    return file
