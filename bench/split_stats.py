"""What a labelled split is made of: points per sweep, and the shares of foreground and moving points.

The DeFlow loss exists to balance rare fast points against the mass of static ones, so a synthetic split
only tests what it should if these shares are near AV2's. Counts are over the points the 2023 metrics
score: non-ground pc0 points with a valid label inside the 35 m box around the ego (|x|, |y| <= 35 m, ego
frame t1). A point is dynamic when its residual flow is faster than 0.5 m/s, as av2's metrics decide.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from av2.evaluation.scene_flow.constants import CATEGORY_TO_INDEX

from deflow_pipeline.contracts.pairs import LABELS_ONLY, iter_pairs, read_index

CLOSE_BOX_M = 35.0
DYNAMIC_SPEED_MPS = 0.5
#: The top of DeFlow's default grid (z, ego frame of t1): a scored point above it is never predicted by such a model.
DEFLOW_GRID_TOP_M = 3.0
#: Upper edges (m/s) of the speed histogram of dynamic points; the last bin is open.
SPEED_BIN_EDGES_MPS = (0.5, 2.0, 5.0, 10.0, 20.0)
INDEX_TO_CATEGORY = {index: name for name, index in CATEGORY_TO_INDEX.items()}


@dataclass(frozen=True)
class SplitStats:
    """Shares over the scored points (see the module docstring) of every labelled pair of a split."""

    pairs: int
    raw_points_per_sweep: float  # mean over t0 sweeps, ground and all, before any cut
    nonground_share: float  # pc0 points / raw points of sweep t0 (ground removal by the map)
    scored_points_per_pair: float
    foreground_share: float  # annotated-object points / scored points
    dynamic_share: float  # points faster than 0.5 m/s / scored points
    above_grid_share: float  # points above z = 3 m (DeFlow's grid top) / scored points
    above_grid_static_share: float  # of those, the share that does not move
    category_share_of_foreground: dict[str, float]  # av2 category -> share of foreground scored points
    speed_share_of_dynamic: dict[str, float]  # "a-b m/s" -> share of dynamic scored points

    def as_row(self) -> dict[str, float | int]:
        """The scalar fields, for a table."""
        return {
            "pairs": self.pairs,
            "raw points / sweep": round(self.raw_points_per_sweep),
            "non-ground share": self.nonground_share,
            "scored points / pair": round(self.scored_points_per_pair),
            "foreground share": self.foreground_share,
            "dynamic share": self.dynamic_share,
            "share above z 3 m": self.above_grid_share,
            "static share of those": self.above_grid_static_share,
        }


def speed_bin_labels() -> list[str]:
    edges = SPEED_BIN_EDGES_MPS
    return [f"{low:g}-{high:g} m/s" for low, high in zip(edges[:-1], edges[1:])] + [f">{edges[-1]:g} m/s"]


def split_stats(artifact_path: Path) -> SplitStats:
    """Stats of every labelled pair of a preprocess artifact (its ``index.parquet`` names the files)."""
    index = read_index(artifact_path)
    raw = nonground = scored = foreground = dynamic = pairs = above = above_static = 0
    categories: Counter[str] = Counter()
    speeds = np.zeros(len(SPEED_BIN_EDGES_MPS), dtype=np.int64)
    for relative in sorted(set(index["file"])):
        for pair in iter_pairs(artifact_path / relative, parts=LABELS_ONLY):
            if pair.labels is None:
                continue
            labels = pair.labels
            pairs += 1
            raw += pair.sweep0.num_points_raw
            nonground += len(pair.pc0_ego1_m)
            xy = pair.pc0_ego1_m[:, :2]
            use = labels.is_valid & np.all(np.abs(xy) <= CLOSE_BOX_M, axis=1)
            dt_s = (pair.sweep1.timestamp_ns - pair.sweep0.timestamp_ns) / 1e9
            speed_mps = np.linalg.norm(labels.flow_residual_m[use], axis=1) / dt_s
            category = labels.category[use]
            moving = speed_mps > DYNAMIC_SPEED_MPS
            scored += int(use.sum())
            high = pair.pc0_ego1_m[use][:, 2] > DEFLOW_GRID_TOP_M
            above += int(high.sum())
            above_static += int((high & ~moving).sum())
            foreground += int((category > 0).sum())
            dynamic += int(moving.sum())
            names, counts = np.unique(category[category > 0], return_counts=True)
            categories.update({INDEX_TO_CATEGORY[int(name)]: int(count) for name, count in zip(names, counts)})
            bins = np.searchsorted(np.asarray(SPEED_BIN_EDGES_MPS), speed_mps[moving], side="right") - 1
            speeds += np.bincount(bins, minlength=len(SPEED_BIN_EDGES_MPS))
    if pairs == 0:
        raise ValueError(f"{artifact_path}: no labelled pair to count")
    return SplitStats(
        pairs=pairs,
        raw_points_per_sweep=raw / pairs,
        nonground_share=nonground / raw,
        scored_points_per_pair=scored / pairs,
        foreground_share=foreground / max(scored, 1),
        dynamic_share=dynamic / max(scored, 1),
        above_grid_share=above / max(scored, 1),
        above_grid_static_share=above_static / max(above, 1),
        category_share_of_foreground={name: count / max(foreground, 1) for name, count in categories.most_common()},
        speed_share_of_dynamic=dict(zip(speed_bin_labels(), (speeds / max(dynamic, 1)).tolist())),
    )
