"""The AV2 2023 scene-flow challenge metrics, by av2's own functions (``av2.evaluation.scene_flow.eval``).

:func:`frame_rows` selects a frame's official points (non-ground, ``|x|, |y| <= 50 m``, ego frame t0) and calls
av2's ``compute_metrics``; :func:`summarize` calls ``results_to_dict`` (point-weighted over frames). So that the
numbers equal av2's evaluator on its annotation files and our ``submission.zip``: the ground truth is av2's float32
full flow and ``is_dynamic`` (``deflow_pipeline.av2_rigid``), a prediction's full flow is av2's rigid flow plus the
residual (:func:`submission_rows`), both float16 as the files store them, and the official subset is every 5th
pair of av2's loader order over the whole split (``get_eval_subset``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from av2.evaluation.scene_flow.constants import FOREGROUND_BACKGROUND_BREAKDOWN
from av2.evaluation.scene_flow.eval import compute_metrics, results_to_dict
from numpy.typing import NDArray

from deflow_pipeline.av2_rigid import rigid_flow_float32
from deflow_pipeline.geometry import SweepRows
from deflow_pipeline.labelling.labels import DYNAMIC_THRESHOLD_M
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.settings.training import Subset

EVAL_RANGE_M = 50.0  # av2.evaluation.scene_flow.utils.compute_eval_point_mask
CLOSE_RANGE_M = 35.0  # av2's CLOSE_DISTANCE_THRESHOLD: "close" = inside the 70 m × 70 m box
OFFICIAL_SUBSET_STRIDE = 5  # av2.evaluation.scene_flow.utils.get_eval_subset: every 5th pair
#: The paper's table, in its order (av2's result names).
HEADLINE = (MetricName.EPE_3WAY, MetricName.EPE_FOREGROUND_DYNAMIC, MetricName.EPE_FOREGROUND_STATIC,
            MetricName.EPE_BACKGROUND_STATIC, MetricName.DYNAMIC_IOU, MetricName.ACCURACY_RELAX_FOREGROUND_DYNAMIC,
            MetricName.ACCURACY_STRICT_FOREGROUND_DYNAMIC)  # fmt: skip


@dataclass(frozen=True)
class EvaluationPoints:
    """Where a pair's pc0 points were at t0, av2's rigid flow of each, and which of them av2 evaluates."""

    points_ego0_m: NDArray[np.float64]  # (N0, 3) ego frame of t0: the sweep file's values
    rigid_flow_m: NDArray[np.float32]  # (N0, 3) av2's float32 ego1_SE3_ego0·p − p
    evaluated: NDArray[np.bool_]  # (N0,) |x|, |y| <= 50 m (pc0 holds non-ground points only)
    is_close: NDArray[np.bool_]  # (N0,) |x|, |y| <= 35 m


def evaluation_points(
    pc0_ego0_m: NDArray[np.floating], ego1_SE3_ego0_av2: NDArray[np.float32], pc0_rows: SweepRows,
) -> EvaluationPoints:
    """av2's range tests and rigid flow for a pair's pc0, from the sweep file's own coordinates (ego frame t0).

    ``pc0_rows``: pc0's rows in sweep file t0 (``FramePair.pc0_rows``): the rigid flow is computed over the
    sweep's rows as av2 computes it, so it rounds as av2's on any CPU (``deflow_pipeline.av2_rigid``).
    """
    points = np.asarray(pc0_ego0_m).astype(np.float64)
    xy = np.abs(points[:, :2])
    return EvaluationPoints(
        points_ego0_m=points,
        rigid_flow_m=rigid_flow_float32(ego1_SE3_ego0_av2, points, pc0_rows),
        evaluated=np.all(xy <= EVAL_RANGE_M, axis=1),
        is_close=np.all(xy <= CLOSE_RANGE_M, axis=1),
    )


def submitted_flow(rigid_flow_m: NDArray[np.float32], residual_m: NDArray[np.floating]) -> NDArray[np.float16]:
    """A prediction's full flow as the submission files hold it: av2's rigid flow + residual, in float32, as float16."""
    return (np.asarray(rigid_flow_m, np.float32) + np.asarray(residual_m, np.float32)).astype(np.float16)


@dataclass(frozen=True)
class SubmittedRows:
    """A pair's prediction as a submission file holds it: one row per evaluated point, in sweep-file order."""

    flow_m: NDArray[np.float16]  # (K, 3) full flow, ego frame t0, metres per pair
    is_dynamic: NDArray[np.bool_]  # (K,)


@dataclass(frozen=True)
class GroundTruthRows:
    """av2's ground truth of a pair as an annotation file holds it: one row per evaluated point."""

    flow_m: NDArray[np.float16]  # (K, 3) full flow
    category: NDArray[np.uint8]  # (K,) av2's scene-flow category index
    is_dynamic: NDArray[np.bool_]
    is_close: NDArray[np.bool_]
    is_valid: NDArray[np.bool_]


def submission_rows(points: EvaluationPoints, residual_m: NDArray[np.floating]) -> SubmittedRows:
    """What a submission file holds for a predicted residual over pc0 (N0, 3)."""
    residual = np.asarray(residual_m, dtype=np.float32)[points.evaluated]
    return SubmittedRows(submitted_flow(points.rigid_flow_m[points.evaluated], residual),
                         np.linalg.norm(residual, axis=1) >= DYNAMIC_THRESHOLD_M)


def submitted_residual(points: EvaluationPoints, rows: SubmittedRows) -> NDArray[np.float32]:
    """(N0, 3) the residual a submission predicts: its full flow minus av2's float32 rigid flow, the ego motion
    it was made with (so a background point submitted static is 0 to float16 rounding); 0 outside its rows."""
    residual = np.zeros(points.rigid_flow_m.shape, dtype=np.float32)
    residual[points.evaluated] = rows.flow_m.astype(np.float32) - points.rigid_flow_m[points.evaluated]
    return residual


def ground_truth_rows(points: EvaluationPoints, target_flow_m: NDArray[np.floating], target_is_dynamic: NDArray[np.bool_],
                      is_valid: NDArray[np.bool_], category: NDArray[np.integer]) -> GroundTruthRows:
    """av2's annotation rows of a pair from arrays over its pc0 (the pair's ``flow_av2``, ``flow_is_dynamic_av2``)."""
    use = points.evaluated
    return GroundTruthRows(
        flow_m=np.asarray(target_flow_m)[use].astype(np.float16),
        category=np.asarray(category)[use].astype(np.uint8),
        is_dynamic=np.asarray(target_is_dynamic)[use].astype(bool),
        is_close=points.is_close[use],
        is_valid=np.asarray(is_valid)[use].astype(bool),
    )


def frame_rows(prediction: SubmittedRows, truth: GroundTruthRows) -> dict[str, list[Any]]:
    """av2's per-subset rows for one frame pair (``compute_metrics``, as its ``evaluate_predictions`` calls it)."""
    return compute_metrics(
        pred_flow=prediction.flow_m.astype(np.float64),
        pred_dynamic=prediction.is_dynamic.astype(bool),
        gts=truth.flow_m.astype(np.float64),
        category_indices=truth.category.astype(np.uint8),
        is_dynamic=truth.is_dynamic,
        is_close=truth.is_close,
        is_valid=truth.is_valid,
        metric_categories=FOREGROUND_BACKGROUND_BREAKDOWN,
    )


def summarize(rows: Iterable[dict[str, list[Any]]] | pd.DataFrame) -> dict[str, float]:
    """Whole-dataset metrics from the rows of every frame, as av2 reports them (NaN for empty subsets)."""
    frame = rows if isinstance(rows, pd.DataFrame) else pd.concat([pd.DataFrame(r) for r in rows], ignore_index=True)
    return {key: float(value) for key, value in results_to_dict(frame).items()}


def evaluated_pairs(pairs_per_log: Mapping[str, Sequence[int]], subset: Subset) -> dict[str, set[int]]:
    """The one subset rule of validation and eval: per log, the t0 timestamps of the pairs scored (every pair, or
    :func:`official_subset`'s of the whole split)."""
    chosen = (official_subset(list(pairs_per_log.items())) if Subset(subset) is Subset.OFFICIAL
              else {(log_id, int(t0)) for log_id, timestamps in pairs_per_log.items() for t0 in timestamps})
    by_log: dict[str, set[int]] = {}
    for log_id, t0 in chosen:
        by_log.setdefault(log_id, set()).add(t0)
    return by_log


def official_subset(pairs_per_log: Sequence[tuple[str, Sequence[int]]]) -> set[tuple[str, int]]:
    """The (log_id, t0) of the officially evaluated pairs of a whole split (``pairs_per_log``: every log's t0s): av2
    orders logs by id and pairs by time, then takes every 5th pair of the whole sequence."""
    ordered = [(log_id, int(t0)) for log_id, timestamps in sorted(pairs_per_log) for t0 in sorted(timestamps)]
    return set(ordered[::OFFICIAL_SUBSET_STRIDE])
