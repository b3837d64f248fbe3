"""The HDF5 contract of the pseudolabel stage (docs/hdf5-schema.md, "Pseudo-labels"): a file per log, a group per pair
named by t0's timestamp_ns, holding DUFOMap's dynamic label and the HDBSCAN cluster of the pair's pc0 and pc1 points
(the pairs file's order). Bump :data:`PSEUDOLABELS_SCHEMA_VERSION` with any change: it is part of every pseudolabel id.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.logfile import LogFileFormat
from deflow_pipeline.errors import InputError
from deflow_pipeline.settings.formats import PSEUDOLABELS_SCHEMA_VERSION

PSEUDOLABELS_FILE = LogFileFormat("pseudo-labels", "pseudo-labels", PSEUDOLABELS_SCHEMA_VERSION)

_DATASETS = ("pc0_dynamic", "pc0_cluster", "pc1_dynamic", "pc1_cluster")


@dataclass(frozen=True)
class PairPseudoLabels:
    """One pair's pseudo-labels: 1 = DUFOMap dynamic; cluster 0 = static (or noise), k >= 1 a dynamic cluster."""

    timestamp_ns_0: int
    pc0_dynamic: NDArray[np.uint8]  # (N0,)
    pc0_cluster: NDArray[np.int16]  # (N0,)
    pc1_dynamic: NDArray[np.uint8]  # (N1,)
    pc1_cluster: NDArray[np.int16]  # (N1,)

    @property
    def group_name(self) -> str:
        return str(self.timestamp_ns_0)


def write_log_pseudolabels(path: Path, file_attrs: dict[str, Any], pairs: Iterable[PairPseudoLabels]) -> int:
    """Write a log's pseudo-labels to a new file; return how many pairs."""
    count = 0
    with PSEUDOLABELS_FILE.create(path, file_attrs) as writer:
        for pair in pairs:
            writer.add(pair.group_name, {name: getattr(pair, name) for name in _DATASETS})
            count += 1
    return count


def open_pseudolabels_file(path: Path) -> h5py.File:
    return PSEUDOLABELS_FILE.open(path)


def read_pair_pseudolabels(path: Path, group_name: str, handle: h5py.File, num_points_0: int, num_points_1: int) -> PairPseudoLabels:
    """One pair's pseudo-labels; a missing pair or other point counts are errors that name the file."""
    with PSEUDOLABELS_FILE.group(path, handle, group_name) as group:
        labels = PairPseudoLabels(int(group_name), *(group[name][()] for name in _DATASETS))
    if len(labels.pc0_cluster) != num_points_0 or len(labels.pc1_cluster) != num_points_1:
        raise InputError(path, f"pseudo-labels of pair {group_name} cover {len(labels.pc0_cluster)} + {len(labels.pc1_cluster)} "
                               f"points, the pair {num_points_0} + {num_points_1}: made from other data")
    return labels


__all__ = ["PSEUDOLABELS_SCHEMA_VERSION", "PairPseudoLabels", "open_pseudolabels_file", "read_pair_pseudolabels",
           "write_log_pseudolabels"]
