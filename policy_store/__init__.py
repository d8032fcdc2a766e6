"""Policy store: validate, load and select from archives of Pareto-optimal ONNX policies.

An archive is a directory with `manifest.json` and the ONNX files it lists.
`PolicyStore` loads one beside the serving archive, validates all of it, and
swaps it in atomically; `select()` picks the entry for the current preference
weights. No torch, and no dependency on the rest of the repository.
"""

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
from policy_store.loader import load_archive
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
from policy_store.session import LoadedEntry
from policy_store.store import ArchiveRecord, PolicyStore, Selection

__all__ = [
    "DEFAULT_RULES",
    "OBJECTIVES",
    "SCHEMA_VERSION",
    "ActionLayoutSpec",
    "AppliedRule",
    "ArchiveError",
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
    "read_manifest",
    "sha256_file",
    "write_manifest",
]
