"""Bad input: each damaged log fails alone with a message naming the log and the file; the others complete."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from click.testing import CliRunner
from conftest import SAMPLE_ROOT, VAL_LOG, DatasetFactory
from tiled import materialize  # bench/tiled.py (pytest puts bench/ on the path)

from deflow_pipeline.cli import main
from deflow_pipeline.contracts.pairs import PAIR_INTERVAL_S, iter_pairs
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


def every_other_sweep_dropped(log_dir: Path) -> str:
    for path in sweeps(log_dir)[1::2]:
        path.unlink()
    kept = sweeps(log_dir)
    return (f"{log_dir / 'sensors' / 'lidar'}: holds 3 sweep(s); a frame pair needs at least 2, consecutive and 0.05 to 0.15 s "
            f"apart (sweeps {kept[0].stem} and {kept[1].stem} are 0.2 s apart, and 1 more such gap(s))")


def not_a_log(log_dir: Path) -> str:
    shutil.rmtree(log_dir)
    log_dir.mkdir()
    (log_dir / "README.txt").write_text("notes, not a log")
    return "not an AV2 log: no sensors/lidar/ folder"


def missing_annotations(log_dir: Path) -> str:
    (log_dir / "annotations.feather").unlink()
    return "annotations.feather: missing"


def conflicting_duplicate_pose(log_dir: Path) -> str:
    poses_path = materialize(log_dir / "city_SE3_egovehicle.feather")
    frame = feather.read_feather(poses_path)
    twin = frame[frame["timestamp_ns"] == int(sweeps(log_dir)[2].stem)].copy()
    twin["tx_m"] += 100.0  # the same time, 100 m elsewhere
    feather.write_feather(pd.concat([frame, twin], ignore_index=True), poses_path)
    return f"city_SE3_egovehicle.feather: two different poses for timestamp {sweeps(log_dir)[2].stem}"


def zero_quaternion(log_dir: Path) -> str:
    poses_path = materialize(log_dir / "city_SE3_egovehicle.feather")
    frame = feather.read_feather(poses_path)
    frame.loc[3, ["qw", "qx", "qy", "qz"]] = 0.0
    feather.write_feather(frame, poses_path)
    return "city_SE3_egovehicle.feather: 1 pose quaternion(s) are not unit rotations"


def far_pose(log_dir: Path) -> str:
    poses_path = materialize(log_dir / "city_SE3_egovehicle.feather")
    frame = feather.read_feather(poses_path)
    frame.loc[2, "tx_m"] = 1e300  # finite in float64, infinite in float32
    feather.write_feather(frame, poses_path)
    return "city_SE3_egovehicle.feather: 1 pose translation(s) beyond 1e+07 m"


def tiny_raster(log_dir: Path) -> str:
    (raster,) = (log_dir / "map").glob("*_ground_height_surface____*.npy")
    raster.unlink()
    np.save(raster, np.zeros((2, 2), dtype=np.float16))
    return f"{raster.name}: gives a ground height for only 0% of a sweep's points (raster 2×2 cells)"


def garbage_sim2(log_dir: Path) -> str:
    (sim2,) = (log_dir / "map").glob("*___img_Sim2_city.json")
    sim2.unlink()
    sim2.write_text("{not json")
    return f"{sim2.name}: not a Sim(2) transform"


def zero_scale_sim2(log_dir: Path) -> str:
    (sim2,) = (log_dir / "map").glob("*___img_Sim2_city.json")
    value = json.loads(sim2.read_text())
    sim2.unlink()
    sim2.write_text(json.dumps({**value, "s": 0}))
    return f"{sim2.name}: not a Sim(2) transform (its scale s must be a finite number > 0, not 0)"


def negative_cuboid(log_dir: Path) -> str:
    path = materialize(log_dir / "annotations.feather")
    frame = feather.read_feather(path)
    frame.loc[0, "length_m"] = -4.0
    feather.write_feather(frame, path)
    return "annotations.feather: 1 cuboid(s) with a size <= 0"


def duplicate_sweep_time(log_dir: Path) -> str:
    first = sweeps(log_dir)[1]
    shutil.copyfile(first, first.with_name(f"0{first.name}"))
    return f"{first.name}: the same timestamp as 0{first.name}"


DAMAGES: dict[str, Callable[[Path], str]] = {
    "conflicting duplicate pose": conflicting_duplicate_pose,
    "all-zero quaternion": zero_quaternion,
    "pose beyond float32": far_pose,
    "2x2 ground raster": tiny_raster,
    "garbage Sim(2) JSON": garbage_sim2,
    "Sim(2) of scale 0": zero_scale_sim2,
    "negative cuboid size": negative_cuboid,
    "duplicate sweep timestamp": duplicate_sweep_time,
    "truncated sweep": truncate_sweep,
    "unreadable sweep": garbage_sweep,
    "sweep with zero points": empty_sweep,
    "lidar timestamp missing from poses": missing_pose,
    "missing ground raster": missing_raster,
    "unreadable ground raster": unreadable_raster,
    "single sweep": single_sweep,
    "every other sweep dropped (issue 45)": every_other_sweep_dropped,
    "folder that is not a log": not_a_log,
    "labelled log without annotations": missing_annotations,
}


@pytest.mark.parametrize("damage", list(DAMAGES), ids=list(DAMAGES))
def test_bad_log_fails_alone_with_a_clear_message(make_dataset: DatasetFactory, tmp_path: Path, damage: str) -> None:
    manifest = make_dataset({GOOD: 3, BAD: 6})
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
    assert len(list(iter_pairs(artifact_dir / "data" / f"{GOOD}.h5"))) == 2
    assert not (artifact_dir / "data" / f"{BAD}.h5").exists()
    assert not list(artifact_dir.rglob("*.tmp-*"))


def test_a_dropped_sweep_splits_the_chain_no_pair_or_window_spans_it_and_the_run_says_so(make_dataset: DatasetFactory,
                                                                                         tmp_path: Path) -> None:
    """Issue 45, item 10: a deleted sweep made a 0.2 s pair labelled as one, and windows spanned the gap."""
    from deflow_pipeline.contracts.pairs import read_index, window_pairs

    manifest = make_dataset({GOOD: 6})
    log_sweeps = sweeps(manifest.parent / "sensor" / "val" / GOOD)
    log_sweeps[2].unlink()
    result = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(tmp_path / "s"), manifest))
    assert result.status == "complete", result.failed
    t = [int(path.stem) for path in log_sweeps]
    details = result.manifest.items[GOOD].details
    assert [(row["timestamp_ns_0"], row["position"]) for row in details["pairs"]] == [(t[0], 0), (t[3], 0), (t[4], 1)]
    assert details["sweep_gaps_split"] == 1 and details["first_sweep_gap"] == f"sweeps {t[1]} and {t[3]} are 0.2 s apart"
    pairs = list(iter_pairs(result.artifact_path / "data" / f"{GOOD}.h5"))
    assert [(p.sweep0.timestamp_ns, p.sweep1.timestamp_ns) for p in pairs] == [(t[0], t[1]), (t[3], t[4]), (t[4], t[5])]
    # A 3-frame window needs one sweep before t0 in its chain: only the pair at t4 has one (t3), none reaches back over the gap.
    assert window_pairs(read_index(result.artifact_path), 3)["timestamp_ns_0"].tolist() == [t[4]]
    assert any(note.startswith("NOTE: 1 pair(s) not made where a log's sweeps are not 0.05 to 0.15 s apart (a dropped sweep), "
                               f"in 1 log(s), first {GOOD}: sweeps {t[1]} and {t[3]} are 0.2 s apart") for note in result.notes), result.notes


def test_every_real_consecutive_sweep_of_the_excerpt_is_well_inside_a_pairs_interval() -> None:
    """The 0.05 to 0.15 s rule is half a period of AV2's 10 Hz lidar either side: the excerpt's annotated sweeps
    (155 intervals a log) and its lidar pairs lie well inside it, and a dropped sweep's 0.2 s outside."""
    intervals_s = [np.diff(np.unique(pd.read_feather(path, columns=["timestamp_ns"])["timestamp_ns"].to_numpy())) / 1e9
                   for path in sorted(SAMPLE_ROOT.glob("sensor/*/*/annotations.feather"))]
    intervals_s += [np.diff(sorted(int(path.stem) for path in folder.glob("*.feather"))) / 1e9
                    for folder in SAMPLE_ROOT.glob("sensor/*/*/sensors/lidar")]
    every = np.concatenate(intervals_s)
    assert every.size >= 300 and PAIR_INTERVAL_S[0] + 0.04 < every.min() and every.max() < PAIR_INTERVAL_S[1] - 0.04
    assert not PAIR_INTERVAL_S[0] <= 0.2 <= PAIR_INTERVAL_S[1]


def test_log_without_calibration_folder_is_fine(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({GOOD: 4})
    log_dir = manifest.parent / "sensor" / "val" / GOOD
    shutil.rmtree(log_dir / "calibration")  # preprocess never needs it (the pseudolabel stage does)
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
    assert first.sweep1.num_points_nonfinite == 3 and second.sweep0.num_points_nonfinite == 3
    assert first.sweep0.num_points_nonfinite == 0
    assert not np.isin(bad_rows, first.pc1_index).any() and not np.isin(bad_rows, second.pc0_index).any()
    assert np.isfinite(second.pc0_ego1_m).all() and np.isfinite(second.labels.flow_residual_m).all()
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
