"""The synthetic generator writes real AV2 logs: av2's own readers, labels and ground test agree with it."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.map.map_api import ArgoverseStaticMap, GroundHeightLayer
from av2.torch.data_loaders.scene_flow import SceneFlowDataloader
from av2.utils.io import read_city_SE3_ego, read_lidar_sweep

from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.lidar import GROUND_HIT
from deflow_pipeline.synth.scene import build_scene
from deflow_pipeline.synth.writer import write_log
from deflow_pipeline.workspace import Workspace

SMALL = {"seed": 3, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 4, "lidar": {"azimuth_steps": 500}}


def write_synth_manifest(folder: Path, generator: dict, name: str = "tiny") -> Path:
    path = folder / "data_manifest.yaml"
    document = {"schema_version": 1, "datasets": {name: {"kind": "synthetic", "generator": generator}}}
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("synth")
    manifest = write_synth_manifest(folder, SMALL)
    store = Store(folder / "store")
    result = synth("tiny", Workspace.at(store, manifest))
    assert result.status == "complete" and len(result.processed) == 3
    return result, manifest, store


def test_av2_readers_load_the_logs(generated) -> None:
    result, _, _ = generated
    split_dir = result.artifact_path / "sensor" / "train"
    loader = AV2SensorDataLoader(data_dir=split_dir, labels_dir=split_dir)
    log_ids = loader.get_log_ids()
    assert len(log_ids) == 2
    for log_id in log_ids:
        timestamps = loader.get_ordered_log_lidar_timestamps(log_id)
        assert len(timestamps) == 4 and loader.get_city_name(log_id) == "SYN"
        lidar = pd.read_feather(loader.get_lidar_fpath(log_id, timestamps[0]))
        assert {c: str(t) for c, t in lidar.dtypes.items()} == {
            "x": "float16", "y": "float16", "z": "float16",
            "intensity": "uint8", "laser_number": "uint8", "offset_ns": "int32",
        }  # fmt: skip
        assert lidar["laser_number"].max() == 63 and lidar["laser_number"].min() == 0
        assert 0 <= lidar["offset_ns"].min() and lidar["offset_ns"].max() < 100_000_000
        assert read_lidar_sweep(loader.get_lidar_fpath(log_id, timestamps[1]), attrib_spec="xyz").shape[1] == 3
        poses = read_city_SE3_ego(split_dir / log_id)
        assert set(timestamps) <= set(poses) and len(poses) >= 4 * len(timestamps)  # poses faster than lidar
        for timestamp in timestamps:
            pose = loader.get_city_SE3_ego(log_id, timestamp)
            np.testing.assert_allclose(pose.translation, poses[timestamp].translation)
            labels = loader.get_labels_at_lidar_timestamp(log_id, timestamp)
            assert len(labels) > 5
        static_map = ArgoverseStaticMap.from_map_dir(split_dir / log_id / "map", build_raster=True)
        ground = GroundHeightLayer.from_file(split_dir / log_id / "map")
        assert ground.array.dtype == np.float64 and np.isnan(ground.array).any()  # NaN outside the mapped area
        assert len(static_map.vector_drivable_areas) == 1 and static_map.raster_ground_height_layer is not None
        assert (split_dir / log_id / "calibration" / "egovehicle_SE3_sensor.feather").is_file()
    loader = SceneFlowDataloader(result.artifact_path.parent, result.artifact_path.name, "train")
    assert len(loader) == 2 * 3


def test_av2_flow_labels_match_the_known_motion_and_ground_test_agrees(tmp_path: Path) -> None:
    config = SynthConfig(seed=5, sweeps_per_log=2, lidar={"azimuth_steps": 900})
    for index in range(3):  # straight, turning and stopping ego
        scene = build_scene(config, "val", index)
        root = tmp_path / f"run{index}"
        written = write_log(scene, config, root / "av2" / "sensor" / "val" / scene.log_id, labelled=True, keep_sweeps=True)
        with torch.no_grad():
            sweep0, _, ego1_SE3_ego0, flow = SceneFlowDataloader(root, "av2", "val")[0]
        rendered = written.sweeps[0]
        points = sweep0.lidar.as_tensor()[:, :3].numpy().astype(np.float64)
        np.testing.assert_array_equal(points, rendered.xyz_ego_m.astype(np.float16).astype(np.float64))

        t0, t1 = (int(t) for t in scene.lidar_timestamps_ns[:2])
        city0, city1 = scene.city_SE3_ego(t0), scene.city_SE3_ego(t1)
        np.testing.assert_allclose(ego1_SE3_ego0.matrix().numpy().reshape(4, 4), city1.inverse().compose(city0).as_matrix(), atol=1e-3)
        points_city = city0.transform_points(points)
        truth_city = points_city.copy()
        for k in np.unique(rendered.hit_object[rendered.hit_object >= 0]):
            mask = rendered.hit_object == k
            moved = scene.city_SE3_object(k, t1).compose(scene.city_SE3_object(k, t0).inverse())
            truth_city[mask] = moved.transform_points(points_city[mask])
        true_flow = city1.inverse().transform_points(truth_city) - points
        error_m = np.linalg.norm(flow.flow.numpy() - true_flow, axis=1)

        hit = rendered.hit_object
        annotated = np.array([k >= 0 and scene.objects[k].annotated for k in hit])
        labelled = flow.category_indices.numpy() > 0
        assert annotated.sum() > 500
        assert (annotated & labelled).sum() >= 0.98 * annotated.sum()  # noise may push a few out of the box
        assert error_m[annotated & labelled].max() < 2e-3  # av2's flow is each agent's true motion
        background = (hit == GROUND_HIT) | np.array([k >= 0 and not scene.objects[k].annotated for k in hit])
        assert error_m[background & ~labelled].max() < 2e-3  # and the ego's motion elsewhere
        residual_truth = city1.inverse().transform_points(truth_city) - city1.inverse().compose(city0).transform_points(points)
        moving = np.linalg.norm(residual_truth, axis=1) >= 0.05
        assert moving.sum() > 100 or scene.maneuver == "stopping"
        assert (flow.is_dynamic.numpy() == moving).mean() > 0.995

        height_above_ground = points_city[:, 2] - scene.terrain.height_m(points_city)
        is_ground = sweep0.is_ground.numpy()
        assert is_ground[hit == GROUND_HIT].all()
        # float16 raster heights and range noise blur the 0.3 m threshold by a few centimetres.
        assert not is_ground[(hit >= 0) & (height_above_ground > 0.4)].any()


def test_scene_content_is_realistic() -> None:
    config = SynthConfig(seed=1, sweeps_per_log=40)
    categories, speeds, entering, leaving = set(), [], 0, 0
    for index in range(3):
        scene = build_scene(config, "train", index)
        seen = defaultdict(list)
        for i, timestamp in enumerate(scene.lidar_timestamps_ns):
            ego = scene.city_SE3_ego(int(timestamp))
            for k, obj in enumerate(scene.objects):
                if not obj.annotated:
                    continue
                categories.add(obj.category)
                position = scene.city_SE3_object(k, int(timestamp)).translation
                if np.linalg.norm(ego.inverse().transform_points(position[None])[0, :2]) <= config.lidar.max_range_m:
                    seen[k].append(i)
        for frames in seen.values():
            entering += frames[0] > 0
            leaving += frames[-1] < len(scene.lidar_timestamps_ns) - 1
        for obj in scene.objects:
            xy, _ = obj.trajectory.at(np.linspace(0, 3.9, 40))
            speeds.append(np.linalg.norm(np.diff(xy, axis=0), axis=1).max() / 0.1)
        ego_xy, _ = scene.ego.at(np.linspace(0, 3.9, 40))
        ego_speeds = np.linalg.norm(np.diff(ego_xy, axis=0), axis=1) / 0.1
        if scene.maneuver == "stopping":
            assert ego_speeds[-1] < 0.05 and ego_speeds[0] > 3
        if scene.maneuver == "turning":
            _, yaw = scene.ego.at(np.array([0.0, 3.9]))
            assert abs(yaw[1] - yaw[0]) > 0.5
    assert {"REGULAR_VEHICLE", "PEDESTRIAN"} <= categories and len(categories) >= 4
    assert max(speeds) <= 15.5 and max(speeds) > 8 and min(speeds) == 0.0
    assert entering > 0 and leaving > 0


def test_default_sweep_has_realistic_point_count() -> None:
    config = SynthConfig(sweeps_per_log=2)
    scene = build_scene(config, "train", 0)
    from deflow_pipeline.synth.lidar import RayPattern, render_sweep

    sweep = render_sweep(scene, RayPattern.build(config.lidar), config.lidar, int(scene.lidar_timestamps_ns[0]), np.random.default_rng(0))
    assert 50_000 <= len(sweep.xyz_ego_m) <= 100_000
    assert 0.1 < (sweep.hit_object >= 0).mean() < 0.8  # both ground and objects
    assert np.linalg.norm(sweep.xyz_ego_m[:, :2], axis=1).max() <= config.lidar.max_range_m + 0.5


def test_generation_is_deterministic_and_resumable(generated, tmp_path: Path) -> None:
    result, _, _ = generated
    again = synth("tiny", Workspace.at(Store(tmp_path / "again"), write_synth_manifest(tmp_path, SMALL)))
    assert again.artifact_id == result.artifact_id
    for path in sorted(result.artifact_path.rglob("*.feather")) + sorted(result.artifact_path.rglob("*.npy")):
        assert path.read_bytes() == (again.artifact_path / path.relative_to(result.artifact_path)).read_bytes()
    rerun = synth("tiny", Workspace.at(Store(tmp_path / "again"), tmp_path / "data_manifest.yaml"))
    assert rerun.processed == () and len(rerun.skipped) == 3
    # A log whose run was killed: a half-written temporary folder and no record. Only it is redone.
    victim = sorted((again.artifact_path / "sensor" / "train").iterdir())[0]
    (again.artifact_path / "items" / f"{victim.name}.json").unlink()
    half = victim.with_name(f".{victim.name}.tmp-deadbeef")
    (half / "sensors" / "lidar").mkdir(parents=True)
    resumed = synth("tiny", Workspace.at(Store(tmp_path / "again"), tmp_path / "data_manifest.yaml"))
    assert resumed.processed == (victim.name,) and resumed.status == "complete"
    assert not half.exists() and len(list((victim / "sensors" / "lidar").iterdir())) == 4
    other = synth("tiny", Workspace.at(Store(tmp_path / "other"), write_synth_manifest(tmp_path, {**SMALL, "seed": 4})))
    assert other.artifact_id != result.artifact_id
    first = sorted((result.artifact_path / "sensor" / "val").iterdir())[0]
    second = sorted((other.artifact_path / "sensor" / "val").iterdir())[0]
    assert first.name != second.name


def test_preprocess_runs_unchanged_on_generated_logs(generated) -> None:
    _, manifest, store = generated
    result = preprocess(PreprocessConfig(dataset="tiny", split="train"), Workspace.at(store, manifest))
    assert result.status == "complete" and len(result.processed) == 2
    pairs = [pair for path in sorted((result.artifact_path / "data").glob("*.h5")) for pair in iter_pairs(path)]
    assert len(pairs) == 6
    dynamic = np.concatenate([np.linalg.norm(pair.labels.flow_residual_m, axis=1) >= 0.05 for pair in pairs])
    assert dynamic.sum() > 50 and (~dynamic).sum() > 1000
    assert all(pair.labels.is_valid.mean() > 0.95 for pair in pairs)
    manifest_json = json.loads((result.artifact_path / "manifest.json").read_text())
    assert manifest_json["inputs"]["dataset"]["generator"] == generated[0].artifact_id


def test_synthetic_dataset_errors(tmp_path: Path) -> None:
    manifest = write_synth_manifest(tmp_path, SMALL)
    with pytest.raises(ConfigError, match="has not been generated.*deflow-pipeline synth --dataset tiny"):
        preprocess(PreprocessConfig(dataset="tiny", split="train"), Workspace.at(Store(tmp_path / "empty"), manifest))
    bad = write_synth_manifest(tmp_path, {**SMALL, "lidar": {"num_beams": 63, "azimuth_step": 3}})
    with pytest.raises(ConfigError) as error:
        synth("tiny", Workspace.at(Store(tmp_path / "s"), bad))
    assert "generator.lidar.num_beams" in str(error.value) and "generator.lidar.azimuth_step': unknown key" in str(error.value)


def test_a_damaged_synthetic_sweep_says_that_synth_restores_it(tmp_path: Path) -> None:
    manifest = write_synth_manifest(tmp_path, {**SMALL, "logs": {"val": 1}, "sweeps_per_log": 3})
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    made = synth("tiny", workspace)
    sweep = sorted(made.artifact_path.glob("sensor/val/*/sensors/lidar/*.feather"))[1]
    sweep.write_bytes(sweep.read_bytes()[:300])
    (error,) = preprocess(PreprocessConfig(dataset="tiny", split="val"), workspace).failed.values()
    assert str(sweep) in error and "a synthetic log: `deflow-pipeline synth --dataset tiny` restores it" in error, error
    assert synth("tiny", workspace).processed == (sweep.parents[2].name,)
    assert preprocess(PreprocessConfig(dataset="tiny", split="val"), workspace).status == "complete"
