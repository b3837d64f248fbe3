"""The AV2 2023 scene-flow challenge metrics, by av2's own functions (``av2.evaluation.scene_flow.eval``).

Per frame, :func:`frame_rows` selects the official evaluation points (non-ground, ``|x|, |y| <= 50 m`` in the
ego frame of t0) and calls av2's ``compute_metrics`` on full flows (rigid + residual); :func:`summarize`
then calls av2's ``results_to_dict``, which weights every subset by its point count over all frames. Nothing
here re-implements a metric: only the selection of points and the conversion from our residual flows.

Two details make the numbers equal those of av2's evaluator on submission files:

- the official annotation and prediction files store flows as float16, so both flows are rounded to float16
  before the metric (this moves EPE by about 1e-4 m);
- the official subset of a split is every 5th pair of av2's ``SceneFlowDataloader`` order (logs sorted by id,
  then time), counted over the whole split, not per log (``av2.evaluation.scene_flow.utils.get_eval_subset``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from av2.evaluation.scene_flow.constants import FOREGROUND_BACKGROUND_BREAKDOWN
from av2.evaluation.scene_flow.eval import compute_metrics, results_to_dict
from numpy.typing import NDArray

from deflow_pipeline.geometry import SE3
from deflow_pipeline.labels import DYNAMIC_THRESHOLD_M

EVAL_RANGE_M = 50.0  # av2.evaluation.scene_flow.utils.compute_eval_point_mask
CLOSE_RANGE_M = 35.0  # av2's CLOSE_DISTANCE_THRESHOLD: "close" = inside the 70 m × 70 m box
OFFICIAL_SUBSET_STRIDE = 5  # av2.evaluation.scene_flow.utils.get_eval_subset: every 5th pair
#: The paper's table, in its order (av2's result names).
HEADLINE = ("EPE 3-Way Average", "EPE/Foreground/Dynamic", "EPE/Foreground/Static", "EPE/Background/Static",
            "Dynamic IoU", "Accuracy Relax/Foreground/Dynamic", "Accuracy Strict/Foreground/Dynamic")  # fmt: skip
LOWER_IS_BETTER = {"EPE 3-Way Average": True, "Dynamic IoU": False}


@dataclass(frozen=True)
class EvaluationPoints:
    """Where a pair's pc0 points were at t0, and which of them the official evaluation uses."""

    points_ego0_m: NDArray[np.float64]  # (N0, 3) ego frame of t0
    rigid_flow_m: NDArray[np.float64]  # (N0, 3) ego1_SE3_ego0·p − p
    evaluated: NDArray[np.bool_]  # (N0,) |x|, |y| <= 50 m (pc0 holds non-ground points only)
    is_close: NDArray[np.bool_]  # (N0,) |x|, |y| <= 35 m


def evaluation_points(pc0_ego1_m: NDArray[np.floating], ego1_SE3_ego0: NDArray[np.float64]) -> EvaluationPoints:
    """Recover t0 coordinates from a pair's pc0 (stored in the ego frame of t1) and apply av2's range tests.

    av2 tests the sweep file's float16 coordinates. Undoing the ego motion in float64 lands within ~1e-5 m of
    them, far less than half a float16 step near the 35 m and 50 m limits (1/64 m), so rounding to float16
    gives back exactly the file's values there and the masks equal av2's, point for point.
    """
    pc0 = np.asarray(pc0_ego1_m, dtype=np.float64)
    points_ego0 = SE3.from_matrix(ego1_SE3_ego0).inverse().transform_points(pc0)
    file_xy = points_ego0[:, :2].astype(np.float16).astype(np.float64)
    return EvaluationPoints(
        points_ego0_m=points_ego0,
        rigid_flow_m=pc0 - points_ego0,
        evaluated=np.all(np.abs(file_xy) <= EVAL_RANGE_M, axis=1),
        is_close=np.all(np.abs(file_xy) <= CLOSE_RANGE_M, axis=1),
    )


def as_submitted(flow_m: NDArray[np.floating]) -> NDArray[np.float64]:
    """A flow as the official files hold it: float16 (then float64 for the metric maths)."""
    return np.asarray(flow_m).astype(np.float16).astype(np.float64)


def frame_rows(
    pc0_ego1_m: NDArray[np.floating],
    ego1_SE3_ego0: NDArray[np.float64],
    predicted_residual_m: NDArray[np.floating],
    target_residual_m: NDArray[np.floating],
    is_valid: NDArray[np.bool_],
    category: NDArray[np.integer],
    points: EvaluationPoints | None = None,
) -> dict[str, list[Any]]:
    """av2's per-subset rows for one frame pair; all arrays are over the pair's (non-ground) pc0 points."""
    points = points or evaluation_points(pc0_ego1_m, ego1_SE3_ego0)
    use = points.evaluated
    predicted = np.asarray(predicted_residual_m, dtype=np.float64)[use]
    target = np.asarray(target_residual_m, dtype=np.float64)[use]
    rigid = points.rigid_flow_m[use]
    return compute_metrics(
        pred_flow=as_submitted(rigid + predicted),
        pred_dynamic=np.linalg.norm(predicted, axis=1) >= DYNAMIC_THRESHOLD_M,
        gts=as_submitted(rigid + target),
        category_indices=np.asarray(category)[use].astype(int),
        is_dynamic=np.linalg.norm(target, axis=1) >= DYNAMIC_THRESHOLD_M,
        is_close=points.is_close[use],
        is_valid=np.asarray(is_valid)[use].astype(bool),
        metric_categories=FOREGROUND_BACKGROUND_BREAKDOWN,
    )


def summarize(rows: Iterable[dict[str, list[Any]]] | pd.DataFrame) -> dict[str, float]:
    """Whole-dataset metrics from the rows of every frame, as av2 reports them (NaN for empty subsets)."""
    frame = rows if isinstance(rows, pd.DataFrame) else pd.concat([pd.DataFrame(r) for r in rows], ignore_index=True)
    return {key: float(value) for key, value in results_to_dict(frame).items()}


def official_subset(pairs_per_log: Sequence[tuple[str, Sequence[int]]]) -> set[tuple[str, int]]:
    """The (log_id, timestamp_ns of t0) of the officially evaluated pairs of a whole split.

    ``pairs_per_log`` lists every log of the split with the t0 timestamps of its pairs; av2 orders logs by id
    and pairs by time, then takes every 5th pair of the whole sequence.
    """
    ordered = [(log_id, int(t0)) for log_id, timestamps in sorted(pairs_per_log) for t0 in sorted(timestamps)]
    return set(ordered[::OFFICIAL_SUBSET_STRIDE])
