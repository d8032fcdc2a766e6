"""Policy store: validate, load and select from archives of Pareto-optimal ONNX policies.

An archive is a directory with `manifest.json` and the ONNX files it lists.
`PolicyStore` loads one beside the serving archive, validates all of it, and
swaps it in atomically; `select()` picks the entry for the current preference
weights. No torch, and no dependency on the rest of the repository.

ONNX Runtime is imported only by what builds sessions (`load_archive`,
`LoadedEntry`, a `PolicyStore` with sessions): importing the package, reading an
archive without sessions (`read_archive`, `ManifestStore`) and selecting from it
do not import it.
"""

from typing import TYPE_CHECKING, Any

from policy_store.archive import LoadedArchive
from policy_store.context import (
    DEFAULT_RULES,
    OBJECTIVES,
    AppliedRule,
    ContextAdapter,
    ContextRules,
    ProductionContext,
    context_weights,
    explain,
)
from policy_store.errors import (
    ArchiveError,
    ChecksumMismatchError,
    ConfigMismatchError,
    GraphLoadError,
    GraphShapeError,
    InvalidWeightsError,
    LayoutMismatchError,
    ManifestError,
    MissingFileError,
    NoActiveArchiveError,
    NonFiniteOutputError,
    NothingToRollBackError,
    OutputOutOfBoundsError,
    UnknownEntryError,
    UnsupportedSchemaError,
)
from policy_store.index import ArchiveEntry, ArchiveIndex, read_archive
from policy_store.manifest import (
    SCHEMA_VERSION,
    ActionLayoutSpec,
    Entry,
    Layouts,
    LayoutSpec,
    Manifest,
    ObjectiveEstimate,
    read_manifest,
    sha256_file,
    write_manifest,
)
from policy_store.policy import Policy
from policy_store.selection import Mode, Selector
from policy_store.store import ArchiveRecord, ManifestStore, PolicyStore, Selection

if TYPE_CHECKING:
    from policy_store.loader import load_archive
    from policy_store.session import LoadedEntry

#: Names whose modules import ONNX Runtime: imported on first use (PEP 562).
_LAZY = {"load_archive": "policy_store.loader", "LoadedEntry": "policy_store.session"}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'policy_store' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


__all__ = [
    "DEFAULT_RULES",
    "OBJECTIVES",
    "SCHEMA_VERSION",
    "ActionLayoutSpec",
    "AppliedRule",
    "ArchiveEntry",
    "ArchiveError",
    "ArchiveIndex",
    "ArchiveRecord",
    "ChecksumMismatchError",
    "ConfigMismatchError",
    "ContextAdapter",
    "ContextRules",
    "Entry",
    "GraphLoadError",
    "GraphShapeError",
    "InvalidWeightsError",
    "LayoutMismatchError",
    "LayoutSpec",
    "Layouts",
    "LoadedArchive",
    "LoadedEntry",
    "Manifest",
    "ManifestError",
    "ManifestStore",
    "MissingFileError",
    "Mode",
    "NoActiveArchiveError",
    "NonFiniteOutputError",
    "NothingToRollBackError",
    "ObjectiveEstimate",
    "OutputOutOfBoundsError",
    "Policy",
    "PolicyStore",
    "ProductionContext",
    "Selection",
    "Selector",
    "UnknownEntryError",
    "UnsupportedSchemaError",
    "context_weights",
    "explain",
    "load_archive",
    "read_archive",
    "read_manifest",
    "sha256_file",
    "write_manifest",
]
