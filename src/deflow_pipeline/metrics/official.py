"""The AV2 2023 scene-flow challenge metrics, by av2's own functions (``av2.evaluation.scene_flow.eval``).

Per frame, :func:`frame_rows` selects the official evaluation points (non-ground, ``|x|, |y| <= 50 m`` in the
ego frame of t0) and calls av2's ``compute_metrics`` on full flows (rigid + residual); :func:`summarize`
then calls av2's ``results_to_dict``, which weights every subset by its point count over all frames. Nothing
here re-implements a metric: only the selection of points and the conversion from our residual flows.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from av2.evaluation.scene_flow.constants import FOREGROUND_BACKGROUND_BREAKDOWN, SCENE_FLOW_DYNAMIC_THRESHOLD
from av2.evaluation.scene_flow.eval import compute_metrics, results_to_dict
from numpy.typing import NDArray

from deflow_pipeline.geometry import SE3

EVAL_RANGE_M = 50.0  # av2.evaluation.scene_flow.utils.get_eval_point_mask
CLOSE_RANGE_M = 35.0  # av2's CLOSE_DISTANCE_THRESHOLD: "close" = inside the 70 m × 70 m box
HEADLINE = ("EPE 3-Way Average", "EPE/Foreground/Dynamic", "EPE/Foreground/Static", "EPE/Background/Static",
            "Dynamic IoU", "Accuracy Relax/Foreground/Dynamic", "Accuracy Strict/Foreground/Dynamic")  # fmt: skip
LOWER_IS_BETTER = {"EPE 3-Way Average": True, "Dynamic IoU": False}


def frame_rows(
    pc0_ego1_m: NDArray[np.floating],
    ego1_SE3_ego0: NDArray[np.float64],
    predicted_residual_m: NDArray[np.floating],
    target_residual_m: NDArray[np.floating],
    is_valid: NDArray[np.bool_],
    category: NDArray[np.integer],
) -> dict[str, list[Any]]:
    """av2's per-subset rows for one frame pair; all arrays are over the pair's (non-ground) pc0 points."""
    pc0 = np.asarray(pc0_ego1_m, dtype=np.float64)
    points_ego0 = SE3.from_matrix(ego1_SE3_ego0).inverse().transform_points(pc0)
    rigid = pc0 - points_ego0
    evaluated = np.all(np.abs(points_ego0[:, :2]) <= EVAL_RANGE_M, axis=1)
    predicted = np.asarray(predicted_residual_m, dtype=np.float64)[evaluated]
    target = np.asarray(target_residual_m, dtype=np.float64)[evaluated]
    return compute_metrics(
        pred_flow=rigid[evaluated] + predicted,
        pred_dynamic=np.linalg.norm(predicted, axis=1) >= SCENE_FLOW_DYNAMIC_THRESHOLD,
        gts=rigid[evaluated] + target,
        category_indices=np.asarray(category)[evaluated].astype(int),
        is_dynamic=np.linalg.norm(target, axis=1) >= SCENE_FLOW_DYNAMIC_THRESHOLD,
        is_close=np.all(np.abs(points_ego0[evaluated, :2]) <= CLOSE_RANGE_M, axis=1),
        is_valid=np.asarray(is_valid)[evaluated].astype(bool),
        metric_categories=FOREGROUND_BACKGROUND_BREAKDOWN,
    )


def summarize(rows: list[dict[str, list[Any]]]) -> dict[str, float]:
    """Whole-dataset metrics from the rows of every frame, as av2 reports them (NaN for empty subsets)."""
    frame = pd.concat([pd.DataFrame(r) for r in rows], ignore_index=True)
    return {key: float(value) for key, value in results_to_dict(frame).items()}
