"""Bad input: each damaged log fails alone with a message naming the log and the file; the others complete."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from click.testing import CliRunner
from conftest import VAL_LOG, DatasetFactory
from excerpt import materialize

from deflow_pipeline.cli import main
from deflow_pipeline.pairs import iter_pairs
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

GOOD, BAD = "log-good", "log-bad"


def sweeps(log_dir: Path) -> list[Path]:
    return sorted((log_dir / "sensors" / "lidar").glob("*.feather"))


def truncate_sweep(log_dir: Path) -> str:
    path = materialize(sweeps(log_dir)[2])
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return f"sensors/lidar/{path.name}"


def garbage_sweep(log_dir: Path) -> str:
    path = sweeps(log_dir)[1]
    path.unlink()
    path.write_bytes(b"this is not a feather file")
    return path.name


def empty_sweep(log_dir: Path) -> str:
    path = sweeps(log_dir)[3]
    table = feather.read_table(path).slice(0, 0)
    path.unlink()
    feather.write_feather(table, path)
    return f"{path.name}: holds no points"


def missing_pose(log_dir: Path) -> str:
    poses_path = materialize(log_dir / "city_SE3_egovehicle.feather")
    missing = int(sweeps(log_dir)[4].stem)
    table = feather.read_table(poses_path)
    keep = pa.compute.not_equal(table.column("timestamp_ns"), missing)
    feather.write_feather(table.filter(keep), poses_path)
    return f"city_SE3_egovehicle.feather: no pose for 1 lidar timestamp(s), first {missing}"


def missing_raster(log_dir: Path) -> str:
    (raster,) = (log_dir / "map").glob("*_ground_height_surface____*.npy")
    raster.unlink()
    return "map: needs exactly one ground-height raster"


def unreadable_raster(log_dir: Path) -> str:
    (raster,) = (log_dir / "map").glob("*_ground_height_surface____*.npy")
    raster.unlink()
    raster.write_bytes(b"\x93NUMPY garbage")
    return f"{raster.name}: unreadable ground-height raster"


def single_sweep(log_dir: Path) -> str:
    for path in sweeps(log_dir)[1:]:
        path.unlink()
    return "sensors/lidar: holds 1 sweep(s); a frame pair needs at least 2"


def not_a_log(log_dir: Path) -> str:
    shutil.rmtree(log_dir)
    log_dir.mkdir()
    (log_dir / "README.txt").write_text("notes, not a log")
    return "not an AV2 log: no sensors/lidar/ folder"


def missing_annotations(log_dir: Path) -> str:
    (log_dir / "annotations.feather").unlink()
    return "annotations.feather: missing"


DAMAGES: dict[str, Callable[[Path], str]] = {
    "truncated sweep": truncate_sweep,
    "unreadable sweep": garbage_sweep,
    "sweep with zero points": empty_sweep,
    "lidar timestamp missing from poses": missing_pose,
    "missing ground raster": missing_raster,
    "unreadable ground raster": unreadable_raster,
    "single sweep": single_sweep,
    "folder that is not a log": not_a_log,
    "labelled log without annotations": missing_annotations,
}


@pytest.mark.parametrize("damage", list(DAMAGES), ids=list(DAMAGES))
def test_bad_log_fails_alone_with_a_clear_message(make_dataset: DatasetFactory, tmp_path: Path, damage: str) -> None:
    manifest = make_dataset({GOOD: 6, BAD: 6})
    expected_message = DAMAGES[damage](manifest.parent / "sensor" / "val" / BAD)

    store = tmp_path / "store"
    result = CliRunner().invoke(
        main, ["--store", str(store), "--data-manifest", str(manifest), "preprocess", "--dataset", "synthetic", "--split", "val"]
    )
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert f"FAILED log {BAD}: " in result.output and expected_message in result.output

    (artifact_dir,) = (store / "preprocess").iterdir()
    manifest_json = json.loads((artifact_dir / "manifest.json").read_text())
    assert manifest_json["status"] == "failed"
    assert manifest_json["items"][GOOD]["status"] == "done"
    assert manifest_json["items"][BAD]["status"] == "failed"
    assert expected_message in manifest_json["items"][BAD]["error"]
    assert len(list(iter_pairs(artifact_dir / "data" / f"{GOOD}.h5"))) == 5
    assert not (artifact_dir / "data" / f"{BAD}.h5").exists()
    assert not list(artifact_dir.rglob("*.tmp-*"))


def test_log_without_calibration_folder_is_fine(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({GOOD: 4})
    log_dir = manifest.parent / "sensor" / "val" / GOOD
    assert (VAL_LOG / "calibration").is_dir() and not (log_dir / "calibration").exists()
    result = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(tmp_path / "s"), manifest))
    assert result.status == "complete" and result.processed == (GOOD,)


def test_nonfinite_points_are_dropped_and_counted(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({GOOD: 3})
    path = materialize(sweeps(manifest.parent / "sensor" / "val" / GOOD)[1])
    frame = feather.read_feather(path)
    bad_rows = np.array([0, 10, 500])
    frame.loc[bad_rows[:2], "x"] = np.float16("nan")
    frame.loc[bad_rows[2], "z"] = np.float16("inf")
    feather.write_feather(frame, path)

    result = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(tmp_path / "s"), manifest))
    assert result.status == "complete"
    first, second = list(iter_pairs(result.artifact_path / "data" / f"{GOOD}.h5"))
    assert first.num_points_nonfinite_1 == 3 and second.num_points_nonfinite_0 == 3
    assert first.num_points_nonfinite_0 == 0
    assert not np.isin(bad_rows, first.pc1_index).any() and not np.isin(bad_rows, second.pc0_index).any()
    assert np.isfinite(second.pc0_ego1_m).all() and np.isfinite(second.flow_residual_m).all()
    assert result.manifest.items[GOOD].details["nonfinite_points_dropped"] == 3

    strict = PreprocessConfig(dataset="synthetic", split="val", nonfinite_points="error")
    result = preprocess(strict, Workspace.at(Store(tmp_path / "s"), manifest))
    assert result.status == "failed"
    assert f"{path.name}: 3 point(s) with NaN/inf coordinates" in result.failed[GOOD]


def test_log_id_that_would_escape_the_output_folder(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    extra = "    logs:\n      val: [log-good, ../../escaped, '.hidden']\n"
    manifest = make_dataset({GOOD: 3}, extra=extra)
    store = tmp_path / "store"
    result = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(store), manifest))
    assert result.status == "failed"
    assert set(result.failed) == {"../../escaped", ".hidden"}
    assert "is not a safe file name" in result.failed["../../escaped"]
    assert result.manifest.items[GOOD].status == "done"
    assert sorted(p.name for p in (result.artifact_path / "data").iterdir()) == [f"{GOOD}.h5"]
    assert not list(tmp_path.rglob("escaped*"))
