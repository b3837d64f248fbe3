"""The versions of the per-log HDF5 files, the codecs they may use, and av2's label constants. A reader refuses another
version (``logfile.LogFileFormat.open``); artifact ids hash the version, so a new format makes new artifacts.
"""

from __future__ import annotations

from typing import Literal

#: The preprocessed store (preprocess; pairs.py); docs/hdf5-schema.md says what each version changed.
PAIRS_SCHEMA_VERSION = 6
#: Predicted flow (infer; predictions.py).
PREDICTIONS_SCHEMA_VERSION = 1
#: SeFlow's pseudo-labels (pseudolabel; pseudolabels.py).
PSEUDOLABELS_SCHEMA_VERSION = 1

#: gzip and lzf come with h5py; the Blosc2 codecs (byte shuffle, then LZ4 or Zstd, one thread) need the
#: ``hdf5plugin`` package, to write and to read. bench/codecs.py measures them side by side.
Compression = Literal["gzip", "lzf", "none", "blosc2-lz4", "blosc2-zstd"]
#: The one default of every per-log file (pairs, predictions, pseudo-labels): Blosc2 LZ4 writes and reads a pair
#: several times faster than gzip, for somewhat more disk (bench/codecs.py prints the figures; docs/decisions.md).
DEFAULT_COMPRESSION: Compression = "blosc2-lz4"


#: Labels (labels.py): av2's cuboid enlargement (length and width only), ``av2.torch.structures.flow.BOUNDING_BOX_EXPANSION``.
BOUNDING_BOX_EXPANSION_M = 0.2
#: The 2024 challenge loader's ground rule (its GROUND_HEIGHT_THRESHOLD, nearest raster cell): preprocess stores
#: the points it keeps beyond av2's rule, the bucketed metric scores them (metrics/bucketed.py).
CHALLENGE_GROUND_THRESHOLD_M = 0.4


__all__ = ["BOUNDING_BOX_EXPANSION_M", "CHALLENGE_GROUND_THRESHOLD_M", "PAIRS_SCHEMA_VERSION", "PREDICTIONS_SCHEMA_VERSION", "PSEUDOLABELS_SCHEMA_VERSION", "Compression", "DEFAULT_COMPRESSION"]
