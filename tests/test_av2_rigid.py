"""av2's float32 arithmetic, as this project computes it, equals av2's own code run on the same machine.

Bit for bit by construction (``deflow_pipeline.av2_rigid``): the same kornia / av2 functions on tensors of the
shape, dtype and layout av2 builds. These tests hold that on any CPU by feeding the inputs every way a caller
might hold them (C-ordered, Fortran-ordered, a strided view of the sweep's columns, a subset of rows placed
back at their sweep rows) under 1 and 2 torch threads: an implementation that let the input's layout or size
reach the matrix product (BLAS picks its kernel by both, and kernels round differently on different CPUs)
fails here on some processor, as the old one did on AMD EPYC with a Fortran-ordered array.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from av2.torch.data_loaders.scene_flow import SceneFlowDataloader
from conftest import DATA_ROOT, VAL_LOG
from kornia.geometry.linalg import transform_points

from deflow_pipeline.av2_rigid import (
    city_points_float32,
    city_SE3_ego_float32,
    ego1_SE3_ego0_float32,
    is_dynamic_float32,
    rigid_flow_float32,
)
from deflow_pipeline.contracts.av2log import AV2Log
from deflow_pipeline.geometry import SweepRows
from deflow_pipeline.labelling.labels import DYNAMIC_THRESHOLD_M


@pytest.fixture(scope="module")
def av2_pair() -> dict[str, object]:
    """av2's loader on the real pair: its sweeps, ego motion, flow and ground flags (av2's `SceneFlowDataloader`, av2-api's
    src/av2/torch/data_loaders/scene_flow.py)."""
    with torch.no_grad():
        sweep_0, sweep_1, ego1_SE3_ego0, flow = SceneFlowDataloader(DATA_ROOT, "av2-sample", "val")[0]
        lidar = sweep_0.lidar.as_tensor()  # (N, 5): x, y, z, intensity, offset
        pc = lidar[:, :3]
        rigid = (transform_points(ego1_SE3_ego0.matrix(), pc[None])[0] - pc).numpy()
    return {"sweep_0": sweep_0, "sweep_1": sweep_1, "ego1_SE3_ego0": ego1_SE3_ego0, "flow": flow, "lidar": lidar.numpy(),
            "rigid": rigid}


def _layouts(lidar: np.ndarray) -> Iterator[tuple[str, np.ndarray]]:
    """The sweep's xyz as a caller may hold them: a strided view of the columns, C-ordered, Fortran-ordered, float64."""
    view = lidar[:, :3]
    yield "strided view", view
    yield "C-ordered", np.ascontiguousarray(view)
    yield "Fortran-ordered", np.asfortranarray(view)
    yield "float64", view.astype(np.float64)


@pytest.fixture(params=[1, 2], ids=["1 thread", "2 threads"])
def torch_threads(request: pytest.FixtureRequest) -> Iterator[int]:
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def test_ego_motion_rigid_flow_and_city_points_equal_av2s_for_every_layout_and_thread_count(
    av2_pair: dict[str, object], torch_threads: int,
) -> None:
    sweep_0, sweep_1, ego1_SE3_ego0 = av2_pair["sweep_0"], av2_pair["sweep_1"], av2_pair["ego1_SE3_ego0"]
    lidar, theirs_rigid = av2_pair["lidar"], av2_pair["rigid"]
    assert isinstance(lidar, np.ndarray) and isinstance(theirs_rigid, np.ndarray)
    log = AV2Log.open(VAL_LOG, labelled=True)
    t0, t1 = sweep_0.sweep_uuid[1], sweep_1.sweep_uuid[1]  # type: ignore[attr-defined]
    city_SE3_ego0 = city_SE3_ego_float32(*log.city_pose_wxyz(t0))
    ours = ego1_SE3_ego0_float32(city_SE3_ego0, city_SE3_ego_float32(*log.city_pose_wxyz(t1)))
    np.testing.assert_array_equal(ours, ego1_SE3_ego0.matrix()[0].numpy())  # type: ignore[attr-defined]
    with torch.no_grad():  # av2's Sweep.from_rust: the city points its ground test reads
        theirs_city = transform_points(sweep_0.city_SE3_ego.matrix(), torch.from_numpy(lidar[:, :3])[None])[0].numpy()  # type: ignore[attr-defined]
    count = len(lidar)
    rng = np.random.default_rng(0)
    for name, points in _layouts(lidar):
        np.testing.assert_array_equal(rigid_flow_float32(ours, points), theirs_rigid, err_msg=name)
        np.testing.assert_array_equal(city_points_float32(city_SE3_ego0, points), theirs_city, err_msg=name)
        # A subset of rows (pc0, say) placed back at its sweep rows: each row as in the whole sweep.
        for size in (1, 7, 999, 20_000, count - 3):
            rows = np.sort(rng.choice(count, size, replace=False))
            subset = SweepRows(rows, count)
            np.testing.assert_array_equal(rigid_flow_float32(ours, points[rows], subset), theirs_rigid[rows], err_msg=f"{name} {size}")
            np.testing.assert_array_equal(city_points_float32(city_SE3_ego0, points[rows], subset), theirs_city[rows],
                                          err_msg=f"{name} {size}")
    # The exact (float64) ego motion is up to ~1 mm away: the difference this module exists for.
    points = lidar[:, :3].astype(np.float64)
    exact = log.city_SE3_ego(t1).inverse().compose(log.city_SE3_ego(t0)).transform_points(points) - points
    assert 1e-4 < np.abs(exact - theirs_rigid).max() < 2e-3


def test_is_dynamic_and_the_ground_test_equal_av2s_flags(av2_pair: dict[str, object], torch_threads: int) -> None:
    flow, sweep_0, lidar, rigid = av2_pair["flow"], av2_pair["sweep_0"], av2_pair["lidar"], av2_pair["rigid"]
    assert isinstance(lidar, np.ndarray) and isinstance(rigid, np.ndarray)
    full_flow = flow.flow.numpy()  # type: ignore[attr-defined]
    theirs = flow.is_dynamic.numpy()  # type: ignore[attr-defined]
    np.testing.assert_array_equal(is_dynamic_float32(full_flow, rigid, DYNAMIC_THRESHOLD_M), theirs)
    moved = np.flatnonzero(np.any(full_flow != rigid, axis=1))
    assert theirs.any() and len(moved) > theirs.sum()  # some points in cuboids move less than the threshold
    rows = SweepRows(moved, len(full_flow))
    np.testing.assert_array_equal(is_dynamic_float32(np.asfortranarray(full_flow[moved]), rigid[moved], DYNAMIC_THRESHOLD_M, rows),
                                  theirs[moved])
    # av2's loader's ground flags (what its masks and annotation files select on) from our float32 city points
    log = AV2Log.open(VAL_LOG, labelled=True)
    t0 = sweep_0.sweep_uuid[1]  # type: ignore[attr-defined]
    city = city_points_float32(city_SE3_ego_float32(*log.city_pose_wxyz(t0)), np.asfortranarray(lidar[:, :3]))
    ours = log.is_ground(city, 0.3)
    np.testing.assert_array_equal(ours, sweep_0.is_ground.numpy())  # type: ignore[attr-defined]
    # The float64 test may disagree near the threshold (why av2's own arithmetic is used for its flags): how many
    # points do depends on how this CPU's kernels round av2's float32 product, so only a bound is asserted.
    exact = log.is_ground(log.city_SE3_ego(t0).transform_points(lidar[:, :3].astype(np.float64)), 0.3)
    assert int((exact != ours).sum()) < 10


def test_a_subset_that_does_not_fit_its_sweep_is_refused() -> None:
    matrix = np.eye(4, dtype=np.float32)
    with pytest.raises(ValueError, match="3 rows for 2 sweep rows"):
        rigid_flow_float32(matrix, np.zeros((3, 3)), SweepRows(np.array([0, 1]), 5))
    with pytest.raises(ValueError, match="outside 0..4"):
        rigid_flow_float32(matrix, np.zeros((1, 3)), SweepRows(np.array([5]), 5))
    with pytest.raises(ValueError, match="not a rigid motion"):
        rigid_flow_float32(np.zeros((4, 4), np.float32), np.zeros((1, 3)))


def test_the_geometry_bases_rotations_are_av2s_without_importing_it() -> None:
    # geometry.quat_to_mat runs av2's operations (scipy's Rotation on the scalar-last order): equal by construction.
    from av2.geometry.geometry import quat_to_mat as av2_quat_to_mat

    from deflow_pipeline import geometry
    from deflow_pipeline.geometry import quat_to_mat, quaternions_to_rotations

    poses = AV2Log.open(VAL_LOG, labelled=True)
    quaternions = np.concatenate([np.random.default_rng(0).normal(size=(100, 4)), np.array([[1.0, 0, 0, 0]])])
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    real = np.array([poses.city_pose_wxyz(int(t))[0] for t in poses.sweep_timestamps_ns])  # the excerpt's poses
    quaternions = np.concatenate([quaternions, real])
    np.testing.assert_array_equal(quat_to_mat(quaternions), av2_quat_to_mat(quaternions))
    np.testing.assert_array_equal(quaternions_to_rotations(quaternions), av2_quat_to_mat(quaternions))
    assert "av2" not in "".join(line for line in Path(geometry.__file__).read_text().splitlines() if "import" in line)
