"""The 2024 bucketed normalized EPE, cross-checked against the bucketed-scene-flow-eval package on the same data."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.metrics.bucketed import META_CLASSES, bucket_stats, summarize_buckets
from deflow_pipeline.metrics.official import evaluation_points
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

GENERATOR = {"seed": 21, "logs": {"val": 2}, "sweeps_per_log": 4, "num_structures": 4, "num_moving_agents": 24,
             "lidar": {"azimuth_steps": 300, "num_beams": 32}}  # fmt: skip


def _package():  # type: ignore[no-untyped-def]
    """The package's evaluator; skipped (with the reason) where it cannot load, unless CI requires it."""
    try:
        evaluators = importlib.import_module("bucketed_scene_flow_eval.eval")
        structures = importlib.import_module("bucketed_scene_flow_eval.datastructures")
        categories = importlib.import_module("bucketed_scene_flow_eval.datasets.argoverse2.av2_metacategories")
        names = importlib.import_module("bucketed_scene_flow_eval.datasets.argoverse2.argoverse_scene_flow")
    except (ImportError, OSError) as error:
        if os.environ.get("DEFLOW_REQUIRE_CROSSCHECK"):
            raise
        pytest.skip(f"bucketed-scene-flow-eval cannot be imported here ({error}); `make test` installs it")
    return evaluators.BucketedEPEEvaluator, structures.PointCloud, categories.BUCKETED_METACATAGORIES, names.CATEGORY_MAP


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(points in ego frame t0, residual labels, av2 categories) of the evaluated valid points of 6 synthetic pairs."""
    folder = tmp_path_factory.mktemp("bucketed")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"b": {"kind": "synthetic", "generator": GENERATOR}}}))
    store = Store(folder / "store")
    synth("b", Workspace.at(store, manifest))
    artifact = preprocess(PreprocessConfig(dataset="b", split="val"), Workspace.at(store, manifest)).artifact_path
    out = []
    for path in sorted((artifact / "data").glob("*.h5")):
        for pair in iter_pairs(path):
            assert pair.labels is not None
            points = evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows)
            use = points.evaluated & pair.labels.is_valid
            out.append((points.points_ego0_m[use], pair.labels.flow_residual_m[use].astype(np.float64), pair.labels.category[use]))
    return out


def _predictions(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], seed: int) -> list[np.ndarray]:
    """A plausible imperfect predictor: labels scaled and rotated a little, plus noise."""
    rng = np.random.default_rng(seed)
    predictions = []
    for _, target, _ in frames:
        angle = rng.normal(0, 0.2)
        rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
        predictions.append(target @ rotation.T * rng.uniform(0.6, 1.2) + rng.normal(0, 0.03, target.shape))
    return predictions


def test_our_bucketed_metric_equals_the_package(frames: list, tmp_path: Path) -> None:  # type: ignore[type-arg]
    evaluator_type, point_cloud, meta_classes, category_map = _package()
    speeds = np.concatenate([np.linalg.norm(target, axis=1) for _, target, _ in frames])
    assert (speeds > 0.5).sum() > 100 and (speeds < 0.04).sum() > 1000  # fast and static points both present
    for seed, scale in ((1, 1.0), (2, 1.0), (3, 0.0)):  # scale 0: the zero-residual (ego-motion) prediction
        predictions = [p * scale for p in _predictions(frames, seed)]
        evaluator = evaluator_type(class_id_to_name=category_map, output_path=tmp_path / f"run{seed}", meta_class_lookup=meta_classes)
        stats = []
        for (points, target, category), predicted in zip(frames, predictions):
            # The package numbers classes from -1 (background); av2's scene-flow indices start at 0 (NONE).
            evaluator.eval_frame_results.append(evaluator._build_eval_frame_results(
                point_cloud(points), category.astype(np.int64) - 1, target, predicted))
            stats.append(bucket_stats(points, predicted, target, category))
        theirs = evaluator.compute_results(save_results=False)
        ours = summarize_buckets(pd.concat(stats, ignore_index=True))
        assert set(theirs) == set(META_CLASSES)
        assert sum(np.isfinite(dynamic) for _, dynamic in theirs.values()) >= 3  # several meta-classes really compared
        for meta, (static, dynamic) in theirs.items():
            mine = ours.classes[meta]
            np.testing.assert_allclose([mine.static_epe, mine.dynamic_normalized_epe], [static, dynamic],
                                       rtol=1e-9, equal_nan=True, err_msg=f"seed {seed}: {meta}")
        if scale == 0.0:
            assert ours.mean_dynamic_normalized_epe == pytest.approx(1.0)


def test_bucketed_sums_combine_across_frames_and_exclude_road_signs(frames: list) -> None:  # type: ignore[type-arg]
    predictions = _predictions(frames, 7)
    whole = summarize_buckets(pd.concat([bucket_stats(f[0], p, f[1], f[2]) for f, p in zip(frames, predictions)]))
    points = np.concatenate([f[0] for f in frames])
    target = np.concatenate([f[1] for f in frames])
    category = np.concatenate([f[2] for f in frames])
    merged = summarize_buckets(bucket_stats(points, np.concatenate(predictions), target, category))
    assert whole.mean_dynamic_normalized_epe == pytest.approx(merged.mean_dynamic_normalized_epe, rel=1e-12)
    cone = np.full(len(points), 9, dtype=np.uint8)  # CONSTRUCTION_CONE: not a meta-class member
    assert bucket_stats(points, np.concatenate(predictions), target, cone).empty
