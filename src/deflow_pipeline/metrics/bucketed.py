"""The 2024 AV2 scene-flow challenge metric: bucketed normalized EPE (the ``bucketed-scene-flow-eval`` package).

**Points** are those the challenge's loader keeps (:func:`challenge_points`): its ground rule (``|z − h| <= 0.4 m``
or below, ``h`` from the *nearest* raster cell), ``|x|, |y| < 48 m``, ``|z| < 2.5 m`` and ``||xy||∞ < 35 m`` in the
**ego frame of t1**, and a valid label: not av2's 2023 point set. **Flows** are residual; a submission's full flow
has av2's float32 rigid part removed (:func:`deflow_pipeline.metrics.official.submitted_residual`), so a background
point predicted static scores 0.

Points are grouped by meta-class and by residual label speed (m per 0.1 s) into buckets 0, 0.04, …, 2.0, ∞. Per
meta-class the static error is the mean EPE of [0, 0.04); the dynamic error the mean over the other non-empty
buckets of mean EPE / mean speed; all point-weighted over frames. The headline is the mean dynamic normalized EPE
over meta-classes with dynamic points (a zero-residual prediction scores 1.0). Classes outside the meta-classes
are not evaluated, as in the package; tests hold these numbers to the package's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from deflow_pipeline.contracts.pairs import Challenge2024Points
from deflow_pipeline.settings.metric_names import META_CLASS_CATEGORIES

DISTANCE_LIMIT_M = 35.0  # strict: ||xy||∞ < 35 m, ego frame of t1
#: The challenge loader's range (its DEFAULT_POINT_CLOUD_RANGE, strict bounds, ego frame of t1); its ground rule
#: is settings.formats.CHALLENGE_GROUND_THRESHOLD_M (preprocess applies it).
CHALLENGE_RANGE_XYZ_M = (48.0, 48.0, 2.5)
#: Bucket edges in metres per pair (0.1 s): 51 edges from 0 to 2.0 (20 m/s), then one bucket above.
SPEED_EDGES_M = np.concatenate([np.linspace(0.0, 2.0, 51), [np.inf]])
NUM_BUCKETS = len(SPEED_EDGES_M) - 1
#: Meta-class → av2 scene-flow category indices (0 = background); the names in settings.metric_names.
META_CLASSES: dict[str, tuple[int, ...]] = META_CLASS_CATEGORIES
STATS_COLUMNS = ("meta_class", "bucket", "count", "epe_sum", "speed_sum")


@dataclass(frozen=True)
class ChallengePoints:
    """The points of one pair that the 2024 challenge scores: selected pc0 points first, then extra points."""

    points_ego1_m: NDArray[np.float64]  # (K, 3) ego frame of t1
    from_pc0: NDArray[np.bool_]  # (N0,) which pc0 points
    num_extra: int  # extra points (removed by av2's ground rule, so never predicted: residual 0) at the end
    target_residual_m: NDArray[np.float32]  # (K, 3)
    category: NDArray[np.uint8]  # (K,)

    def predicted(self, pc0_residual_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """(K, 3) a prediction over pc0's points, as scored here."""
        chosen = np.asarray(pc0_residual_m, dtype=np.float64)[self.from_pc0]
        return np.concatenate([chosen, np.zeros((self.num_extra, 3))])


def challenge_points(pc0_ego0_m: NDArray[np.floating], flow_residual_m: NDArray[np.float32], flow_is_valid: NDArray[np.bool_],
                     flow_category: NDArray[np.uint8], challenge: Challenge2024Points,
                     ego1_SE3_ego0: NDArray[np.float64]) -> ChallengePoints:
    """The challenge loader's point set of a pair (see the module docstring), from what preprocess stored."""
    rotation, translation = np.asarray(ego1_SE3_ego0)[:3, :3], np.asarray(ego1_SE3_ego0)[:3, 3]
    limit = np.array(CHALLENGE_RANGE_XYZ_M)

    def kept(points_ego0: NDArray[np.floating], valid: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        points_ego1 = np.asarray(points_ego0, dtype=np.float64) @ rotation.T + translation
        return points_ego1, np.all(np.abs(points_ego1) < limit, axis=1) & valid

    pc0_ego1, from_pc0 = kept(pc0_ego0_m, flow_is_valid & ~challenge.pc0_is_ground)
    extra_ego1, from_extra = kept(challenge.extra_ego0_m, challenge.extra_flow_is_valid)
    return ChallengePoints(
        points_ego1_m=np.concatenate([pc0_ego1[from_pc0], extra_ego1[from_extra]]),
        from_pc0=from_pc0,
        num_extra=int(from_extra.sum()),
        target_residual_m=np.concatenate([flow_residual_m[from_pc0], challenge.extra_flow_residual_m[from_extra]]),
        category=np.concatenate([flow_category[from_pc0], challenge.extra_flow_category[from_extra]]),
    )


def bucket_stats(
    points_m: NDArray[np.floating],
    predicted_residual_m: NDArray[np.floating],
    target_residual_m: NDArray[np.floating],
    category: NDArray[np.integer],
) -> pd.DataFrame:
    """Sums per (meta-class, speed bucket) for one frame's scored points (N, 3) / (N,), ``points_m`` in the frame
    whose 35 m box counts (the challenge's: ego frame t1, :attr:`ChallengePoints.points_ego1_m`).

    Sums (not means) so that frames, logs and shards combine by addition.
    """
    near = np.max(np.abs(np.asarray(points_m)[:, :2]), axis=1) < DISTANCE_LIMIT_M
    target = np.asarray(target_residual_m, dtype=np.float64)[near]
    error = np.linalg.norm(np.asarray(predicted_residual_m, dtype=np.float64)[near] - target, axis=1)
    speed = np.linalg.norm(target, axis=1)
    # Bucket k holds edges[k] <= speed < edges[k+1], as the package's half-open intervals.
    bucket = np.searchsorted(SPEED_EDGES_M, speed, side="right") - 1
    classes = np.asarray(category)[near]
    rows = []
    for meta, indices in META_CLASSES.items():
        in_class = np.isin(classes, indices)
        if not in_class.any():
            continue
        counts = np.bincount(bucket[in_class], minlength=NUM_BUCKETS)
        epe_sums = np.bincount(bucket[in_class], weights=error[in_class], minlength=NUM_BUCKETS)
        speed_sums = np.bincount(bucket[in_class], weights=speed[in_class], minlength=NUM_BUCKETS)
        rows += [(meta, k, int(counts[k]), float(epe_sums[k]), float(speed_sums[k])) for k in np.flatnonzero(counts)]
    return pd.DataFrame(rows, columns=list(STATS_COLUMNS))


@dataclass(frozen=True)
class ClassBuckets:
    """One meta-class of the bucketed metric (NaN: no points of that kind)."""

    static_epe: float  # metres
    dynamic_normalized_epe: float  # mean over the dynamic speed buckets of mean EPE / mean speed
    static_points: int
    dynamic_points: int

    def to_json(self) -> dict[str, Any]:
        return {"static_epe": self.static_epe, "dynamic_normalized_epe": self.dynamic_normalized_epe,
                "static_points": self.static_points, "dynamic_points": self.dynamic_points}


@dataclass(frozen=True)
class BucketedSummary:
    """The 2024 metric of one run: per meta-class, and the means over meta-classes."""

    mean_dynamic_normalized_epe: float
    mean_static_epe: float
    classes: dict[str, ClassBuckets]

    def to_json(self) -> dict[str, Any]:
        return {"mean_dynamic_normalized_epe": self.mean_dynamic_normalized_epe, "mean_static_epe": self.mean_static_epe,
                "classes": {meta: values.to_json() for meta, values in self.classes.items()}}

    @classmethod
    def from_json(cls, value: Any) -> BucketedSummary:
        def number(x: Any) -> float:  # null in the file: undefined (no points of that kind)
            return math.nan if x is None else float(x)

        return cls(number(value["mean_dynamic_normalized_epe"]), number(value["mean_static_epe"]),
                   {str(meta): ClassBuckets(number(c["static_epe"]), number(c["dynamic_normalized_epe"]), int(c["static_points"]),
                                            int(c["dynamic_points"])) for meta, c in value["classes"].items()})


def summarize_buckets(stats: pd.DataFrame) -> BucketedSummary:
    """Per meta-class static EPE and dynamic normalized EPE, and their means over meta-classes (NaN: no points)."""
    totals = stats.groupby(["meta_class", "bucket"])[["count", "epe_sum", "speed_sum"]].sum() if len(stats) else None
    per_class: dict[str, ClassBuckets] = {}
    for meta in META_CLASSES:
        static, dynamic_ratios, static_count, dynamic_count = math.nan, [], 0, 0
        if totals is not None and meta in totals.index.get_level_values(0):
            for bucket, row in totals.loc[meta].iterrows():
                if bucket == 0:
                    static, static_count = row["epe_sum"] / row["count"], int(row["count"])
                else:
                    # mean EPE / mean speed of the bucket = epe_sum / speed_sum
                    dynamic_ratios.append(row["epe_sum"] / row["speed_sum"])
                    dynamic_count += int(row["count"])
        per_class[meta] = ClassBuckets(
            static_epe=float(static),
            dynamic_normalized_epe=float(np.mean(dynamic_ratios)) if dynamic_ratios else math.nan,
            static_points=static_count,
            dynamic_points=dynamic_count,
        )
    return BucketedSummary(
        mean_dynamic_normalized_epe=_nanmean([c.dynamic_normalized_epe for c in per_class.values()]),
        mean_static_epe=_nanmean([c.static_epe for c in per_class.values()]),
        classes=per_class,
    )


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan
