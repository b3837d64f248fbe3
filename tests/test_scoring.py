"""The scoring core on the real excerpt pair: one preparation, any number of predictions scored against it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deflow_pipeline.contracts.pairs import FramePair, iter_pairs
from deflow_pipeline.metrics.bucketed import DISTANCE_LIMIT_M
from deflow_pipeline.metrics.official import ground_truth_rows
from deflow_pipeline.metrics.scoring import scoring_pair_of


@pytest.fixture(scope="module")
def pair(excerpt_val: Path) -> FramePair:
    (path,) = sorted(Path(excerpt_val, "data").glob("*.h5"))
    (only,) = list(iter_pairs(path))
    return only


def test_the_error_by_distance_counts_every_labelled_point_once(pair: FramePair) -> None:
    scoring = scoring_pair_of(pair)
    assert pair.labels is not None
    valid = pair.labels.is_valid
    perfect = scoring.score(pair.labels.flow_residual_m).distance
    assert int(perfect["count"].sum()) == int(valid.sum()) and float(perfect["epe_sum"].abs().max()) == 0.0
    still = scoring.score(np.zeros_like(pair.labels.flow_residual_m)).distance  # the ego-motion baseline
    assert float(still["epe_sum"].sum()) == pytest.approx(float(np.linalg.norm(pair.labels.flow_residual_m[valid], axis=1).sum()))
    # beyond av2's 50 m box too (a model's grid ends there; the report shows how error grows with distance)
    assert int(still["bin"].max()) >= 50
    # the 2024 metric's sums: the challenge's points inside its 35 m box (ego frame t1), of its meta-classes
    buckets, baseline = scoring.score(pair.labels.flow_residual_m).buckets, scoring.score(np.zeros_like(pair.labels.flow_residual_m)).buckets
    near = np.max(np.abs(scoring.challenge.points_ego1_m[:, :2]), axis=1) < DISTANCE_LIMIT_M
    assert 0 < int(buckets["count"].sum()) <= int(near.sum()) and buckets["count"].sum() == baseline["count"].sum()
    assert float(buckets["epe_sum"].sum()) < 0.1 * float(baseline["epe_sum"].sum())


def test_a_given_truth_replaces_the_pairs_own_and_sees_the_evaluated_points(pair: FramePair) -> None:
    seen = []

    def annotation_rows(points):  # as the eval stage reads av2's annotation files
        seen.append(int(points.evaluated.sum()))
        assert pair.av2_truth is not None and pair.labels is not None
        return ground_truth_rows(points, np.zeros_like(pair.av2_truth.flow_m), np.zeros_like(pair.av2_truth.is_dynamic),
                                 pair.labels.is_valid, pair.labels.category)

    own, given = scoring_pair_of(pair), scoring_pair_of(pair, annotation_rows)
    assert seen == [int(own.points.evaluated.sum())]
    assert float(np.abs(given.truth.flow_m.astype(np.float32)).max()) == 0.0
    assert float(np.abs(own.truth.flow_m.astype(np.float32)).max()) > 1.0  # the pair's own: cars move


def test_the_metric_names_are_the_keys_av2_and_validation_write_and_the_configs_accept(pair: FramePair) -> None:
    from typing import get_args

    from deflow_pipeline.metrics.official import summarize
    from deflow_pipeline.settings.metric_names import MetricName
    from deflow_pipeline.settings.training import LOWER_IS_BETTER, BestMetric

    scoring = scoring_pair_of(pair)
    assert pair.labels is not None
    summary = summarize([scoring.score(pair.labels.flow_residual_m).official])  # av2's results_to_dict on a real pair
    av2_names = [name for name in MetricName if name is not MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE]
    assert set(av2_names) <= set(summary), sorted(set(av2_names) - set(summary))
    assert set(get_args(BestMetric)) == set(LOWER_IS_BETTER) and set(LOWER_IS_BETTER) <= set(MetricName)
