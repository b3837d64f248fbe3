"""The versions of the per-log HDF5 files the stages write, the codecs they may be compressed with, and the
av2 constant the labels are built with.

A reader refuses a file of another version (``logfile.LogFileFormat.open``); a stage config records the version in
its artifact id, so that a change of format makes new artifacts instead of reusing old ones.
"""

from __future__ import annotations

from typing import Literal

#: The frame pairs (preprocess; pairs.py). 1: the first format.
#: 2: av2's float32 convention beside ours (ego_motion_av2, flow_av2, flow_is_dynamic_av2: what av2's annotation
#: files hold), for an evaluation equal to av2's on its own files; pc0 stored as the sweep file's float16 values
#: (ego frame t0, ``pc0_ego0``) and moved by ``ego_motion`` when read.
#: 3: the 2024 challenge's point set (group ``challenge2024``: its ground rule on pc0, and the labelled points
#: it evaluates that av2's ground rule removes), for the bucketed metric as the challenge computes it.
#: 4: pc0 is non-ground by av2's ground test in av2's own float32 arithmetic (it was float64: one point of the
#: excerpt's 99,229 moved across the 0.3 m threshold), and the av2-convention arrays (flow_av2,
#: flow_is_dynamic_av2, the rigid flow under them) are computed over the whole sweep by av2's and kornia's own
#: functions, so that they equal av2's on any CPU (deflow_pipeline.av2_rigid).
#: 5: one group per sweep, each stored once (its points, rows and pose ``city_SE3_ego``; towards its successor the
#: ego motions and labels, and a per-point instance id), read as pairs and as N-frame windows.
#: 6: each sweep whole (every row of its sweep file, with av2's ground mask and the lidar's id and time offset per
#: point), its labels over every row, and the lidar's mounting: no later stage reads the raw logs.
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
