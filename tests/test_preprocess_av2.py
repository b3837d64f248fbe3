"""The preprocess stage on the real AV2 excerpt, checked point by point against av2 itself."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow.feather as feather
import pytest
import torch
from av2.torch.data_loaders.scene_flow import SceneFlowDataloader
from conftest import REPO_MANIFEST, SAMPLE_ROOT, VAL_LOG, VAL_LOG_ID

from deflow_pipeline.contracts.pairs import LABELS_ONLY, NO_PARTS, PAIRS_SCHEMA_VERSION, iter_pairs, read_index, read_pair
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace


@pytest.fixture(scope="module")
def val_artifact(excerpt_val: Path) -> Path:
    return excerpt_val


@pytest.fixture(scope="module")
def av2_reference():
    """av2's own sweeps, ground decisions and flow labels for the val pair."""
    loader = SceneFlowDataloader(SAMPLE_ROOT.parent, SAMPLE_ROOT.name, "val")
    assert len(loader) == 1
    with torch.no_grad():  # kornia 0.9 breaks av2's loader under autograd (a non-leaf requires_grad)
        sweep0, sweep1, ego1_SE3_ego0, flow = loader[0]
    return sweep0, sweep1, ego1_SE3_ego0, flow


def raw_xyz(timestamp_ns: int) -> np.ndarray:
    table = feather.read_table(VAL_LOG / "sensors" / "lidar" / f"{timestamp_ns}.feather")
    return np.stack([table.column(c).to_numpy() for c in "xyz"], axis=1).astype(np.float64)


def test_matches_av2_flow_labels_and_ground(val_artifact: Path, av2_reference) -> None:
    sweep0, sweep1, ego1_SE3_ego0, flow = av2_reference
    (pair,) = list(iter_pairs(val_artifact / "data" / f"{VAL_LOG_ID}.h5"))
    raw0 = raw_xyz(pair.sweep0.timestamp_ns)
    raw1 = raw_xyz(pair.sweep1.timestamp_ns)
    assert pair.sweep0.num_points_raw == len(raw0) == len(sweep0.lidar.as_tensor())

    # Ground decisions: the kept points are av2's non-ground points, bit for bit by construction (av2's float32
    # city points from kornia, av2's height lookup and comparisons: deflow_pipeline.av2_rigid), threshold ties included.
    for kept_index, raw, sweep in ((pair.pc0_index, raw0, sweep0), (pair.pc1_index, raw1, sweep1)):
        kept = np.zeros(len(raw), dtype=bool)
        kept[kept_index] = True
        av2_non_ground = ~sweep.is_ground.numpy()
        np.testing.assert_array_equal(kept, av2_non_ground)
        assert 0.5 * len(raw) < kept.sum() < len(raw)  # the excerpt has both ground and objects

    # Full flow of every kept point = rigid + residual, against av2's label.
    index = pair.pc0_index
    position_t1 = pair.pc0_ego1_m.astype(np.float64) + pair.labels.flow_residual_m
    full_flow = position_t1 - raw0[index]
    np.testing.assert_allclose(full_flow, flow.flow.numpy()[index], atol=2e-3)
    # Validity and category are decisions on float64 geometry, equal to av2's for every point farther than float64
    # rounding (~1e-13 m) from a cuboid face: no point of the excerpt is that close, so they are equal here.
    np.testing.assert_array_equal(pair.labels.is_valid, flow.is_valid.numpy()[index])
    np.testing.assert_array_equal(pair.labels.category, flow.category_indices.numpy()[index])
    # our float64 labels' dynamic flag (not av2's float32 one, stored apart) may differ at the 0.05 m threshold
    dynamic = np.linalg.norm(pair.labels.flow_residual_m, axis=1) >= 0.05
    assert (dynamic != flow.is_dynamic.numpy()[index]).sum() <= 5
    assert dynamic.sum() > 100 and (pair.labels.category > 0).sum() > 1000  # a scene with moving objects

    # Frames: pc0 is sweep t0 moved by the ego motion, pc1 is sweep t1 unchanged.
    np.testing.assert_allclose(pair.ego1_SE3_ego0, ego1_SE3_ego0.matrix().numpy().reshape(4, 4), atol=2e-3)
    rigid = pair.rigid_flow_m(raw0[index])
    np.testing.assert_allclose(pair.pc0_ego1_m, raw0[index] + rigid, atol=1e-4)
    np.testing.assert_array_equal(pair.pc1_ego1_m, raw1[pair.pc1_index].astype(np.float32))  # stored, not computed


BLOSC2_FILTER_ID = "32026"  # HDF5's registered filter id of Blosc2


def test_file_records_versions_and_provenance(val_artifact: Path) -> None:
    manifest = json.loads((val_artifact / "manifest.json").read_text())
    with h5py.File(val_artifact / "data" / f"{VAL_LOG_ID}.h5", "r") as handle:
        attrs = dict(handle.attrs)
        group_name, last_name = sorted(handle.keys(), key=int)  # a group per sweep
        group_attrs = dict(handle[group_name].attrs)
        assert BLOSC2_FILTER_ID in handle[group_name]["lidar"]._filters  # the default codec: Blosc2 LZ4 (hdf5plugin)
    assert attrs["schema_version"] == PAIRS_SCHEMA_VERSION == manifest["schema_version"]
    assert attrs["log_id"] == VAL_LOG_ID and attrs["split"] == "val" and attrs["city"] == "PIT"
    assert attrs["artifact_id"] == manifest["id"] == val_artifact.name
    assert json.loads(attrs["config"]) == manifest["config"]
    assert json.loads(attrs["code_version"])["package"] == manifest["code_version"]["package"]
    assert attrs["av2_version"] == "0.3.6"
    assert last_name == str(group_attrs["next_timestamp_ns"])
    assert group_attrs["next_timestamp_ns"] > int(group_name)
    assert manifest["stage"] == "preprocess" and manifest["status"] == "complete"
    assert manifest["items"][VAL_LOG_ID]["status"] == "done"
    sizes = {entry["path"]: entry["size_bytes"] for entry in manifest["files"]}
    assert sizes[f"data/{VAL_LOG_ID}.h5"] == (val_artifact / "data" / f"{VAL_LOG_ID}.h5").stat().st_size
    assert "index.parquet" in sizes


def test_index_lists_pairs_without_opening_files(val_artifact: Path) -> None:
    index = read_index(val_artifact)
    (pair,) = list(iter_pairs(val_artifact / "data" / f"{VAL_LOG_ID}.h5"))
    assert len(index) == 1
    row = index.iloc[0]
    assert row["log_id"] == VAL_LOG_ID and row["file"] == f"data/{VAL_LOG_ID}.h5"
    assert (row["timestamp_ns_0"], row["timestamp_ns_1"]) == (pair.sweep0.timestamp_ns, pair.sweep1.timestamp_ns)
    assert row["num_points_0"] == len(pair.pc0_ego1_m) and row["num_points_1"] == len(pair.pc1_ego1_m)


def test_a_reader_gets_the_parts_it_asks_for_and_a_clear_error_for_one_it_did_not(val_artifact: Path) -> None:
    path = val_artifact / "data" / f"{VAL_LOG_ID}.h5"
    (full,) = list(iter_pairs(path))
    (bare,) = list(iter_pairs(path, parts=NO_PARTS))  # inference, self-supervised training
    (labelled,) = list(iter_pairs(path, parts=LABELS_ONLY))  # training
    assert full.labels is not None and full.av2_truth is not None and full.challenge2024 is not None
    assert bare.labels is None and bare.av2_truth is None and bare.challenge2024 is None
    assert labelled.labels is not None and labelled.av2_truth is None and labelled.challenge2024 is None
    np.testing.assert_array_equal(labelled.labels.flow_residual_m, full.labels.flow_residual_m)
    for name in ("pc0_ego0_m", "pc0_ego1_m", "pc1_ego1_m", "pc0_index", "ego1_SE3_ego0", "ego1_SE3_ego0_av2"):
        np.testing.assert_array_equal(getattr(bare, name), getattr(full, name), err_msg=name)  # whatever the parts
    with pytest.raises(PipelineError, match=f"pair {VAL_LOG_ID}/{full.group_name} has no flow labels"):
        bare.require_labels()
    with pytest.raises(PipelineError, match="has no av2 ground truth"):
        labelled.require_av2_truth()
    with pytest.raises(ValueError, match="unknown pair part"):
        read_pair(path, full.group_name, parts={"flow"})  # type: ignore[arg-type]


def test_test_split_has_unlabelled_pairs_with_the_same_points(tmp_path: Path, val_artifact: Path) -> None:
    result = preprocess(PreprocessConfig(dataset="av2-sample", split="test"), Workspace.at(Store(tmp_path), REPO_MANIFEST))
    assert result.status == "complete"
    assert result.artifact_id != val_artifact.name
    (test_pair,) = list(iter_pairs(result.artifact_path / "data" / f"{VAL_LOG_ID}.h5"))
    (val_pair,) = list(iter_pairs(val_artifact / "data" / f"{VAL_LOG_ID}.h5"))
    assert not test_pair.is_labelled and test_pair.labels is None and test_pair.av2_truth is None
    np.testing.assert_array_equal(test_pair.pc0_ego1_m, val_pair.pc0_ego1_m)
    np.testing.assert_array_equal(test_pair.pc1_index, val_pair.pc1_index)
    with h5py.File(result.artifact_path / "data" / f"{VAL_LOG_ID}.h5", "r") as handle:
        group = handle[test_pair.group_name]
        assert "flow" not in group and "flow_av2_moved" not in group and "lidar" in group and "ego_motion_av2" in group


def test_train_split_single_sweep_log_fails_clearly(tmp_path: Path) -> None:
    result = preprocess(PreprocessConfig(dataset="av2-sample", split="train"), Workspace.at(Store(tmp_path), REPO_MANIFEST))
    assert result.status == "failed"
    (error,) = result.failed.values()
    assert "adcf7d18-0510-35b0-a2fa-b4cea13a6d76" in error and "sensors/lidar" in error and "1 sweep" in error
    assert not (result.artifact_path / "data" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76.h5").exists()
    manifest = json.loads((result.artifact_path / "manifest.json").read_text())
    assert manifest["items"]["adcf7d18-0510-35b0-a2fa-b4cea13a6d76"]["error"] == error


def test_a_reader_without_the_codec_plugin_is_told_which_package_to_install(val_artifact: Path) -> None:
    # hdf5plugin hidden and no HDF5 plugin path: as in an environment that has h5py only.
    script = ("import sys; sys.modules['hdf5plugin'] = None\n"
              "from deflow_pipeline.errors import InputError\nfrom deflow_pipeline.contracts.pairs import iter_pairs\n"
              f"try:\n    next(iter_pairs(__import__('pathlib').Path({str(val_artifact / 'data' / f'{VAL_LOG_ID}.h5')!r})))\n"
              "except InputError as error:\n    print(error)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env={**os.environ, "HDF5_PLUGIN_PATH": str(val_artifact / "no-plugins-here")})
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"{VAL_LOG_ID}.h5" in done.stdout and "pip install hdf5plugin" in done.stdout and "Traceback" not in done.stderr
