"""The data contract of the toolkit: shard schemas, shard writing, manifests, validation, datasets.

Only numpy, pyarrow and the standard library are used here, so any consumer (the generator, the
trainer, a notebook, pandas / polars / duckdb users) can depend on it.

- :mod:`.schemas` -- Arrow schema of every shard kind (``SWEEPS``).
- :mod:`.shards` -- :class:`ShardWriter`: atomic, deterministic Parquet shards.
- :mod:`.manifest` -- :class:`Manifest` (``manifest.json``) and :func:`recover_shards`.
- :mod:`.validate` -- :func:`validate_dataset` -> :class:`ValidationReport`.
- :mod:`.opener` -- :func:`open_dataset`: a consumer's checked reads of a data set (:class:`DatasetError`).
- :mod:`.datasets` -- :class:`DatasetDefinition` TOML files and :func:`assign_split`.
- :mod:`.storage` -- :func:`open_storage`: a local folder or an ``s3://`` prefix, one interface.
- :mod:`.executor` -- :func:`open_executor`: a job's tasks on this machine or on a Ray cluster.
- :mod:`.lock` -- :func:`hold_folder_lock`: one writer per output folder (:class:`FolderLockedError`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .lazy import resolve_lazy

# The names are re-exported lazily (PEP 562): ``import data_manifests.exit_codes`` (every command
# line does, for its exit codes) or ``data_manifests.config_defaults`` loads only the standard
# library, and pyarrow / numpy are imported with the first name that needs them.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "atomic": ("atomic_write_bytes", "atomic_write_text", "fsync_dir"),
    "datasets": (
        "DatasetDefinition", "DatasetDefinitionError", "assign_split", "list_dataset_definitions",
        "load_dataset_definition", "split_unit_value",
    ),
    "manifest": (
        "MANIFEST_NAME", "MANIFEST_VERSION", "STATUS_COMPLETE", "STATUS_IN_PROGRESS", "Manifest", "ManifestError",
        "canonical_json", "check_json_schema", "config_hash", "manifest_schema", "next_shard_index", "recover_shards",
    ),
    "schemas": (
        "LATENT_KINDS", "SDF_SAMPLES", "SDF_SCHEMA", "latent_schema", "latents_kind", "KIND_KEY", "REQUIRED_SWEEP_COLUMNS",
        "SWEEP_SCHEMA", "SWEEPS", "VERSION_KEY", "ShardKind", "schema_metadata", "shard_kind",
    ),
    "shards": (
        "DEFAULT_MAX_BYTES", "DEFAULT_MAX_ROWS", "DEFAULT_ROW_GROUP_SIZE", "ShardInfo", "ShardWriter", "conform_table",
        "sha256_file", "shard_name",
    ),
    "opener": ("Dataset", "DatasetError", "open_dataset"),
    "validate": ("CHECKS", "ERROR", "WARNING", "Issue", "ValidationReport", "validate_dataset"),
    "storage": ("Storage", "StorageError", "is_url", "open_storage", "write_bytes_atomic", "write_json_atomic"),
    "executor": ("EXECUTORS", "ExecutorConfig", "ExecutorError", "TaskFailure", "check_executor", "open_executor"),
    "lock": ("LOCK_NAME", "FolderLock", "FolderLockedError", "LockHolder", "hold_folder_lock", "read_lock"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

# The modules re-exported in part name their names here; a module re-exported whole adds its own __all__.
_OWN_ALL = [
    # atomic writes
    "atomic_write_bytes",
    "atomic_write_text",
    "fsync_dir",
    "write_bytes_atomic",
    "write_json_atomic",
    # opening data sets as a consumer
    "Dataset",
    "DatasetError",
    "open_dataset",
    # storage
    "Storage",
    "StorageError",
    "is_url",
    "open_storage",
    # executors
    "EXECUTORS",
    "ExecutorConfig",
    "ExecutorError",
    "TaskFailure",
    "check_executor",
    "open_executor",
]
_WHOLE = ("schemas", "shards", "manifest", "validate", "datasets", "lock")  # lock: one writer per folder


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals(), _OWN_ALL, _WHOLE)


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from . import datasets, lock, manifest, schemas, shards, validate
    from .atomic import atomic_write_bytes, atomic_write_text, fsync_dir
    from .datasets import (
        DatasetDefinition, DatasetDefinitionError, assign_split, list_dataset_definitions,
        load_dataset_definition, split_unit_value,
    )
    from .executor import EXECUTORS, ExecutorConfig, ExecutorError, TaskFailure, check_executor, open_executor
    from .lock import LOCK_NAME, FolderLock, FolderLockedError, LockHolder, hold_folder_lock, read_lock
    from .manifest import (
        MANIFEST_NAME, MANIFEST_VERSION, STATUS_COMPLETE, STATUS_IN_PROGRESS, Manifest, ManifestError,
        canonical_json, check_json_schema, config_hash, manifest_schema, next_shard_index, recover_shards,
    )
    from .opener import Dataset, DatasetError, open_dataset
    from .schemas import (
        LATENT_KINDS, SDF_SAMPLES, SDF_SCHEMA, latent_schema, latents_kind, KIND_KEY, REQUIRED_SWEEP_COLUMNS,
        SWEEP_SCHEMA, SWEEPS, VERSION_KEY, ShardKind, schema_metadata, shard_kind,
    )
    from .shards import (
        DEFAULT_MAX_BYTES, DEFAULT_MAX_ROWS, DEFAULT_ROW_GROUP_SIZE, ShardInfo, ShardWriter, conform_table,
        sha256_file, shard_name,
    )
    from .storage import Storage, StorageError, is_url, open_storage, write_bytes_atomic, write_json_atomic
    from .validate import CHECKS, ERROR, WARNING, Issue, ValidationReport, validate_dataset
