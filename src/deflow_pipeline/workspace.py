"""Where a command works: the artifact store and the declared datasets, the data manifest parsed once per command."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

from deflow_pipeline.datasets import Dataset, load_datasets, require_dataset, resolve_manifest_path
from deflow_pipeline.store import Store


@dataclass(frozen=True)
class Workspace:
    """The store (``<root>/<stage>/<id>/``) and the data manifest of a command (default ``$DEFLOW_DATA_MANIFEST``, else
    ./data_manifest.yaml); ``allow_incomplete``: inputs incomplete or failed may be read."""

    store: Store = field(default_factory=Store)
    data_manifest: Path = field(default_factory=lambda: resolve_manifest_path(None))
    #: Let stages read inputs that are not complete (``--allow-incomplete``); reports then say so.
    allow_incomplete: bool = False

    @classmethod
    def at(cls, store: Store | Path | str | None = None, data_manifest: Path | str | None = None,
           allow_incomplete: bool = False) -> Workspace:
        """A workspace from a store (or its root) and a data-manifest path, each defaulted as documented."""
        return cls(store if isinstance(store, Store) else Store(store), resolve_manifest_path(data_manifest).absolute(),
                   allow_incomplete)

    @functools.cached_property
    def datasets(self) -> dict[str, Dataset]:
        """Every declared dataset (synthetic roots resolved in this store), parsed on first use."""
        return load_datasets(self.data_manifest, self.store)

    def dataset(self, name: str, must_exist: bool = True) -> Dataset:
        """One declared dataset (whose data exists, unless ``must_exist`` is False), or a one-line error."""
        return require_dataset(self.datasets, name, self.data_manifest, must_exist)


__all__ = ["Workspace"]
