"""export-osf writes the authors' per-log HDF5 layout (multiframe-reference §1), checked by a reader written here
from that layout alone: plain h5py and pickle, key by key, against av2's own loader on the real excerpt."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from conftest import DATA_ROOT, REPO, REPO_MANIFEST, VAL_LOG, VAL_LOG_ID, DatasetFactory

from deflow_pipeline.contracts.av2log import AV2Log, ego_SE3_sensor
from deflow_pipeline.osf import export_osf
from deflow_pipeline.references import resolve_data
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

#: The authors' keys, dtypes and shapes (N: the sweep's points), as §1.2 tabulates them.
LAYOUT = {"lidar": (np.float32, (3,)), "ground_mask": (np.bool_, ()), "pose": (np.float32, "4x4"), "lidar_id": (np.uint8, ()),
          "lidar_dt": (np.float32, ()), "flow": (np.float32, (3,)), "flow_is_valid": (np.bool_, ()),
          "flow_category_indices": (np.uint8, ()), "flow_instance_id": (np.int16, ()), "ego_motion": (np.float32, "4x4"),
          "eval_mask": (np.bool_, (1,))}


def read_their_layout(split_dir: Path) -> tuple[dict[str, dict[str, dict[str, np.ndarray]]], dict[str, Any], dict[str, list[list[str]]]]:
    """Every log file's groups as {log_id: {timestamp: {key: array}}}, the root attributes, and the index files."""
    logs, attrs = {}, {}
    for path in sorted(split_dir.glob("*.h5")):
        with h5py.File(path, "r") as handle:
            attrs[path.stem] = dict(handle.attrs)
            logs[path.stem] = {name: {key: group[key][()] for key in group} for name, group in handle.items()}
    indexes = {path.name: pickle.loads(path.read_bytes()) for path in split_dir.glob("index_*.pkl")}
    return logs, attrs, indexes


def check_layout(group: dict[str, np.ndarray]) -> None:
    count = len(group["lidar"])
    for key, values in group.items():
        dtype, shape = LAYOUT[key]
        assert values.dtype == dtype, (key, values.dtype)
        assert values.shape == ((4, 4) if shape == "4x4" else (count, *shape)), (key, values.shape)


@pytest.fixture(scope="module")
def av2_pair() -> tuple[Any, ...]:
    from av2.torch.data_loaders.scene_flow import SceneFlowDataloader

    with torch.no_grad():
        return SceneFlowDataloader(DATA_ROOT, "av2-sample", "val")[0]


@pytest.fixture(scope="module")
def exported(excerpt_store: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    workspace = Workspace.at(Store(excerpt_store), REPO_MANIFEST)
    data = resolve_data("av2-sample/val", workspace)
    out = {frame: tmp_path_factory.mktemp(f"osf-{frame}") for frame in ("up_lidar", "ego")}
    for frame, folder in out.items():
        result = export_osf(data, workspace, folder, frame)  # type: ignore[arg-type]
        assert result.failed == {} and result.logs == (VAL_LOG_ID,) and result.sweeps == 2
    return {frame: folder / "val" for frame, folder in out.items()}


def test_an_export_holds_every_sweep_with_the_authors_keys_and_index_files(exported: dict[str, Path]) -> None:
    logs, attrs, indexes = read_their_layout(exported["up_lidar"])
    log = AV2Log.open(VAL_LOG, labelled=True)
    timestamps = [str(t) for t in log.sweep_timestamps_ns]
    assert list(logs) == [VAL_LOG_ID] and sorted(logs[VAL_LOG_ID]) == timestamps  # every sweep, the last one too
    first, last = (logs[VAL_LOG_ID][t] for t in timestamps)
    for group in (first, last):
        check_layout(group)
    assert {"flow", "flow_is_valid", "flow_category_indices", "flow_instance_id", "ego_motion", "eval_mask"} <= set(first)
    assert set(last) == {"lidar", "ground_mask", "pose", "lidar_id", "lidar_dt"}  # no successor: no flow
    assert attrs[VAL_LOG_ID]["points_frame"] == "up_lidar" and attrs[VAL_LOG_ID]["written_by"] == "deflow-pipeline export-osf"
    assert indexes["index_total.pkl"] == [[VAL_LOG_ID, t] for t in timestamps]
    assert indexes["index_flow.pkl"] == indexes["index_eval.pkl"] == [[VAL_LOG_ID, timestamps[0]]]  # av2 evaluates pair 0


def test_points_poses_and_flows_are_av2s(exported: dict[str, Path], av2_pair: tuple[Any, ...]) -> None:
    from av2.evaluation.scene_flow.utils import compute_eval_point_mask

    sweep_0, sweep_1, ego1_SE3_ego0, flow = av2_pair
    ego = read_their_layout(exported["ego"])[0][VAL_LOG_ID]
    lidar = read_their_layout(exported["up_lidar"])[0][VAL_LOG_ID]
    t0, t1 = (str(t) for t in AV2Log.open(VAL_LOG, labelled=True).sweep_timestamps_ns)
    theirs_xyz = sweep_0.lidar.as_tensor()[:, :3].numpy()
    assert len(theirs_xyz) == len(ego[t0]["lidar"])  # the excerpt has no NaN rows: row k is row k
    np.testing.assert_array_equal(ego[t0]["lidar"], theirs_xyz)
    # The upper lidar's frame: the ego points moved by the calibration's inverse (float32 rounding apart).
    ego_SE3_lidar = ego_SE3_sensor(VAL_LOG, "up_lidar", "the test")
    np.testing.assert_allclose(ego_SE3_lidar.transform_points(lidar[t0]["lidar"]), theirs_xyz, atol=2e-5)
    assert float(np.abs(lidar[t0]["lidar"] - ego[t0]["lidar"]).max()) > 1.0  # it moved (1.35 m, 1.64 m)
    # Ego poses whatever the points' frame; ego_motion = inv(pose1)·pose0.
    for export in (ego, lidar):
        np.testing.assert_allclose(export[t0]["pose"], sweep_0.city_SE3_ego.matrix()[0].numpy(), rtol=0, atol=1e-3)
        composed = np.linalg.inv(export[t1]["pose"].astype(np.float64)) @ export[t0]["pose"].astype(np.float64)
        np.testing.assert_allclose(export[t0]["ego_motion"], composed, atol=2e-3)
        # ego_motion is the exact composition; av2's float32 one (its city poses in float32) is ~1 mm away.
        np.testing.assert_allclose(export[t0]["ego_motion"], ego1_SE3_ego0.matrix()[0].numpy(), atol=2e-3)
        # av2's labels exactly: its total flow, validity, categories and ground flags; its evaluation mask.
        np.testing.assert_array_equal(export[t0]["flow"], flow.flow.numpy())
        np.testing.assert_array_equal(export[t0]["flow_is_valid"], flow.is_valid.numpy())
        np.testing.assert_array_equal(export[t0]["flow_category_indices"], flow.category_indices.numpy())
        np.testing.assert_array_equal(export[t0]["ground_mask"], sweep_0.is_ground.numpy())
        np.testing.assert_array_equal(export[t1]["ground_mask"], sweep_1.is_ground.numpy())
        np.testing.assert_array_equal(export[t0]["eval_mask"][:, 0], compute_eval_point_mask(av2_pair).numpy())
    # An id per tracked object: exactly the points of cuboids annotated in both sweeps, one id per object.
    ids, valid, category = ego[t0]["flow_instance_id"], ego[t0]["flow_is_valid"], ego[t0]["flow_category_indices"]
    assert ((ids > 0) == ((category > 0) & valid)).all() and len(np.unique(ids[ids > 0])) > 5
    assert ego[t0]["lidar_dt"].min() >= 0 and ego[t0]["lidar_dt"].max() < 0.2 and set(np.unique(ego[t0]["lidar_id"])) == {1, 2}


def test_an_unlabelled_split_gets_eval_masks_from_the_official_archive(tmp_path: Path) -> None:
    workspace = Workspace.at(Store(tmp_path / "store"), REPO_MANIFEST)
    data = preprocess(PreprocessConfig(dataset="av2-sample", split="test"), workspace)
    mask = np.zeros(data.manifest.items[VAL_LOG_ID].details["pairs"][0]["num_points_raw_0"], dtype=bool)
    mask[::3] = True
    archive = tmp_path / "masks.zip"
    import zipfile

    import pandas as pd

    t0 = data.manifest.items[VAL_LOG_ID].details["pairs"][0]["timestamp_ns_0"]
    with zipfile.ZipFile(archive, "w") as handle:
        frame = tmp_path / "mask.feather"
        pd.DataFrame({"mask": mask}).to_feather(frame)
        handle.write(frame, f"{VAL_LOG_ID}/{t0}.feather")
    result = export_osf(resolve_data("av2-sample/test", workspace), workspace, tmp_path / "out", "ego", archive)
    logs, _, indexes = read_their_layout(result.split_dir)
    groups = logs[VAL_LOG_ID]
    assert all("flow" not in group for group in groups.values()) and indexes["index_flow.pkl"] == []
    np.testing.assert_array_equal(groups[str(t0)]["eval_mask"][:, 0], mask)
    assert indexes["index_eval.pkl"] == [[VAL_LOG_ID, str(t0)]]


@pytest.mark.slow
def test_a_log_that_cannot_be_exported_fails_alone_and_the_command_says_so(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    store = tmp_path / "store"
    preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(store), manifest))
    calibration = manifest.parent / "sensor" / "val" / "log-b" / "calibration"
    for path in calibration.iterdir():
        path.unlink()
    done = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
                           "export-osf", "--data", "synthetic/val", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 1, done.stderr
    assert "1 log(s), 3 sweep(s)" in done.stdout and "failed log-b: " in done.stderr and "egovehicle_SE3_sensor.feather: missing" in done.stderr
    assert "Traceback" not in done.stderr
    assert sorted(path.name for path in (tmp_path / "out" / "val").iterdir()) == [
        "index_eval.pkl", "index_flow.pkl", "index_total.pkl", "log-a.h5"]
    (tmp_path / "file").write_text("")
    unwritable = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
                                 "export-osf", "--data", "synthetic/val", "--out", str(tmp_path / "file" / "out")],
                                capture_output=True, text=True, cwd=REPO)
    assert unwritable.returncode != 0 and "file/out/val: cannot be made" in unwritable.stderr and "Traceback" not in unwritable.stderr
