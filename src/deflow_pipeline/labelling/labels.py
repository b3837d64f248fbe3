"""Scene-flow labels for a sweep pair, by the official av2 recipe. Pure functions, no I/O.

Each point of sweep t0 (ego frame t0) gets the category of the last cuboid (file order, enlarged by ``expansion_m``
in length and width, ``num_interior_pts >= 1``) containing it, else 0; a position at t1 by the rigid motion of the
last such cuboid whose track exists at t1, else by the ego motion; and validity False if a cuboid containing it has
no track at t1. A track uuid repeated in one sweep keeps its first place and its last row's values (av2's dict).
This is ``av2.torch.structures.flow.Flow.from_sweep_pair``, in float64, on candidate points a k-d tree finds.

Given av2's float32 rigid flow (``deflow_pipeline.av2_rigid``), the labels also carry av2's full flow and
``is_dynamic`` as its annotation files hold them, computed by av2's own code on the arrays av2 builds (a cuboid's
interior points in av2's rows and order), so they equal av2's on any CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from av2.evaluation.scene_flow.constants import SCENE_FLOW_DYNAMIC_THRESHOLD
from av2.geometry.se3 import SE3 as Av2SE3
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from deflow_pipeline.av2_rigid import SweepRows, is_dynamic_float32
from deflow_pipeline.contracts.av2log import Cuboids
from deflow_pipeline.geometry import SE3
from deflow_pipeline.settings.formats import BOUNDING_BOX_EXPANSION_M

#: av2's dynamic threshold on ``||flow - rigid flow||``: 0.05 m per 0.1 s pair, i.e. 0.5 m/s. The one
#: definition in this project (labels, predictions, submissions, metrics), taken from av2 so it cannot drift.
DYNAMIC_THRESHOLD_M: float = float(SCENE_FLOW_DYNAMIC_THRESHOLD)


@dataclass(frozen=True)
class FlowLabels:
    """Labels of N points of sweep t0."""

    flow_residual_m: NDArray[np.float32]  # (N, 3) position at t1 minus ego1_SE3_ego0·p, ego frame t1
    is_valid: NDArray[np.bool_]  # (N,)
    category_index: NDArray[np.uint8]  # (N,) 0 background, 1..30 av2 categories
    flow_av2_m: NDArray[np.float32] | None = None  # (N, 3) av2's full flow (float32 arithmetic), ego frame t0 → t1
    is_dynamic_av2: NDArray[np.bool_] | None = None  # (N,) av2's is_dynamic
    #: The track of the cuboid each point is in, where that track is also annotated at t1: an index into ``tracks``
    #: (the uuids), −1 for none (the per-object id multi-frame losses and the authors' ``flow_instance_id`` use).
    track_index: NDArray[np.int32] | None = None
    tracks: tuple[str, ...] = ()

    @property
    def is_dynamic(self) -> NDArray[np.bool_]:
        return np.linalg.norm(self.flow_residual_m, axis=1) >= DYNAMIC_THRESHOLD_M

    def rows(self, chosen: slice | NDArray[np.intp]) -> FlowLabels:
        """The labels of some of the points (each point's label depends on that point alone)."""
        return FlowLabels(
            self.flow_residual_m[chosen], self.is_valid[chosen], self.category_index[chosen],
            None if self.flow_av2_m is None else self.flow_av2_m[chosen],
            None if self.is_dynamic_av2 is None else self.is_dynamic_av2[chosen],
            None if self.track_index is None else self.track_index[chosen], self.tracks,
        )


def _track_rows(cuboids: Cuboids) -> dict[str, int]:
    rows: dict[str, int] = {}
    for row, track in enumerate(cuboids.track_uuid):
        rows[track] = row  # a repeated uuid keeps its first position and its last row, as a dict does
    return rows


def points_in_cuboid_candidates(
    points_xy_m: NDArray[np.float64], centres_xy_m: NDArray[np.float64], radii_m: NDArray[np.float64]
) -> list[NDArray[np.intp]]:
    """For each cuboid, the indices of points within ``radii_m`` of its centre in xy (a superset of its interior)."""
    if len(centres_xy_m) == 0 or len(points_xy_m) == 0:
        return [np.zeros(0, np.intp) for _ in range(len(centres_xy_m))]
    # An unbalanced, uncompacted tree builds faster and answers the same ball queries: one is built per sweep and
    # queried about once per cuboid.
    tree = cKDTree(points_xy_m, balanced_tree=False, compact_nodes=False)
    found = tree.query_ball_point(centres_xy_m, r=radii_m, return_sorted=True)
    return [np.asarray(indices, dtype=np.intp) for indices in found]


def scene_flow_labels(points_ego0_m: NDArray[np.floating], cuboids0: Cuboids, cuboids1: Cuboids, ego1_SE3_ego0: SE3,
                      expansion_m: float = BOUNDING_BOX_EXPANSION_M, rigid_flow_av2_m: NDArray[np.float32] | None = None,
                      sweep_rows: SweepRows | None = None) -> FlowLabels:
    """Label points of sweep t0 (ego frame t0, metres) with their flow to t1 (the module docstring says how).
    ``rigid_flow_av2_m`` given, av2's float32 flow is made too; for it bit for bit, pass every finite point of the sweep
    (``sweep_rows``: their rows in the file) and select rows afterwards (:meth:`FlowLabels.rows`)."""
    points = np.asarray(points_ego0_m, dtype=np.float64)
    points_float32 = points.astype(np.float32)  # the sweep file's float16 values: exact in both
    count = len(points)
    points_ego1 = ego1_SE3_ego0.transform_points(points)
    position_t1 = points_ego1.copy()
    is_valid = np.ones(count, dtype=bool)
    category_index = np.zeros(count, dtype=np.uint8)
    track_index = np.full(count, -1, dtype=np.int32)
    flow_av2 = None if rigid_flow_av2_m is None else np.array(rigid_flow_av2_m, dtype=np.float32)

    cuboids0 = cuboids0.select(cuboids0.num_interior_pts >= 1)
    cuboids1 = cuboids1.select(cuboids1.num_interior_pts >= 1)
    rows0 = list(_track_rows(cuboids0).items())
    rows1 = _track_rows(cuboids1)
    if rows0 and count:
        order = np.array([row for _, row in rows0], dtype=np.intp)
        half_lwh_m = (cuboids0.size_lwh_m[order] + np.array([expansion_m, expansion_m, 0.0])) / 2.0
        # The 3-D half-diagonal bounds the xy distance of any interior point, also for tilted boxes;
        # padded a little so float rounding never loses a point on a corner.
        radii_m = np.linalg.norm(half_lwh_m, axis=1) * (1 + 1e-9) + 1e-6
        candidates = points_in_cuboid_candidates(
            points[:, :2], cuboids0.ego_SE3_object_translation[order, :2], radii_m
        )
        for k, (track, row) in enumerate(rows0):
            indices = candidates[k]
            if len(indices) == 0:
                continue
            ego0_SE3_obj0 = cuboids0.ego_SE3_object(row)
            # Object-frame coordinates: R^T (p - t), written as (p - t) @ R for row vectors.
            local = (points[indices] - ego0_SE3_obj0.translation) @ ego0_SE3_obj0.rotation
            inside = indices[np.all(np.abs(local) <= half_lwh_m[k], axis=1)]
            if len(inside) == 0:
                continue
            category_index[inside] = cuboids0.category_index[row]
            if track in rows1:
                ego1_SE3_obj1 = cuboids1.ego_SE3_object(rows1[track])
                ego1_SE3_ego0_by_object = ego1_SE3_obj1.compose(ego0_SE3_obj0.inverse())
                position_t1[inside] = ego1_SE3_ego0_by_object.transform_points(points[inside])
                track_index[inside] = k
                if flow_av2 is not None:  # av2's own composition and transform of its float32 obj_pts
                    c1_SE3_c0 = Av2SE3(ego1_SE3_obj1.rotation, ego1_SE3_obj1.translation).compose(
                        Av2SE3(ego0_SE3_obj0.rotation, ego0_SE3_obj0.translation).inverse())
                    obj_pts = points_float32[inside]
                    flow_av2[inside] = c1_SE3_c0.transform_point_cloud(obj_pts).astype(np.float32) - obj_pts
            else:
                is_valid[inside] = False
    return FlowLabels(
        flow_residual_m=(position_t1 - points_ego1).astype(np.float32),
        is_valid=is_valid,
        category_index=category_index,
        flow_av2_m=flow_av2,
        is_dynamic_av2=None if flow_av2 is None or rigid_flow_av2_m is None
        else is_dynamic_float32(flow_av2, rigid_flow_av2_m, DYNAMIC_THRESHOLD_M, sweep_rows),
        track_index=track_index,
        tracks=tuple(track for track, _ in rows0),
    )
