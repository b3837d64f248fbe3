"""The per-sweep store: each sweep once, read as the schema-4 pairs were (bit for bit) and as N-frame windows."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from scipy.spatial.transform import Rotation

from deflow_pipeline.contracts.pairs import (
    FramePair,
    SweepRecord,
    SweepTruth,
    iter_pairs,
    read_index,
    read_window,
    window_pairs,
    write_log_pairs,
)
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "schema4_pairs.npz"  # see tests/fixtures/README.md
#: The fixture's synthetic dataset (tests/fixtures/README.md): regenerated here for the raw-data comparison.
FIXTURE_SYNTH = {"seed": 5, "logs": {"val": 2, "test": 1}, "sweeps_per_log": 3, "num_moving_agents": 4, "num_parked_vehicles": 2,
                 "num_structures": 4, "lidar": {"num_beams": 16, "azimuth_steps": 180}}
PAIR_FIELDS = ("pc0_ego0_m", "pc0_ego1_m", "pc1_ego1_m", "pc0_index", "pc1_index", "ego1_SE3_ego0", "ego1_SE3_ego0_av2")


def fixture_logs() -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``{"<dataset>/<split>/<log_id>": {"<t0>" or "pose": {field: array}}}`` from the schema-4 fixture."""
    logs: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    with np.load(FIXTURE) as content:
        for key in content.files:
            dataset, split, log_id, group, field = key.split("/")
            logs.setdefault(f"{dataset}/{split}/{log_id}", {}).setdefault(group, {})[field] = content[key]
    return logs


def expected_arrays(pair: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {name: value for name, value in pair.items() if name != "attrs"}


def arrays_of(pair: FramePair) -> dict[str, np.ndarray]:
    """Every array a pair read gives, named as in the fixture."""
    arrays = {name: getattr(pair, name) for name in PAIR_FIELDS}
    if pair.labels is not None:
        arrays |= {"labels.flow_residual_m": pair.labels.flow_residual_m, "labels.is_valid": pair.labels.is_valid,
                   "labels.category": pair.labels.category}
        truth = pair.require_av2_truth()
        arrays |= {"av2_truth.flow_m": truth.flow_m, "av2_truth.is_dynamic": truth.is_dynamic}
        arrays |= {f"challenge2024.{name}": value for name, value in pair.require_challenge2024().arrays().items()}
    return arrays


def attrs_of(pair: FramePair) -> list[int]:
    return [pair.sweep0.timestamp_ns, pair.sweep1.timestamp_ns, pair.sweep0.num_points_raw, pair.sweep1.num_points_raw,
            pair.sweep0.num_points_nonfinite, pair.sweep1.num_points_nonfinite]


def _whole(timestamp_ns: int, points: np.ndarray, rows: np.ndarray, num_rows: int, nonfinite: int, pose: np.ndarray,
           extra: tuple[np.ndarray, np.ndarray] | None = None) -> SweepRecord:
    """A whole sweep around the points schema 4 kept: the other rows ground at the origin (the 2024 point set's extra
    rows at their stored places), the first ``nonfinite`` of the rest NaN."""
    lidar = np.zeros((num_rows, 3), np.float16)
    ground = np.ones(num_rows, bool)
    lidar[rows], ground[rows] = points, False
    taken = set(rows.tolist())
    if extra is not None:
        lidar[extra[1]] = extra[0]
        taken |= set(extra[1].tolist())
    others = [row for row in range(num_rows) if row not in taken][:nonfinite]
    lidar[others], ground[others] = np.nan, False
    return SweepRecord(timestamp_ns, lidar, ground, pose)


def pairs_from_fixture(log_id: str, groups: dict[str, dict[str, np.ndarray]]) -> list[FramePair]:
    """The fixture's pairs of one log as records, whole sweeps built around what schema 4 stored (pc1 as float16:
    lossless) and every row's labels holding the stored ones at their rows (av2's flow as its float16 values)."""
    poses = groups["pose"]
    pairs = []
    for t0 in sorted((g for g in groups if g != "pose"), key=int):
        a = groups[t0]
        stamp0, stamp1, raw0, raw1, nonfinite0, nonfinite1 = (int(v) for v in a["attrs"])
        pc1_half = a["pc1_ego1_m"].astype(np.float16)
        assert np.array_equal(pc1_half.astype(np.float32), a["pc1_ego1_m"])  # pc1 was the sweep file's float16 values
        truth = None
        rows0 = a["pc0_index"]
        extra = (a["challenge2024.extra_ego0"], a["challenge2024.extra_index"]) if "labels.flow_residual_m" in a else None
        sweep0 = _whole(stamp0, a["pc0_ego0_m"], rows0, raw0, nonfinite0, poses[str(stamp0)], extra)
        if extra is not None:
            def every(values: np.ndarray, at_extra: np.ndarray, fill: object = 0, raw0: int = raw0, rows0: np.ndarray = rows0,
                      extra_rows: np.ndarray = extra[1]) -> np.ndarray:
                full = np.full((raw0, *values.shape[1:]), fill, dtype=values.dtype)
                full[rows0], full[extra_rows] = values, at_extra
                return full

            g24 = sweep0.ground_mask.copy()
            g24[rows0], g24[extra[1]] = a["challenge2024.pc0_is_ground"], False
            dynamic = np.zeros(raw0, bool)
            dynamic[rows0] = a["av2_truth.is_dynamic"]
            truth = SweepTruth(every(a["labels.flow_residual_m"], a["challenge2024.extra_flow"]),
                               every(a["labels.is_valid"], a["challenge2024.extra_flow_is_valid"], True),
                               every(a["labels.category"], a["challenge2024.extra_flow_category"]),
                               np.zeros(raw0, np.int16), g24, rows0.astype(np.int32), a["av2_truth.flow_m"].astype(np.float32), dynamic)
        pairs.append(FramePair(
            log_id=log_id,
            sweep0=sweep0,
            sweep1=_whole(stamp1, pc1_half, a["pc1_index"], raw1, nonfinite1, poses[str(stamp1)]),
            ego1_SE3_ego0=a["ego1_SE3_ego0"], ego1_SE3_ego0_av2=a["ego1_SE3_ego0_av2"], sweep_truth=truth,
        ))
    return pairs


def test_every_pair_reads_back_bit_for_bit_as_the_schema_4_reader_gave_it(tmp_path: Path) -> None:
    """Bit-exact on any CPU by construction: the store copies arrays, the one computed array (pc0 moved into the ego
    frame of t1) is element-by-element float64 arithmetic, which IEEE fixes (``pairs.moved_points``), and av2's flow
    of the kept rows is stored as it is here (av2's rigid flow, computed by the reader, fills only other rows)."""
    compared = 0
    for name, groups in fixture_logs().items():
        log_id = name.split("/")[-1]
        written = pairs_from_fixture(log_id, groups)
        path = tmp_path / f"{log_id}.h5"
        rows = write_log_pairs(path, {"log_id": log_id}, written)
        assert [row["position"] for row in rows] == list(range(len(written)))
        read = list(iter_pairs(path))
        assert [pair.group_name for pair in read] == sorted((g for g in groups if g != "pose"), key=int)
        for pair in read:
            expected = groups[pair.group_name]
            assert attrs_of(pair) == expected["attrs"].tolist()
            actual = arrays_of(pair)
            assert sorted(actual) == sorted(expected_arrays(expected)), name
            for field, value in expected_arrays(expected).items():
                assert actual[field].dtype == value.dtype and actual[field].shape == value.shape, (name, field)
                assert actual[field].tobytes() == value.tobytes(), (name, pair.group_name, field)
                compared += 1
    assert compared == 7 * 7 + 5 * 11  # 7 pairs with 7 point and pose arrays; 5 labelled, with 11 label arrays


def _synth_workspace(tmp_path: Path) -> Workspace:
    manifest = yaml.safe_load((REPO / "data_manifest.yaml").read_text())
    manifest["datasets"]["fixture-synth"] = {"kind": "synthetic", "generator": FIXTURE_SYNTH}
    for entry in manifest["datasets"].values():
        if "root" in entry:
            entry["root"] = str((REPO / entry["root"]).resolve())
    (tmp_path / "data_manifest.yaml").write_text(yaml.safe_dump(manifest))
    workspace = Workspace.at(Store(tmp_path / "store"), tmp_path / "data_manifest.yaml")
    assert synth("fixture-synth", workspace).status == "complete"
    return workspace


#: Preprocessing's own CPU-dependent arithmetic (av2's float32 ground test and rigid flow through kornia's BLAS
#: product, the float64 labels' matrix products): another processor may move a point within float32 rounding of
#: the 0.3 m ground threshold across it, and round a float32 value the other way. So the comparison from raw data
#: allows that many points and that much; on the machine that wrote the fixture every array was equal.
MAX_POINTS_MOVED_ACROSS_A_THRESHOLD = 10
FLOAT_TOLERANCE_M = 1e-5


@pytest.mark.slow
def test_preprocessing_raw_logs_gives_the_schema_4_pairs(tmp_path: Path) -> None:
    workspace = _synth_workspace(tmp_path)
    fixture = fixture_logs()
    for dataset, split in [("av2-sample", "val"), ("fixture-synth", "val"), ("fixture-synth", "test")]:
        run = preprocess(PreprocessConfig(dataset=dataset, split=split), workspace)
        assert run.status == "complete", run.failed
        for path in sorted((run.artifact_path / "data").glob("*.h5")):
            groups = fixture[f"{dataset}/{split}/{path.stem}"]
            for pair in iter_pairs(path):
                expected = groups[pair.group_name]
                assert attrs_of(pair) == expected["attrs"].tolist()
                actual = arrays_of(pair)
                assert sorted(actual) == sorted(expected_arrays(expected))
                for sweep, prefixes in (("pc0_index", ("pc0", "labels", "av2_truth", "challenge2024.pc0")),
                                        ("pc1_index", ("pc1",)), ("challenge2024.extra_index", ("challenge2024.extra",))):
                    if sweep not in expected:  # an unlabelled pair: no challenge points
                        continue
                    ours, theirs = actual[sweep], expected[sweep]
                    assert len(np.setxor1d(ours, theirs)) <= MAX_POINTS_MOVED_ACROSS_A_THRESHOLD, (path, sweep)
                    _, at_ours, at_theirs = np.intersect1d(ours, theirs, return_indices=True)
                    for field in (f for f in expected if f.startswith(prefixes)):
                        a, b = actual[field][at_ours], expected[field][at_theirs]
                        assert a.dtype == b.dtype, field
                        if a.dtype.kind == "f":
                            np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=0, atol=FLOAT_TOLERANCE_M,
                                                       err_msg=field)
                        else:
                            assert np.count_nonzero(a != b) <= MAX_POINTS_MOVED_ACROSS_A_THRESHOLD, field
                for field in ("ego1_SE3_ego0", "ego1_SE3_ego0_av2"):
                    np.testing.assert_allclose(actual[field], expected[field], rtol=0, atol=1e-6, err_msg=field)


def _raw_pose(log_dir: Path, timestamp_ns: int) -> np.ndarray:
    """city_SE3_ego from the log's pose file, composed here in float64 (scipy's quaternion, numpy's 4x4)."""
    poses = pd.read_feather(log_dir / "city_SE3_egovehicle.feather").set_index("timestamp_ns")
    row = poses.loc[timestamp_ns]
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat([row.qx, row.qy, row.qz, row.qw]).as_matrix()
    matrix[:3, 3] = [row.tx_m, row.ty_m, row.tz_m]
    return matrix


def test_a_window_is_its_sweeps_moved_into_the_ego_frame_of_t1_oldest_first(make_dataset, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 6, "log-b": 3})
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    run = preprocess(PreprocessConfig(dataset="synthetic", split="val"), workspace)
    assert run.status == "complete", run.failed
    index = read_index(run.artifact_path)
    # The index lists the pairs and the windows a given N allows: those with N-2 sweeps before t0 in their log.
    assert index.groupby("log_id")["position"].apply(list).to_dict() == {"log-a": [0, 1, 2, 3, 4], "log-b": [0, 1]}
    windows = window_pairs(index, 5)
    assert list(zip(windows["log_id"], windows["position"])) == [("log-a", 3), ("log-a", 4)]
    assert len(window_pairs(index, 2)) == len(index) and len(window_pairs(index, 3)) == 5

    path = run.artifact_path / "data" / "log-a.h5"
    log_dir = Path(yaml.safe_load(manifest.read_text())["datasets"]["synthetic"]["root"])
    log_dir = (manifest.parent / log_dir if not log_dir.is_absolute() else log_dir) / "sensor" / "val" / "log-a"
    timestamps = [int(t) for t in index[index["log_id"] == "log-a"]["timestamp_ns_0"]] + [int(index["timestamp_ns_1"].iloc[4])]
    for k in range(5):
        window = read_window(path, str(timestamps[k]), 5)
        wanted = [max(j, 0) for j in range(k - 3, k + 2)]  # k-(N-2) .. k+1, history before the start repeats sweep 0
        assert [frame.sweep.timestamp_ns for frame in window.frames] == [timestamps[j] for j in wanted]
        assert [frame.is_repeat for frame in window.frames] == [j < 0 for j in range(k - 3, k + 2)]
        t1 = timestamps[k + 1]
        assert [frame.time_offset_s for frame in window.frames] == [(timestamps[j] - t1) / 1e9 for j in wanted]
        ego1_SE3_city = np.linalg.inv(_raw_pose(log_dir, t1))
        for frame in window.frames:
            raw = pd.read_feather(log_dir / "sensors" / "lidar" / f"{frame.sweep.timestamp_ns}.feather")
            xyz = raw[["x", "y", "z"]].to_numpy(np.float64)[frame.sweep.row_index]
            expected = xyz @ (ego1_SE3_city @ _raw_pose(log_dir, frame.sweep.timestamp_ns))[:3].T[:3] + (
                ego1_SE3_city @ _raw_pose(log_dir, frame.sweep.timestamp_ns))[:3, 3]
            np.testing.assert_allclose(frame.points_ego1_m, expected, rtol=0, atol=2e-5)  # float32 of metres-scale values
        # The window's last two frames are the pair: pc0 and pc1 as a pair read gives them, bit for bit.
        assert window.frames[-2].points_ego1_m.tobytes() == window.pair.pc0_ego1_m.tobytes()
        assert window.frames[-1].points_ego1_m.tobytes() == window.pair.pc1_ego1_m.tobytes()
        assert len(window.history) == 3 and window.pair.labels is not None and window.pair.labels.instance_id is not None
    with pytest.raises(ValueError, match="at least 2 frames"):
        read_window(path, str(timestamps[0]), 1)

    # The loader: training's windows (wholly inside a log), or every pair's (evaluation), batched ragged.
    from deflow_pipeline.batches import PairDataset, collate_pairs

    training = PairDataset(run.artifact_path, num_frames=5)
    assert len(training) == 2 and len(PairDataset(run.artifact_path, num_frames=5, whole_windows=False)) == len(index)
    batch = collate_pairs([training[0], training[1]])
    assert len(batch.history) == 3 and batch.labels is not None
    for depth, (points, pair_index) in enumerate(batch.history):
        expected = [read_window(path, str(timestamps[k]), 5).history[depth].points_ego1_m for k in (3, 4)]
        assert torch.equal(points, torch.from_numpy(np.concatenate(expected)))
        assert pair_index.tolist() == [0] * len(expected[0]) + [1] * len(expected[1])
    assert collate_pairs([PairDataset(run.artifact_path)[0]]).history == ()


def test_each_sweep_is_stored_once(excerpt_val: Path) -> None:
    import h5py

    (path,) = sorted((excerpt_val / "data").glob("*.h5"))
    (pair,) = iter_pairs(path)
    with h5py.File(path, "r") as handle:
        assert sorted(handle) == [str(pair.sweep0.timestamp_ns), str(pair.sweep1.timestamp_ns)]
        first, last = (handle[name] for name in sorted(handle, key=int))
        assert "flow" in first and "flow" not in last and "ego_motion" not in last
        assert first["lidar"].dtype == np.float16 and last["lidar"].dtype == np.float16
        # Whole sweeps: every row of the sweep file, the kept ones by the ground mask.
        assert first["lidar"].shape == (pair.sweep0.num_points_raw, 3) and first["ground_mask"].shape == (pair.sweep0.num_points_raw,)
        assert first["flow"].shape == first["lidar"].shape and 0 < len(pair.pc0_index) < pair.sweep0.num_points_raw
        assert int(first.attrs["next_timestamp_ns"]) == int(last.name.lstrip("/"))
        assert int(last.attrs["previous_timestamp_ns"]) == int(first.name.lstrip("/"))
        assert handle.attrs["num_pairs"] == 1 and handle.attrs["points_frame"] == "ego"
    assert dataclasses.is_dataclass(pair.sweep0) and pair.labels is not None and pair.labels.instance_id is not None
    # Instance ids: per-log integers for points of a cuboid annotated at both sweeps, 0 elsewhere.
    ids = pair.labels.instance_id
    assert ids.dtype == np.int16 and (ids[pair.labels.category == 0] == 0).all() and len(np.unique(ids[ids > 0])) >= 5
