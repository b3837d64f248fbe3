"""The flow-label recipe against av2's reference implementation on constructed scenes with edge cases."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from av2.torch.structures.cuboids import Cuboids as Av2Cuboids
from av2.torch.structures.flow import Flow
from av2.torch.structures.lidar import Lidar
from av2.torch.structures.sweep import Sweep
from av2.torch.structures.utils import SE3_from_frame
from scipy.spatial.transform import Rotation

from deflow_pipeline.contracts.av2log import Cuboids
from deflow_pipeline.geometry import SE3
from deflow_pipeline.labelling.labels import scene_flow_labels

CATEGORIES = ["REGULAR_VEHICLE", "PEDESTRIAN", "BICYCLIST", "BUS", "BOX_TRUCK", "WHEELED_DEVICE"]


def random_pose_row(rng: np.random.Generator, scale_m: float, tilt: float = 0.05) -> dict[str, float]:
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)
    x, y, z, w = Rotation.from_euler("zyx", [yaw, pitch, roll]).as_quat()
    tx, ty, tz = rng.uniform(-scale_m, scale_m, 3) * [1, 1, 0.05]
    return {"qw": w, "qx": x, "qy": y, "qz": z, "tx_m": tx, "ty_m": ty, "tz_m": tz}


def make_scene(seed: int) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, dict, dict]:
    """Points (ego frame t0), cuboids at t0 and t1, and the two city poses."""
    rng = np.random.default_rng(seed)
    count = 6000
    points = pd.DataFrame(
        {
            "x": rng.uniform(-25, 25, count).astype(np.float16),
            "y": rng.uniform(-25, 25, count).astype(np.float16),
            "z": rng.uniform(-1.5, 2.5, count).astype(np.float16),
            "intensity": np.zeros(count, np.uint8),
        }
    )
    rows0, rows1 = [], []
    for k in range(14):
        size = {"length_m": rng.uniform(0.5, 12), "width_m": rng.uniform(0.5, 3), "height_m": rng.uniform(1, 4)}
        pose0 = random_pose_row(rng, 20)
        if k in (3, 9):  # overlapping boxes: later ones overwrite category and flow, invalidity sticks
            pose0 = {**rows0[k - 1], **random_pose_row(rng, 0.5)}
            pose0 = {key: pose0[key] for key in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")}
            pose0["tx_m"], pose0["ty_m"] = rows0[k - 1]["tx_m"] + 0.5, rows0[k - 1]["ty_m"]
        common = {"track_uuid": f"track-{k}", "category": CATEGORIES[k % len(CATEGORIES)], **size}
        rows0.append({**common, **pose0, "num_interior_pts": 0 if k == 5 else 10})
        if k not in (2, 9, 11):  # tracks that leave: their points are invalid
            moved = dict(pose0)
            moved["tx_m"] += rng.uniform(-2, 2)
            moved["ty_m"] += rng.uniform(-2, 2)
            turn = Rotation.from_quat([pose0["qx"], pose0["qy"], pose0["qz"], pose0["qw"]]) * Rotation.from_euler(
                "z", rng.uniform(-0.2, 0.2)
            )
            moved["qx"], moved["qy"], moved["qz"], moved["qw"] = turn.as_quat()
            rows1.append({**common, **moved, "num_interior_pts": 0 if k == 7 else 5})
    rows0.append({**rows0[4], "category": "BUS"})  # a uuid repeated in one sweep: last row's values win
    cuboids0, cuboids1 = pd.DataFrame(rows0), pd.DataFrame(rows1)
    city0 = {**random_pose_row(rng, 3000, tilt=0.02), "tz_m": 40.0}
    city1 = dict(city0)
    city1["tx_m"] += 1.1
    city1["ty_m"] -= 0.4
    return points, cuboids0, cuboids1, city0, city1


def ours(points: pd.DataFrame, cuboids0: pd.DataFrame, cuboids1: pd.DataFrame, city0: dict, city1: dict):
    def to_cuboids(frame: pd.DataFrame) -> Cuboids:
        from deflow_pipeline.contracts.av2log import CATEGORY_TO_INDEX
        from deflow_pipeline.geometry import quaternions_to_rotations

        return Cuboids(
            track_uuid=tuple(frame["track_uuid"]),
            category=tuple(frame["category"]),
            category_index=np.array([CATEGORY_TO_INDEX[c] for c in frame["category"]], np.uint8),
            size_lwh_m=frame[["length_m", "width_m", "height_m"]].to_numpy(np.float64),
            ego_SE3_object_rotation=quaternions_to_rotations(frame[["qw", "qx", "qy", "qz"]].to_numpy()),
            ego_SE3_object_translation=frame[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64),
            num_interior_pts=frame["num_interior_pts"].to_numpy(np.int64),
        )

    city_SE3_ego0 = SE3.from_quaternion(*(city0[k] for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")))
    city_SE3_ego1 = SE3.from_quaternion(*(city1[k] for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")))
    ego1_SE3_ego0 = city_SE3_ego1.inverse().compose(city_SE3_ego0)
    xyz = points[["x", "y", "z"]].to_numpy(np.float64)
    labels = scene_flow_labels(xyz, to_cuboids(cuboids0), to_cuboids(cuboids1), ego1_SE3_ego0)
    full_flow = ego1_SE3_ego0.transform_points(xyz) + labels.flow_residual_m - xyz
    return full_flow, labels


def reference(points: pd.DataFrame, cuboids0: pd.DataFrame, cuboids1: pd.DataFrame, city0: dict, city1: dict) -> Flow:
    """av2's labels; like av2's data loader, only cuboids with interior points are given to it."""

    def sweep(frame: pd.DataFrame, cuboids: pd.DataFrame, city: dict, t: int) -> Sweep:
        kept = cuboids[cuboids["num_interior_pts"] >= 1].reset_index(drop=True).assign(timestamp_ns=t)
        return Sweep(
            city_SE3_ego=SE3_from_frame(pd.DataFrame([city])),
            lidar=Lidar(frame),
            sweep_uuid=("log", t),
            cuboids=Av2Cuboids(_frame=kept),
        )

    with torch.no_grad():
        return Flow.from_sweep_pair((sweep(points, cuboids0, city0, 0), sweep(points, cuboids1, city1, 1)))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_labels_equal_av2_reference(seed: int) -> None:
    scene = make_scene(seed)
    full_flow, labels = ours(*scene)
    expected = reference(*scene)
    np.testing.assert_array_equal(labels.category_index, expected.category_indices.numpy())
    np.testing.assert_array_equal(labels.is_valid, expected.is_valid.numpy())
    np.testing.assert_allclose(full_flow, expected.flow.numpy(), atol=2e-3)
    assert (labels.is_dynamic != expected.is_dynamic.numpy()).sum() <= 3
    # The scenes exercise every branch: objects, invalid points, moving points.
    assert (labels.category_index > 0).sum() > 100
    assert (~labels.is_valid).sum() > 0
    assert labels.is_dynamic.sum() > 50


def test_box_without_interior_points_is_ignored_and_expansion_applies() -> None:
    points = np.array([[0.0, 0.0, 0.0], [2.05, 0.0, 0.0], [2.15, 0.0, 0.0], [10.0, 0.0, 0.0]])
    rotation = np.eye(3)[None]
    box = dict(
        track_uuid=("a",), category=("PEDESTRIAN",), category_index=np.array([17], np.uint8),
        size_lwh_m=np.array([[4.0, 2.0, 2.0]]), ego_SE3_object_rotation=rotation,
        ego_SE3_object_translation=np.zeros((1, 3)), num_interior_pts=np.array([3]),
    )  # fmt: skip
    moved = {**box, "ego_SE3_object_translation": np.array([[0.5, 0.0, 0.0]])}
    identity = SE3(np.eye(3), np.zeros(3))
    labels = scene_flow_labels(points, Cuboids(**box), Cuboids(**moved), identity)
    # Length 4 m + 0.2 m expansion: half-length 2.1 m includes x = 2.05, excludes x = 2.15.
    np.testing.assert_array_equal(labels.category_index, [17, 17, 0, 0])
    np.testing.assert_allclose(labels.flow_residual_m[:, 0], [0.5, 0.5, 0.0, 0.0], atol=1e-6)
    empty = {**box, "num_interior_pts": np.array([0])}
    labels = scene_flow_labels(points, Cuboids(**empty), Cuboids(**moved), identity)
    assert (labels.category_index == 0).all() and labels.is_valid.all()
    assert not labels.flow_residual_m.any()
