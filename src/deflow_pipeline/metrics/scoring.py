"""The one scoring core: a labelled pair prepared for scoring once (:func:`scoring_pair`: av2's evaluated points and
their rigid flow, av2's ground truth, the 2024 point set, each point's distance bin), then any prediction scored
against it (:meth:`ScoringPair.score`: av2's per-frame rows, the bucketed sums, the error by distance). Validation,
eval, the submission writer and the report all start here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from deflow_pipeline.contracts.pairs import Av2Truth, Challenge2024Points, FramePair, PairLabels
from deflow_pipeline.geometry import SweepRows
from deflow_pipeline.metrics.bucketed import (
    STATS_COLUMNS,
    BucketedSummary,
    ChallengePoints,
    bucket_stats,
    challenge_points,
    summarize_buckets,
)
from deflow_pipeline.metrics.official import (
    EvaluationPoints,
    GroundTruthRows,
    SubmittedRows,
    evaluation_points,
    frame_rows,
    ground_truth_rows,
    submission_rows,
    summarize,
)

#: Reads a pair's ground-truth rows for its evaluated points (e.g. from av2's annotation files).
Truth = Callable[[EvaluationPoints], GroundTruthRows]
#: Error by distance is kept per metre (x-y plane, ego frame t0): a report bins it as it likes.
DISTANCE_STATS_BIN_M = 1


@dataclass(frozen=True)
class PairScores:
    """What one prediction of one pair contributes to a split's metrics (sums, so pairs add up)."""

    official: dict[str, list[Any]]  # av2's compute_metrics rows (its subsets and counts)
    buckets: pd.DataFrame  # the 2024 metric's sums per (meta-class, speed bucket)
    distance: pd.DataFrame  # EPE count and sum per (1 m distance bin, av2's dynamic flag) over the labelled points


@dataclass(frozen=True)
class ScoringPair:
    """A labelled pair, prepared once for scoring any number of predictions of it."""

    points: EvaluationPoints  # av2's evaluated pc0 points and their float32 rigid flow
    truth: GroundTruthRows  # av2's ground-truth rows of those points (or an annotation file's)
    challenge: ChallengePoints  # the 2024 challenge's point set
    target_residual_m: NDArray[np.float32]  # (N0, 3) the label, residual to the ego motion
    is_valid: NDArray[np.bool_]  # (N0,)
    distance_bin: NDArray[np.int64]  # (V,) per valid point: its distance from the ego origin (x-y, t0), in bins
    is_dynamic_valid: NDArray[np.bool_]  # (V,) av2's dynamic flag of the valid points

    def score(self, residual_m: NDArray[np.floating], rows: SubmittedRows | None = None) -> PairScores:
        """Score a predicted residual over pc0 (N0, 3); ``rows``: the submission rows it came as, when it
        came as a submission (else they are made from the residual, as the infer stage writes them)."""
        residual = np.asarray(residual_m)
        rows = rows if rows is not None else submission_rows(self.points, residual)
        buckets = bucket_stats(self.challenge.points_ego1_m, self.challenge.predicted(residual),
                               self.challenge.target_residual_m, self.challenge.category)
        error = np.linalg.norm(residual[self.is_valid] - self.target_residual_m[self.is_valid], axis=1)
        distance = pd.DataFrame({"bin": self.distance_bin, "epe": error, "dynamic": self.is_dynamic_valid}).groupby(
            ["bin", "dynamic"]).agg(count=("epe", "size"), epe_sum=("epe", "sum")).reset_index()
        return PairScores(frame_rows(rows, self.truth), buckets, distance)


def scoring_pair(pc0_ego0_m: NDArray[np.floating], pc0_rows: SweepRows, ego1_SE3_ego0: NDArray[np.float64],
                 ego1_SE3_ego0_av2: NDArray[np.float32], labels: PairLabels, av2_truth: Av2Truth,
                 challenge2024: Challenge2024Points, truth: Truth | None = None) -> ScoringPair:
    """A pair's points and parts (as preprocess stored them: pc0 in the ego frame of t0) prepared for scoring.

    ``truth``: reads av2's ground-truth rows of the evaluated points from elsewhere (an annotation file); by
    default they are made from the pair's own ``av2_truth``.
    """
    points = evaluation_points(pc0_ego0_m, ego1_SE3_ego0_av2, pc0_rows)
    valid, category = np.asarray(labels.is_valid, dtype=bool), np.asarray(labels.category).astype(np.uint8)
    return ScoringPair(
        points=points,
        truth=truth(points) if truth is not None else ground_truth_rows(points, av2_truth.flow_m, av2_truth.is_dynamic, valid, category),
        challenge=challenge_points(pc0_ego0_m, labels.flow_residual_m, valid, category, challenge2024, ego1_SE3_ego0),
        target_residual_m=np.asarray(labels.flow_residual_m),
        is_valid=valid,
        distance_bin=np.floor(np.linalg.norm(points.points_ego0_m[valid, :2], axis=1) / DISTANCE_STATS_BIN_M).astype(np.int64),
        is_dynamic_valid=np.asarray(av2_truth.is_dynamic, dtype=bool)[valid],
    )


def split_metrics(official_rows: pd.DataFrame, buckets: pd.DataFrame) -> tuple[dict[str, float], BucketedSummary]:
    """The one summing of a split's pair scores, for validation and eval alike: av2's metrics from every pair's
    ``official`` rows (``results_to_dict``; empty without rows) and the bucketed metric from every pair's sums."""
    return (summarize(official_rows) if len(official_rows) else {}), summarize_buckets(buckets)


def split_scores(scores: Sequence[PairScores]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The pair scores of a split as the two tables :func:`split_metrics` sums, in the order given."""
    official = pd.concat([pd.DataFrame(score.official) for score in scores], ignore_index=True) if scores else pd.DataFrame()
    buckets = pd.concat([score.buckets for score in scores], ignore_index=True) if scores else pd.DataFrame(columns=list(STATS_COLUMNS))
    return official, buckets


def evaluation_points_of(pair: FramePair) -> EvaluationPoints:
    """av2's evaluated points of a pair (any pair: labelled or not, whatever parts it was read with)."""
    return evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows)


def scoring_pair_of(pair: FramePair, truth: Truth | None = None) -> ScoringPair:
    """:func:`scoring_pair` of a labelled pair read with every part (an error naming the pair otherwise)."""
    return scoring_pair(pair.pc0_ego0_m, pair.pc0_rows, pair.ego1_SE3_ego0, pair.ego1_SE3_ego0_av2, pair.require_labels(),
                        pair.require_av2_truth(), pair.require_challenge2024(), truth)


__all__ = ["DISTANCE_STATS_BIN_M", "PairScores", "ScoringPair", "Truth", "evaluation_points_of", "scoring_pair", "scoring_pair_of",
           "split_metrics", "split_scores"]
