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
from deflow_pipeline.errors import InputError
from deflow_pipeline.kernel import RunOptions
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


#: Ours beside theirs, which their loader never reads (it copies named keys): the few points whose ego → lidar → ego
#: trip lands a float16 step off, so that an import gives the original's points back bit for bit.
OURS = {"lidar_ego_rows", "lidar_ego"}


def check_layout(group: dict[str, np.ndarray]) -> None:
    count = len(group["lidar"])
    if OURS & set(group):
        rows, values = group["lidar_ego_rows"], group["lidar_ego"]
        assert rows.dtype == np.int32 and values.dtype == np.float16 and values.shape == (len(rows), 3)
        assert 0 < len(rows) < count / 1000 and np.abs(values[:, 2]).min() < 6.2e-5  # a few, each below float16's normal range
    for key, values in group.items():
        if key in OURS:
            continue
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
        result = export_osf(data, folder, frame)  # type: ignore[arg-type]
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
    assert set(last) - OURS == {"lidar", "ground_mask", "pose", "lidar_id", "lidar_dt"}  # no successor: no flow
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
        # ego_motion is av2's own (float32 city poses, as its labels' rigid part): what its loader gives, exactly.
        np.testing.assert_array_equal(export[t0]["ego_motion"], ego1_SE3_ego0.matrix()[0].numpy())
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
    result = export_osf(resolve_data("av2-sample/test", workspace), tmp_path / "out", "ego", archive)
    logs, _, indexes = read_their_layout(result.split_dir)
    groups = logs[VAL_LOG_ID]
    assert all("flow" not in group for group in groups.values()) and indexes["index_flow.pkl"] == []
    np.testing.assert_array_equal(groups[str(t0)]["eval_mask"][:, 0], mask)
    assert indexes["index_eval.pkl"] == [[VAL_LOG_ID, str(t0)]]


@pytest.mark.slow
def test_a_log_that_cannot_be_exported_fails_alone_and_the_command_says_so(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    store = tmp_path / "store"
    calibration = manifest.parent / "sensor" / "val" / "log-b" / "calibration"
    for path in calibration.iterdir():  # the store then holds no lidar mounting of log-b: no up_lidar frame for it
        path.unlink()
    preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(store), manifest))
    done = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
                           "export-osf", "--data", "synthetic/val", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 1, done.stderr
    assert "1 log(s), 3 sweep(s)" in done.stdout and "failed log-b: " in done.stderr and "holds no lidar mounting" in done.stderr
    assert "Traceback" not in done.stderr
    assert sorted(path.name for path in (tmp_path / "out" / "val").iterdir()) == [
        "index_eval.pkl", "index_flow.pkl", "index_total.pkl", "log-a.h5"]
    (tmp_path / "file").write_text("")
    unwritable = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
                                 "export-osf", "--data", "synthetic/val", "--out", str(tmp_path / "file" / "out")],
                                capture_output=True, text=True, cwd=REPO)
    assert unwritable.returncode != 0 and "file/out/val: cannot be made" in unwritable.stderr and "Traceback" not in unwritable.stderr


def _osf_manifest(tmp_path: Path, root: Path, extra: str = "") -> Path:
    """The repository's datasets, and ``osf``: an osf-h5 dataset at ``root`` (``<root>/val/<log_id>.h5``)."""
    import yaml

    document = yaml.safe_load(REPO_MANIFEST.read_text())
    for entry in document["datasets"].values():
        if "root" in entry:
            entry["root"] = str((REPO_MANIFEST.parent / entry["root"]).resolve())
    document["datasets"]["osf"] = {"kind": "osf-h5", "root": str(root), "splits": ["val"], **yaml.safe_load(extra or "{}")}
    path = tmp_path / "data_manifest.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


@pytest.mark.parametrize("frame", ["ego", "up_lidar"])
def test_an_export_imports_as_the_same_pairs_and_the_baseline_scores_as_on_the_original_in_both_frames(
        frame: str, exported: dict[str, Path], excerpt_store: Path, tmp_path: Path) -> None:
    """The default round trip (up_lidar) once changed the ground truth: its import subtracted an ego-frame rigid motion
    from lidar-frame points (309,396 evaluated points instead of 308,371, the baseline's static EPE 0.0078 instead of
    0). The export writes the lidar's mounting, and the import takes the points back into the ego frame with it."""
    from deflow_pipeline.contracts.pairs import iter_pairs
    from deflow_pipeline.stages import evaluate
    from deflow_pipeline.stages.eval import EvalConfig
    from deflow_pipeline.stages.infer import InferConfig, infer

    cpu = RunOptions(device="cpu")
    original_ws = Workspace.at(Store(tmp_path / "original"), REPO_MANIFEST)
    original = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), original_ws)
    with h5py.File(next(exported[frame].glob("*.h5")), "r") as handle:  # the mounting, an attribute their reader ignores
        np.testing.assert_array_equal(handle.attrs["ego_SE3_up_lidar"], ego_SE3_sensor(VAL_LOG, "up_lidar", "the test").as_matrix())
    workspace = Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, exported[frame].parent))
    imported = preprocess(PreprocessConfig(dataset="osf", split="val"), workspace)
    assert imported.status == "complete", imported.failed
    record = imported.manifest.items[VAL_LOG_ID].details
    assert record["points_frame"] == "ego" and record["file_points_frame"] == frame and "pose_convention_points" not in record
    assert record["imported"].startswith("labels: the file's, not re-derived")
    (ours,) = iter_pairs(original.artifact_path / "data" / f"{VAL_LOG_ID}.h5")
    (theirs,) = iter_pairs(imported.artifact_path / "data" / f"{VAL_LOG_ID}.h5")
    # Points, rows and poses as the original store holds them (the ego-frame export's float32 is float16 exactly).
    for sweep in ("sweep0", "sweep1"):
        a, b = getattr(ours, sweep), getattr(theirs, sweep)
        assert b.points_m.dtype == np.float16 and a.points_m.tobytes() == b.points_m.tobytes()
        assert np.array_equal(a.row_index, b.row_index) and a.num_points_raw == b.num_points_raw
        np.testing.assert_allclose(b.city_SE3_ego, a.city_SE3_ego, rtol=0, atol=1e-3)  # their pose is float32
    # av2's convention exactly: the file's ego motion is av2's, its flow av2's labels; our labels within av2's rounding.
    assert np.array_equal(theirs.ego1_SE3_ego0_av2, ours.ego1_SE3_ego0_av2)
    assert theirs.av2_truth is not None and ours.av2_truth is not None and theirs.labels is not None and ours.labels is not None
    assert np.array_equal(theirs.av2_truth.flow_m, ours.av2_truth.flow_m)
    assert np.array_equal(theirs.av2_truth.is_dynamic, ours.av2_truth.is_dynamic)
    for name in ("is_valid", "category", "instance_id"):
        assert np.array_equal(getattr(theirs.labels, name), getattr(ours.labels, name)), name
    np.testing.assert_allclose(theirs.labels.flow_residual_m, ours.labels.flow_residual_m, rtol=0, atol=2e-3)

    # The ego-motion baseline: inferred and evaluated from the import, av2's metrics equal the original's.
    scores = {}
    for name, ws, data in (("original", original_ws, "av2-sample/val"), ("imported", workspace, "osf/val")):
        assert infer(InferConfig(data=data, checkpoint="ego-motion"), ws, cpu).status == "complete"
        result = evaluate(EvalConfig(data=data, subset="all", bev_pairs=0), ws, cpu)  # type: ignore[arg-type]
        assert result.status == "complete", result.failed
        scores[name] = result.details["summary"].runs[0].official
        report = (result.artifact_path / "report.md").read_text()
        assert ("Data imported from the authors' per-log files (1 log(s), points frame ego): labels: the file's, not "
                "re-derived" in report) == (name == "imported")
    assert scores["imported"] == scores["original"] and len(scores["original"]) > 10
    assert scores["imported"]["EPE/Background/Static"] <= 1e-6  # the baseline is the truth's rigid flow


def test_the_points_frame_is_the_files_or_declared_and_empty_groups_are_skipped(exported: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "theirs"
    shutil.copytree(exported["up_lidar"], root / "val")
    (path,) = sorted((root / "val").glob("*.h5"))
    with h5py.File(path, "r+") as handle:
        del handle.attrs["ego_SE3_up_lidar"]  # as their writer's files: no mounting
        first, last = sorted(int(name) for name in handle)
        step = last - first
        # Their writer leaves an empty group after a sweep of < 256 points; here one inside the log and one at its end,
        # the log's two sweeps again after the gap: two chains of one pair each.
        handle.create_group(str(last + step))
        for k, source in ((2, first), (3, last)):
            handle.copy(handle[str(source)], str(last + k * step))
        handle.create_group(str(last + 4 * step))
        lidar, ground = (handle[str(last)][key][()] for key in ("lidar", "ground_mask"))
    workspace = Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root))
    run = preprocess(PreprocessConfig(dataset="osf", split="val"), workspace)
    assert run.status == "complete", run.failed
    details = run.manifest.items[VAL_LOG_ID].details
    assert details["points_frame"] == "up_lidar" and details["empty_groups_skipped"] == 2 and details["num_pairs"] == 2
    # Without the mounting the labels keep the file's pose convention, and the run says by how much in one line.
    from deflow_pipeline.labelling.osf_pairs import pose_convention_note

    note = pose_convention_note([details])
    assert note is not None and note.startswith("labels carry the files' pose convention (ego poses applied to lidar-frame")
    assert "av2_root in the data manifest" in note and f"NOTE: {note}" in run.notes
    # A pair never spans the gap, and each chain's windows start at its first sweep.
    assert [(row["timestamp_ns_0"], row["position"]) for row in details["pairs"]] == [(first, 0), (last + 2 * step, 0)]
    from deflow_pipeline.contracts.pairs import iter_pairs

    pair, _ = iter_pairs(run.artifact_path / "data" / f"{VAL_LOG_ID}.h5")
    assert pair.sweep1.points_m.dtype == np.float32 and np.array_equal(pair.sweep1.points_m, lidar[~ground])
    # Inference from it: the data's frame is the import's, and the full flow covers every row of their lidar array.
    from deflow_pipeline.contracts.predictions import open_predictions_file, read_prediction
    from deflow_pipeline.references import UP_LIDAR_IN_EGO_M, data_points_frame, points_offset_m, resolve_data
    from deflow_pipeline.stages.infer import InferConfig, infer

    assert data_points_frame(resolve_data("osf/val", workspace)) == "up_lidar"
    assert points_offset_m("up_lidar", "up_lidar") == points_offset_m("ego", "ego") == (0.0, 0.0, 0.0)
    assert points_offset_m("up_lidar", "ego") == UP_LIDAR_IN_EGO_M == tuple(-v for v in points_offset_m("ego", "up_lidar"))
    predicted = infer(InferConfig(data="osf/val", checkpoint="ego-motion"), workspace, RunOptions(device="cpu"))
    assert predicted.status == "complete", predicted.failed
    predictions = predicted.artifact_path / "data" / f"{VAL_LOG_ID}.h5"
    with open_predictions_file(predictions) as handle:
        prediction = read_prediction(predictions, pair.group_name, handle, full_flow=True)
    with h5py.File(path, "r") as handle:
        assert prediction.full_flow_m is not None and len(prediction.full_flow_m) == len(handle[str(pair.sweep0.timestamp_ns)]["lidar"])
    # The note's offset is what the baseline's static EPE takes on (it is 0 in the ego frame), and eval says it too.
    from deflow_pipeline.stages import evaluate
    from deflow_pipeline.stages.eval import EvalConfig

    scored = evaluate(EvalConfig(data="osf/val", subset="all", bev_pairs=0), workspace, RunOptions(device="cpu"))  # type: ignore[arg-type]
    static_epe_m = scored.details["summary"].runs[0].official["EPE/Background/Static"]
    stated_m = float(note.split("takes on about ")[1].split(" mm")[0]) / 1000
    assert static_epe_m > 0.004 and abs(stated_m - static_epe_m) < 0.1 * static_epe_m, (stated_m, static_epe_m)
    assert f"NOTE: the data's {note}" in scored.notes and f"Its {note}." in (scored.artifact_path / "report.md").read_text()
    # A file that does not say its frame: the manifest must declare it, and a declaration cannot contradict a file.
    contradicting = Workspace.at(Store(tmp_path / "other"), _osf_manifest(tmp_path, root, "points_frame: ego"))
    refused = preprocess(PreprocessConfig(dataset="osf", split="val"), contradicting)
    assert "says its points are in the up_lidar frame, the data manifest declares ego" in refused.failed[VAL_LOG_ID]
    with h5py.File(path, "r+") as handle:
        del handle.attrs["points_frame"]
    failed = preprocess(PreprocessConfig(dataset="osf", split="val"), workspace, RunOptions(force=True))
    assert "does not say the frame of its points: declare `points_frame: up_lidar`" in failed.failed[VAL_LOG_ID]
    declared = Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root, "points_frame: up_lidar"))
    again = preprocess(PreprocessConfig(dataset="osf", split="val"), declared)
    assert again.status == "complete" and again.artifact_id != run.artifact_id  # the declaration is part of the id
    # Their file with the AV2 root declared: the calibration gives the mounting, the points are the original's again.
    calibrated = Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root, f"{{points_frame: up_lidar, av2_root: {DATA_ROOT / 'av2-sample'}}}"))
    exact = preprocess(PreprocessConfig(dataset="osf", split="val"), calibrated)
    assert exact.status == "complete", exact.failed
    assert exact.artifact_id not in (run.artifact_id, again.artifact_id) and "pose_convention_points" not in exact.manifest.items[VAL_LOG_ID].details
    assert exact.manifest.items[VAL_LOG_ID].details["points_frame"] == "ego"
    original = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(tmp_path / "original"), REPO_MANIFEST))
    (ours,) = iter_pairs(original.artifact_path / "data" / f"{VAL_LOG_ID}.h5")
    first_pair = next(iter_pairs(exact.artifact_path / "data" / f"{VAL_LOG_ID}.h5"))
    assert first_pair.sweep0.points_m.dtype == np.float16 and first_pair.sweep0.points_m.tobytes() == ours.sweep0.points_m.tobytes()


@pytest.mark.parametrize("mounting", [np.eye(3), np.full((4, 4), np.nan), np.diag([2.0, 1, 1, 1]), np.array([b"a"] * 16).reshape(4, 4)])
def test_a_mounting_that_is_no_rigid_transform_is_refused_naming_the_file(mounting: np.ndarray, exported: dict[str, Path],
                                                                          tmp_path: Path) -> None:
    import shutil

    shutil.copytree(exported["up_lidar"], tmp_path / "theirs" / "val")
    (path,) = sorted((tmp_path / "theirs" / "val").glob("*.h5"))
    with h5py.File(path, "r+") as handle:
        handle.attrs["ego_SE3_up_lidar"] = mounting
    run = preprocess(PreprocessConfig(dataset="osf", split="val"),
                     Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, tmp_path / "theirs")))
    assert f"{path}: attribute ego_SE3_up_lidar is not a lidar's mounting" in run.failed[VAL_LOG_ID]


def test_their_file_with_a_link_to_another_file_is_refused_before_it_is_read(exported: dict[str, Path], tmp_path: Path) -> None:
    """A file from elsewhere that reads its lidar from a third file through an external link: refused, one line."""
    import shutil

    root = tmp_path / "theirs"
    shutil.copytree(exported["up_lidar"], root / "val")
    (path,) = sorted((root / "val").glob("*.h5"))
    with h5py.File(path, "r+") as handle:
        first = sorted(handle, key=int)[0]
        with h5py.File(tmp_path / "third.h5", "w") as third:
            third.create_dataset("lidar", data=handle[first]["lidar"][()])
        del handle[first]["lidar"]
        handle[first]["lidar"] = h5py.ExternalLink(str(tmp_path / "third.h5"), "/lidar")
    workspace = Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root))
    run = preprocess(PreprocessConfig(dataset="osf", split="val"), workspace)
    assert run.status == "failed" and f"/{first}/lidar is an external link to {tmp_path / 'third.h5'}:/lidar" in run.failed[VAL_LOG_ID]


def _replace(group: h5py.Group, key: str, **dataset: Any) -> None:
    del group[key]
    group.create_dataset(key, **dataset)


def _shuffled_name(handle: h5py.File, first: str, name: str) -> None:
    handle.move(first, name)


#: Issue 45 (items 3, 7, 8, 9, 13): hostile files of the authors' layout, each refused in one line naming file and sweep
#: (or group), before anything large is allocated. Each: what it does to the first sweep's group, and what the error says.
HOSTILE = {
    "a lidar declared 400M x 3, never written": (lambda h, g: _replace(g, "lidar", shape=(400_000_000, 3), dtype="f4", chunks=(8192, 3),
                                                                        compression="gzip"), "declares shape (400000000, 3)"),
    "lidar as a group": (lambda h, g: (g.__delitem__("lidar"), g.create_group("lidar")), "'lidar' is a group, not an array"),
    "lidar as strings": (lambda h, g: _replace(g, "lidar", data=np.array([[b"x"] * 3] * len(g["pose"]))), "expected floating-point numbers"),
    "lidar in int64 millimetres": (lambda h, g: _replace(g, "lidar", data=(g["lidar"][()] * 1000).astype(np.int64)),
                                   "'lidar' holds int64 values, expected floating-point numbers"),
    "a compound flow": (lambda h, g: _replace(g, "flow", data=np.zeros(len(g["flow"]), dtype=[("x", "f4"), ("y", "f4")])),
                        "'flow' holds"),
    "flow of 4 columns": (lambda h, g: _replace(g, "flow", data=np.zeros((len(g["flow"]), 4), np.float32)), "flow is ("),
    "flow with NaN": (lambda h, g: _replace(g, "flow", data=np.full(g["flow"].shape, np.nan, np.float32)), "with NaN/inf"),
    "category 200": (lambda h, g: _replace(g, "flow_category_indices", data=np.full(len(g["flow"]), 200, np.uint8)),
                     "holds category 200; av2 has 31"),
    "instance ids of 1e9": (lambda h, g: _replace(g, "flow_instance_id", data=np.full(len(g["flow"]), 10**9, np.int64)),
                            "past int16's 32767"),
    "a ground mask of 2s": (lambda h, g: _replace(g, "ground_mask", data=np.full(g["ground_mask"].shape, 2, np.uint8)),
                            "values other than 0 and 1"),
    "a non-rigid ego motion": (lambda h, g: _replace(g, "ego_motion", data=g["ego_motion"][()] * np.diag([3, 3, 3, 1]).astype(np.float32)),
                               "ego_motion is no rigid transform, or not the one its poses make"),
    "an ego motion its poses do not make": (lambda h, g: _replace(g, "ego_motion", data=np.eye(4, dtype=np.float32) + np.pad(
        np.full((3, 1), 5.0, np.float32), ((0, 1), (3, 0)))), "not the one its poses make"),
    "a pose 3e38 m away": (lambda h, g: _replace(g, "pose", data=np.eye(4) + np.pad(np.full((3, 1), 3e38), ((0, 1), (3, 0)))),
                           "pose is no rigid transform"),
    "a sweep of no point": (lambda h, g: [_replace(g, key, data=g[key][()][:0]) for key in ("lidar", "ground_mask")], "has no point"),
}
NAMES = {"superscript digits": "1²", "Arabic-Indic digits": "١١١", "a leading zero": "0315966264259925000",
         "25 digits": "3" * 25}


@pytest.mark.parametrize("case", [*HOSTILE, *NAMES])
def test_a_hostile_file_of_their_layout_is_refused_in_one_line_naming_file_and_sweep(case: str, exported: dict[str, Path],
                                                                                     tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "theirs"
    shutil.copytree(exported["ego"], root / "val")
    (path,) = sorted((root / "val").glob("*.h5"))
    with h5py.File(path, "r+") as handle:
        first = sorted(handle, key=int)[0]
        if case in NAMES:
            _shuffled_name(handle, first, NAMES[case])
            expected = [f"['{NAMES[case]}'] are not timestamps"]
        else:
            change, said = HOSTILE[case]
            change(handle, handle[first])
            expected = [f"sweep {first}", said]
    run = preprocess(PreprocessConfig(dataset="osf", split="val"), Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root)))
    message = run.failed.get(VAL_LOG_ID, "")
    assert run.status == "failed" and f"{path}: " in message and all(part in message for part in expected), message
    assert "\n" not in message and "Traceback" not in message


def test_an_export_never_overwrites_what_it_did_not_write_and_cleans_what_a_killed_one_left(excerpt_store: Path, tmp_path: Path) -> None:
    """Issue 45, items 4, 11 and 18: `export-osf --out DIR` overwrote a same-named file of theirs and rewrote the index
    files with our logs alone; a mask archive covering none of the pairs exported "successfully"; a killed export's
    temporary stayed; a byte-string points_frame attribute (as C tools write it) was not read."""
    import zipfile

    import pandas as pd

    from deflow_pipeline.labelling.osf_pairs import file_points_frame
    from deflow_pipeline.store.files import HOST

    data = resolve_data("av2-sample/val", Workspace.at(Store(excerpt_store), REPO_MANIFEST))
    out = tmp_path / "out"
    (out / "val").mkdir(parents=True)
    (out / "val" / "other-log.h5").write_bytes(b"their file")
    with pytest.raises(InputError, match="other-log.h5: is not what an export of this split writes"):
        export_osf(data, out, "ego")
    (out / "val" / "other-log.h5").unlink()
    with h5py.File(out / "val" / f"{VAL_LOG_ID}.h5", "w") as handle:  # theirs, under our log's name
        handle.attrs["points_frame"] = np.bytes_(b"up_lidar")
    assert file_points_frame(out / "val" / f"{VAL_LOG_ID}.h5", None) == "up_lidar"
    with pytest.raises(InputError, match=f"{VAL_LOG_ID}.h5: is not what an export"):
        export_osf(data, out, "ego")
    assert sorted(path.name for path in (out / "val").iterdir()) == [f"{VAL_LOG_ID}.h5"]  # nothing written
    (out / "val" / f"{VAL_LOG_ID}.h5").unlink()
    assert export_osf(data, out, "ego").logs == (VAL_LOG_ID,)
    stale = out / "val" / f".{VAL_LOG_ID}.h5.tmp-deadbeef-2147483647@{HOST}"  # its writer gone
    stale.write_bytes(b"half a file")
    assert export_osf(data, out, "ego").logs == (VAL_LOG_ID,) and not stale.exists()  # our own files: written again
    archive = tmp_path / "masks.zip"
    with zipfile.ZipFile(archive, "w") as handle:
        pd.DataFrame({"mask": np.ones(10, bool)}).to_feather(tmp_path / "mask.feather")
        handle.write(tmp_path / "mask.feather", f"{VAL_LOG_ID}/123.feather")
    with pytest.raises(InputError, match="covers none of the 1 pairs"):
        export_osf(data, tmp_path / "elsewhere", "ego", archive)


@pytest.mark.parametrize(("member", "rows", "said"), [
    ("a.feather", 10, "member 'a.feather' is not <log_id>/<timestamp_ns>.feather"),
    (f"{VAL_LOG_ID}/notanumber.feather", 10, "notanumber.feather' is not <log_id>/<timestamp_ns>.feather"),
    (f"{VAL_LOG_ID}/{{t0}}.feather", 10, "has 10 rows, the sweep"),
])
def test_a_hostile_mask_archive_is_one_line_naming_archive_and_member(member: str, rows: int, said: str, excerpt_store: Path,
                                                                       tmp_path: Path) -> None:
    """Issue 45, item 12: export-osf with hostile mask archives ended in raw tracebacks."""
    import zipfile

    import pandas as pd

    data = resolve_data("av2-sample/val", Workspace.at(Store(excerpt_store), REPO_MANIFEST))
    t0 = data.manifest.items[VAL_LOG_ID].details["pairs"][0]["timestamp_ns_0"]
    archive = tmp_path / "masks.zip"
    pd.DataFrame({"mask": np.ones(rows, bool)}).to_feather(tmp_path / "mask.feather")
    with zipfile.ZipFile(archive, "w") as handle:
        handle.write(tmp_path / "mask.feather", member.format(t0=t0))
    try:
        result = export_osf(data, tmp_path / "out", "ego", archive)
        message = result.failed.get(VAL_LOG_ID, "")
    except InputError as error:
        message = str(error)
    assert message.startswith(f"{archive}: ") and said in message and "\n" not in message, message


def _move(handle: h5py.File, name: str, timestamp_ns: int) -> None:
    handle.move(name, str(timestamp_ns))


#: Issue 45 (items 10, 16): a file of theirs that makes no pair fails alone, saying why as the AV2 path does.
NO_PAIR = {
    "no group": (lambda h, first, last: [h.__delitem__(name) for name in (first, last)],
                 "holds 0 sweep(s) with points (0 empty group(s) skipped); a frame pair needs at least 2"),
    "every group empty": (lambda h, first, last: [(h.__delitem__(name), h.create_group(name)) for name in (first, last)],
                          "holds 0 sweep(s) with points (2 empty group(s) skipped)"),
    "one sweep": (lambda h, first, last: h.__delitem__(last), "holds 1 sweep(s) with points"),
    "sweeps 1 s apart": (lambda h, first, last: _move(h, last, int(first) + 10**9), "are 1 s apart"),
    "sweeps 1 ns apart": (lambda h, first, last: _move(h, last, int(first) + 1), "are 1e-09 s apart"),
}


@pytest.mark.parametrize("case", list(NO_PAIR))
def test_their_file_that_makes_no_pair_fails_alone_saying_why(case: str, exported: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "theirs"
    shutil.copytree(exported["ego"], root / "val")
    (path,) = sorted((root / "val").glob("*.h5"))
    shutil.copy(path, root / "val" / "a-good-log.h5")
    with h5py.File(path, "r+") as handle:
        first, last = sorted(handle, key=int)
        change, said = NO_PAIR[case]
        change(handle, first, last)
    run = preprocess(PreprocessConfig(dataset="osf", split="val"), Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root)))
    message = run.failed.get(VAL_LOG_ID, "")
    assert run.status == "failed" and message.startswith(f"log {VAL_LOG_ID}: {path}: ") and said in message, message
    assert "a frame pair needs at least 2, consecutive and 0.05 to 0.15 s apart" in message
    assert run.processed == ("a-good-log",) and run.manifest.items["a-good-log"].details["num_pairs"] == 1


def test_an_import_checks_the_room_its_sweeps_declare_not_the_files_compressed_size(exported: dict[str, Path], tmp_path: Path,
                                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 45, item 15: a small compressed file holding many times its size met a full disk in HDF5's own error."""
    import shutil

    import deflow_pipeline.store.files as store_files
    from deflow_pipeline.labelling.osf_pairs import declared_bytes
    from deflow_pipeline.store import FREE_SPACE_MARGIN_BYTES

    root = tmp_path / "theirs"
    shutil.copytree(exported["ego"], root / "val")
    (path,) = sorted((root / "val").glob("*.h5"))
    plain = declared_bytes(path)
    with h5py.File(path, "r+") as handle:
        replaced = sum(handle[name]["lidar_dt"].nbytes for name in handle)
        for name in handle:  # per-point time offsets of 8M points a sweep, all zeros: a few kB compressed
            _replace(handle[name], "lidar_dt", shape=(8_000_000,), dtype="f4", chunks=(1 << 20,), compression="gzip", fillvalue=0.0)
    size = path.stat().st_size
    assert declared_bytes(path) == plain - replaced + 2 * 8_000_000 * 4 and size < declared_bytes(path) / 10
    free = 2 * size + FREE_SPACE_MARGIN_BYTES + (8 << 20)  # room for twice the file, not for what it declares
    monkeypatch.setattr(store_files.shutil, "disk_usage", lambda _: shutil._ntuple_diskusage(1 << 40, (1 << 40) - free, free))  # type: ignore[attr-defined]
    run = preprocess(PreprocessConfig(dataset="osf", split="val"), Workspace.at(Store(tmp_path / "store"), _osf_manifest(tmp_path, root)))
    message = run.failed.get(VAL_LOG_ID, "")
    assert "no space left on the device of" in message and f"while writing {run.artifact_path / 'data' / VAL_LOG_ID}.h5" in message, message
    assert f"about {(declared_bytes(path) + FREE_SPACE_MARGIN_BYTES) / 2**20:.1f} MiB needed" in message
    assert not list(run.artifact_path.rglob("*.tmp-*")) and not (run.artifact_path / "data" / f"{VAL_LOG_ID}.h5").exists()
