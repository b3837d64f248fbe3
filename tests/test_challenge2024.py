"""The 2024 metric on the challenge's own point set: the ``bucketed-scene-flow-eval`` loader and evaluator, run
end to end on the raw logs, find the points our eval scores (per meta-class and speed bucket) and its numbers.

The package's loader reads the raw log (sweeps, poses, ground raster) and a ground-truth cache of residual
flow per sweep row (``<cache>/<log_id>/<index>.feather``, the layout its ``create_gt_flow.py`` writes; that
script is in neither of the package's distributions, so the cache is written here with this project's
labels of every row, ground included). It then chooses the points itself: its ground rule, range and
35 m box. Predictions reach it as residual flow per sweep row, converted from the submission archive the
way our eval converts it (full flow minus av2's float32 rigid flow).
"""

from __future__ import annotations

import importlib
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml
from av2.evaluation.scene_flow.utils import write_output_file
from conftest import REPO, SAMPLE_ROOT

from deflow_pipeline.contracts.av2log import AV2Log
from deflow_pipeline.contracts.pairs import Challenge2024Points, iter_pairs
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.labelling.labels import scene_flow_labels
from deflow_pipeline.metrics.bucketed import SPEED_EDGES_M, challenge_points
from deflow_pipeline.metrics.official import evaluation_points, submission_rows, submitted_residual
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

GENERATOR = {"seed": 5, "logs": {"val": 2}, "sweeps_per_log": 4, "num_structures": 5, "num_moving_agents": 20,
             "lidar": {"azimuth_steps": 300, "num_beams": 32}}  # fmt: skip


def _package() -> Any:
    try:
        return importlib.import_module("bucketed_scene_flow_eval.datasets.argoverse2.dataset")
    except (ImportError, OSError) as error:
        if os.environ.get("DEFLOW_REQUIRE_CROSSCHECK"):
            raise
        pytest.skip(f"bucketed-scene-flow-eval cannot be imported here ({error}); `make test` installs it")


def _ground_truth_cache(split_dir: Path, cache: Path) -> None:
    """Residual flow, validity and class of every row of every sweep but the last, per log, in the package's layout."""
    for log_dir in sorted(path for path in split_dir.iterdir() if path.is_dir()):
        log = AV2Log.open(log_dir, True)
        timestamps = [int(t) for t in log.sweep_timestamps_ns]
        (cache / log.log_id).mkdir(parents=True)
        for index, (t0, t1) in enumerate(zip(timestamps[:-1], timestamps[1:])):
            sweep = log.read_sweep(t0)
            assert sweep.num_points_nonfinite == 0  # rows line up with the package's
            ego1_SE3_ego0 = log.city_SE3_ego(t1).inverse().compose(log.city_SE3_ego(t0))
            labels = scene_flow_labels(sweep.xyz_ego_m.astype(np.float64), log.cuboids(t0), log.cuboids(t1), ego1_SE3_ego0)
            pd.DataFrame({"is_valid": labels.is_valid, "flow_tx_m": labels.flow_residual_m[:, 0],
                          "flow_ty_m": labels.flow_residual_m[:, 1], "flow_tz_m": labels.flow_residual_m[:, 2],
                          # the package numbers classes from -1 (background), av2's scene-flow indices from 0
                          "classes_0": (labels.category_index.astype(np.int16) - 1).astype(np.int8)}).to_feather(cache / log.log_id / f"{index:010d}.feather")


def _noisy_submission(data: Path, out: Path) -> Path:
    """An imperfect predictor's submission archive: labels scaled, rotated and noised, in av2's format."""
    rng = np.random.default_rng(11)
    folder = out / "noisy"
    for path in sorted((data / "data").glob("*.h5")):
        for pair in iter_pairs(path):
            assert pair.labels is not None
            angle = rng.normal(0, 0.2)
            rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
            residual = pair.labels.flow_residual_m @ rotation.T * rng.uniform(0.6, 1.2) + rng.normal(0, 0.03, pair.labels.flow_residual_m.shape)
            rows = submission_rows(evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows), residual)
            write_output_file(rows.flow_m, rows.is_dynamic, (pair.log_id, pair.sweep0.timestamp_ns), folder)
    return Path(shutil.make_archive(str(out / "noisy"), "zip", folder))


def _package_results(split_dir: Path, cache: Path, data: Path, residual_of: Any, tmp: Path) -> tuple[dict[str, Any], dict[tuple[str, int], int]]:
    """The package's per-meta-class (static EPE, dynamic normalized EPE) and point counts per (meta-class, bucket)."""
    module = _package()
    metacategories = importlib.import_module("bucketed_scene_flow_eval.datasets.argoverse2.av2_metacategories")
    dataset = module.Argoverse2CausalSceneFlow(root_dir=split_dir, flow_data_path=cache, with_ground=False, use_gt_flow=True,
                                               eval_type="bucketed_epe", eval_args={"output_path": tmp / "out"},
                                               cache_root=tmp / "index", use_cache=False)
    evaluator = dataset.evaluator()
    pairs = {(path.stem, pair.sweep0.timestamp_ns): pair for path in sorted((data / "data").glob("*.h5")) for pair in iter_pairs(path)}
    flow_type = importlib.import_module("bucketed_scene_flow_eval.datastructures").EgoLidarFlow
    assert len(dataset) == len(pairs)
    for index in range(len(dataset)):
        frame = dataset[index][0]
        pair = pairs[(frame.log_id, int(frame.log_timestamp))]
        residual = np.zeros((pair.sweep0.num_points_raw, 3), dtype=np.float32)
        residual[pair.pc0_index] = residual_of(pair)
        evaluator.eval(flow_type(full_flow=residual, mask=np.ones(len(residual), dtype=bool)), frame)
    results = evaluator.compute_results(save_results=False)
    meta_of = {name: meta for meta, names in metacategories.BUCKETED_METACATAGORIES.items() for name in names}
    counts: dict[tuple[str, int], int] = {}
    for key, value in evaluator._category_to_average_stats(evaluator._category_to_per_frame_stats()).items():
        if key.distance_threshold != 35 or key.name not in meta_of:
            continue
        bucket = int(np.searchsorted(SPEED_EDGES_M, key.speed_thresholds[0], side="right")) - 1
        counts[(meta_of[key.name], bucket)] = counts.get((meta_of[key.name], bucket), 0) + int(value.count)
    return results, counts


@pytest.mark.parametrize("source", ["excerpt", "synthetic"])
def test_the_challenge_s_own_loader_and_evaluator_find_our_points_and_numbers(source: str, tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    if source == "excerpt":
        manifest, dataset, split_dir = REPO / "data_manifest.yaml", "av2-sample", SAMPLE_ROOT / "sensor" / "val"
    else:
        manifest, dataset = tmp_path / "data_manifest.yaml", "challenge"
        manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {dataset: {"kind": "synthetic", "generator": GENERATOR}}}))
        split_dir = synth(dataset, Workspace.at(store, manifest)).artifact_path / "sensor" / "val"
    workspace = Workspace.at(store, manifest)
    data = preprocess(PreprocessConfig(dataset=dataset, split="val"), workspace).artifact_path
    submission = _noisy_submission(data, tmp_path)
    result = evaluate(EvalConfig(data=f"{dataset}/val", subset="all", submissions=[str(submission)], bev_pairs=0), workspace,
                      RunOptions(device="cpu"))
    assert result.status == "complete", result.failed
    cache = tmp_path / "cache"
    _ground_truth_cache(split_dir, cache)
    stats = pd.concat([pd.read_parquet(path) for path in sorted((result.artifact_path / "stats").glob("*.parquet"))])

    def converted(pair: Any) -> np.ndarray:  # what our eval scores for the archive: full flow − av2's rigid flow
        from deflow_pipeline.submission import SubmissionArchive

        points = evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows)
        archive = SubmissionArchive(submission)
        rows = archive.read(pair.log_id, pair.sweep0.timestamp_ns, int(points.evaluated.sum()))
        archive.close()
        return submitted_residual(points, rows)

    for k, (run, residual_of) in enumerate(((result.details["runs"][0], lambda pair: np.zeros((len(pair.pc0_ego1_m), 3))),
                                            (result.details["runs"][1], converted))):
        theirs, their_counts = _package_results(split_dir, cache, data, residual_of, tmp_path / f"package{k}")
        mine = stats[(stats["run"] == run.name) & (stats["kind"] == "bucketed")].groupby(["meta_class", "bucket"])["count"].sum()
        assert {(meta, int(bucket)): int(count) for (meta, bucket), count in mine.items()} == their_counts, run.name
        ours = next(entry for entry in result.details["summary"].runs if entry.name == run.name).bucketed
        for meta, (static, dynamic) in theirs.items():
            np.testing.assert_allclose([ours.classes[meta].static_epe, ours.classes[meta].dynamic_normalized_epe],
                                       [static, dynamic], rtol=1e-6, equal_nan=True, err_msg=f"{run.name}: {meta}")
        assert sum(np.isfinite(dynamic) for _, dynamic in theirs.values()) >= 2  # dynamic classes really compared
    if source == "excerpt":
        # The point sets really differ from av2's 2023 set: fewer points (the 2.5 m height cut), and a few
        # points av2's ground rule removes, which the challenge keeps (14 in the sweep; some in range).
        extras = 0
        for pair in iter_pairs(next((data / "data").glob("*.h5"))):
            assert pair.challenge2024 is not None and pair.labels is not None
            chosen = challenge_points(pair.pc0_ego0_m, pair.labels.flow_residual_m, pair.labels.is_valid, pair.labels.category,
                                      pair.challenge2024, pair.ego1_SE3_ego0)
            extras += chosen.num_extra
            assert len(chosen.points_ego1_m) < int(evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows).evaluated.sum()) - 20_000
        assert extras > 0


def test_challenge_points_apply_the_range_ground_rule_and_validity_in_the_ego_frame_of_t1() -> None:
    """Hand-made points around each bound; ego moved 1 m forward, so t1's frame is shifted by −1 m in x."""
    pc0 = np.array([[47.5, 0, 0], [48.5, 0, 0], [49.5, 0, 0], [0, 47.9, 0], [0, 0, 2.49], [0, 0, 2.51], [5, 5, 0], [6, 6, 0]],
                   dtype=np.float16)
    ego_motion = np.eye(4)
    ego_motion[0, 3] = -1.0  # x in t1 = x in t0 − 1
    valid = np.array([1, 1, 1, 1, 1, 1, 0, 1], dtype=bool)
    ground = np.array([0, 0, 0, 0, 0, 0, 0, 1], dtype=bool)
    flow = np.arange(24, dtype=np.float32).reshape(8, 3)
    category = np.arange(8, dtype=np.uint8)
    extra = Challenge2024Points(pc0_is_ground=ground, extra_ego0_m=np.array([[1, 1, 0.3], [60, 0, 0]], dtype=np.float16),
                                extra_index=np.array([100, 101], dtype=np.int32), extra_flow_residual_m=np.ones((2, 3), np.float32),
                                extra_flow_is_valid=np.array([True, True]), extra_flow_category=np.array([9, 9], np.uint8))
    chosen = challenge_points(pc0, flow, valid, category, extra, ego_motion)
    # kept: 47.5→46.5 and 48.5→47.5 (inside 48 in t1, though 48.5 is outside in t0); 49.5→48.5 is out;
    # y 47.9 in; z 2.49 in, 2.51 out; invalid and challenge-ground points out; one extra in range, one not.
    np.testing.assert_array_equal(chosen.from_pc0, [1, 1, 0, 1, 1, 0, 0, 0])
    assert chosen.num_extra == 1
    np.testing.assert_array_equal(chosen.category, [0, 1, 3, 4, 9])
    np.testing.assert_allclose(chosen.points_ego1_m[:2, 0], [46.5, 47.5])
    predicted = chosen.predicted(np.full((8, 3), 0.5))
    np.testing.assert_array_equal(predicted[-1], 0.0)  # av2-ground points are never predicted: residual 0
    np.testing.assert_array_equal(predicted[:-1], 0.5)
