"""av2's float32 ego motion and rigid flow, as this project computes them, equal av2's own code bit for bit."""

from __future__ import annotations

import numpy as np
import torch
from av2.torch.data_loaders.scene_flow import SceneFlowDataloader
from conftest import DATA_ROOT, VAL_LOG
from kornia.geometry.linalg import transform_points

from deflow_pipeline.av2_rigid import city_SE3_ego_float32, ego1_SE3_ego0_float32, is_dynamic_float32, rigid_flow_float32
from deflow_pipeline.av2log import AV2Log


def test_ego_motion_rigid_flow_and_is_dynamic_equal_av2s_on_the_real_pair() -> None:
    with torch.no_grad():  # av2's loader and kornia (see REFERENCE §2)
        sweep_0, sweep_1, ego1_SE3_ego0, flow = SceneFlowDataloader(DATA_ROOT, "av2-sample", "val")[0]
        pc = sweep_0.lidar.as_tensor()[:, :3]
        theirs_rigid = (transform_points(ego1_SE3_ego0.matrix(), pc[None])[0] - pc).numpy()
    log = AV2Log.open(VAL_LOG, labelled=True)
    t0, t1 = sweep_0.sweep_uuid[1], sweep_1.sweep_uuid[1]
    ours = ego1_SE3_ego0_float32(city_SE3_ego_float32(*log.city_pose_wxyz(t0)), city_SE3_ego_float32(*log.city_pose_wxyz(t1)))
    np.testing.assert_array_equal(ours, ego1_SE3_ego0.matrix()[0].numpy())
    points = pc.numpy()
    np.testing.assert_array_equal(rigid_flow_float32(ours, points), theirs_rigid)  # the whole sweep, as av2
    rng = np.random.default_rng(0)
    for size in (1, 7, 999, 20_000):  # short inputs too (padded: kornia rounds otherwise below ~1,000 rows)
        rows = np.sort(rng.choice(len(points), size, replace=False))
        np.testing.assert_array_equal(rigid_flow_float32(ours, points[rows]), theirs_rigid[rows], err_msg=str(size))
    # The exact (float64) ego motion is up to ~1 mm away: the difference this module exists for.
    exact = log.city_SE3_ego(t1).inverse().compose(log.city_SE3_ego(t0)).transform_points(points.astype(np.float64)) - points
    assert 1e-4 < np.abs(exact - theirs_rigid).max() < 2e-3
    dynamic = is_dynamic_float32(flow.flow.numpy(), theirs_rigid, 0.05)
    np.testing.assert_array_equal(dynamic, flow.is_dynamic.numpy())
    assert dynamic.any()
