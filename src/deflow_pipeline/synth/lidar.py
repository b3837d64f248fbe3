"""A spinning two-unit lidar, ray-cast against the terrain and the scene's oriented boxes. Rays are defined in the ego
frame (as AV2 stores sweeps) and cast in the city frame at the sweep time, the revolution at one instant like a
motion-compensated AV2 sweep (``offset_ns`` still orders the firings); nearest hit wins, range noise is Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.synth.config import LidarConfig
from deflow_pipeline.synth.scene import LIDAR_PERIOD_NS, Scene

#: Mounting positions in the ego frame (metres), as on AV2's vehicles: upper and lower roof units.
UP_LIDAR_XYZ_M = np.array([1.35, 0.0, 1.64])
DOWN_LIDAR_XYZ_M = np.array([1.35, 0.0, 1.53])
#: A 32-beam unit's elevation table (degrees), dense near the horizon like a VLP-32C.
UNIT_ELEVATIONS_DEG = np.array([
    -25.0, -15.6, -11.3, -8.8, -7.3, -6.1, -5.3, -4.7, -4.0, -3.7, -3.3, -3.0, -2.7, -2.3, -2.0, -1.7,
    -1.3, -1.0, -0.7, -0.3, 0.0, 0.3, 0.7, 1.0, 1.3, 1.7, 2.3, 3.3, 4.7, 7.0, 10.3, 15.0,
])  # fmt: skip
#: The lower unit is mounted upside down and pitched down, so its table is mirrored and shifted.
DOWN_PITCH_DEG = 11.6
GROUND_HIT = -1
NEWTON_STEPS = 5


@dataclass(frozen=True)
class RenderedSweep:
    """One sweep: points in the ego frame at the sweep time, and what each point hit."""

    timestamp_ns: int
    xyz_ego_m: NDArray[np.float64]  # (N, 3) before float16 quantisation
    intensity: NDArray[np.uint8]
    laser_number: NDArray[np.uint8]
    offset_ns: NDArray[np.int32]
    hit_object: NDArray[np.int32]  # (N,) index into scene.objects, or GROUND_HIT


@dataclass(frozen=True)
class RayPattern:
    """All firings of one revolution in the ego frame: origins (per unit), unit directions, bookkeeping."""

    origins_m: NDArray[np.float64]  # (R, 3)
    directions: NDArray[np.float64]  # (R, 3)
    laser_number: NDArray[np.uint8]  # (R,)
    azimuth_index: NDArray[np.int64]  # (R,)
    unit: NDArray[np.int64]  # (R,) 0 upper, 1 lower
    azimuth_steps: int

    @classmethod
    def build(cls, config: LidarConfig) -> RayPattern:
        per_unit = config.num_beams // 2
        table = np.interp(np.linspace(0, 31, per_unit), np.arange(32), UNIT_ELEVATIONS_DEG)
        elevations = np.concatenate([table, -table[::-1] - DOWN_PITCH_DEG])  # (B,)
        azimuths = np.arange(config.azimuth_steps) * (2 * np.pi / config.azimuth_steps)
        beam_grid, column_grid = np.meshgrid(np.arange(config.num_beams), np.arange(config.azimuth_steps), indexing="ij")
        beam, column = beam_grid.ravel(), column_grid.ravel()
        elevation = np.deg2rad(elevations[beam])
        azimuth = azimuths[column]
        directions = np.stack(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=1
        )
        unit = (beam >= per_unit).astype(np.int64)
        origins = np.where(unit[:, None] == 0, UP_LIDAR_XYZ_M, DOWN_LIDAR_XYZ_M)
        return cls(origins, directions, beam.astype(np.uint8), column, unit, config.azimuth_steps)


def _ground_distance(
    scene: Scene, origins_city: NDArray[np.float64], directions_city: NDArray[np.float64], max_range_m: float
) -> NDArray[np.float64]:
    """Distance along each ray to the terrain (inf: no hit), by Newton's method from a local-plane guess."""
    terrain = scene.terrain
    # Both units sit at the same place to within centimetres: one local ground plane serves all rays.
    height0, gradient0 = terrain.height_and_gradient(origins_city[:1])
    rate = directions_city[:, 2] - directions_city[:, :2] @ gradient0[0]  # d(z - h)/dt on that plane
    t = np.full(len(origins_city), np.inf)
    candidates = np.flatnonzero(rate < -1e-4)  # descending relative to the local ground plane
    t_c = (origins_city[candidates, 2] - height0[0]) / -rate[candidates]
    keep = t_c <= 2 * max_range_m  # beyond that the ray grazes the ground: no return
    candidates, t_c = candidates[keep], t_c[keep]
    o, d = origins_city[candidates], directions_city[candidates]
    for _ in range(NEWTON_STEPS):
        p = o + t_c[:, None] * d
        height, gradient = terrain.height_and_gradient(p)
        slope = d[:, 2] - np.einsum("ij,ij->i", gradient, d[:, :2])
        t_c = t_c - (p[:, 2] - height) / np.minimum(slope, -1e-6)
    p = o + t_c[:, None] * d
    converged = (np.abs(p[:, 2] - terrain.height_m(p)) < 1e-4) & (t_c > 0) & (t_c <= max_range_m)
    t[candidates[converged]] = t_c[converged]
    return t


def render_sweep(scene: Scene, pattern: RayPattern, config: LidarConfig, timestamp_ns: int, rng: np.random.Generator) -> RenderedSweep:
    """Cast every ray of ``pattern`` at ``timestamp_ns``; ``rng`` draws the noise (one stream per sweep)."""
    city_SE3_ego = scene.city_SE3_ego(timestamp_ns)
    origins_city = city_SE3_ego.transform_points(pattern.origins_m)
    directions_city = pattern.directions @ city_SE3_ego.rotation.T
    distance = _ground_distance(scene, origins_city, directions_city, config.max_range_m)
    hit = np.full(len(distance), GROUND_HIT, dtype=np.int32)
    hit[~np.isfinite(distance)] = np.iinfo(np.int32).min

    ego_SE3_city = city_SE3_ego.inverse()
    steps = pattern.azimuth_steps
    unit_beams = [np.unique(pattern.laser_number[pattern.unit == unit]).astype(np.int64) for unit in (0, 1)]
    for k, obj in enumerate(scene.objects):
        city_SE3_object = scene.city_SE3_object(k, timestamp_ns)
        half = obj.size_lwh_m / 2
        centre_ego = ego_SE3_city.transform_points(city_SE3_object.translation[None])[0]
        if np.linalg.norm(centre_ego[:2]) - np.linalg.norm(half) > config.max_range_m:
            continue
        corners_object = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        corners_ego = ego_SE3_city.compose(city_SE3_object).transform_points(corners_object)
        unit_rays: list[NDArray[np.intp]] = []
        for unit, origin in enumerate((UP_LIDAR_XYZ_M, DOWN_LIDAR_XYZ_M)):
            columns = _azimuth_columns(corners_ego[:, :2] - origin[:2], steps)
            if columns is None:
                unit_rays.append(np.flatnonzero(pattern.unit == unit))
            else:
                unit_rays.append((unit_beams[unit][:, None] * steps + columns[None, :]).ravel())
        candidates = np.concatenate(unit_rays)
        # Slab test in the object frame (yaw-only boxes: rotation is about z).
        rotation_t = city_SE3_object.rotation.T
        o_local = (origins_city[candidates] - city_SE3_object.translation) @ rotation_t.T
        d_local = directions_city[candidates] @ rotation_t.T
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = 1.0 / d_local
            t1 = (-half - o_local) * inverse
            t2 = (half - o_local) * inverse
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hits = (t_far >= t_near) & (t_near > 0) & (t_near < distance[candidates])
        hit_rays = candidates[hits]
        distance[hit_rays] = t_near[hits]
        hit[hit_rays] = k

    keep = np.isfinite(distance) & (distance <= config.max_range_m) & (hit != np.iinfo(np.int32).min)
    rays = np.flatnonzero(keep)
    noisy = distance[rays] + rng.normal(0.0, config.range_noise_m, len(rays)) if config.range_noise_m else distance[rays]
    noisy = np.maximum(noisy, 0.5)
    xyz = pattern.origins_m[rays] + noisy[:, None] * pattern.directions[rays]
    hit_kept = hit[rays]
    base = np.array([obj.intensity for obj in scene.objects] + [scene.ground_intensity], dtype=np.float64)
    intensity = base[np.where(hit_kept == GROUND_HIT, len(scene.objects), hit_kept)] + rng.normal(0, 3, len(rays))
    offset = (pattern.azimuth_index[rays] * LIDAR_PERIOD_NS) // steps
    return RenderedSweep(
        timestamp_ns=int(timestamp_ns),
        xyz_ego_m=xyz,
        intensity=np.clip(np.rint(intensity), 0, 255).astype(np.uint8),
        laser_number=pattern.laser_number[rays],
        offset_ns=offset.astype(np.int32),
        hit_object=hit_kept,
    )


def _azimuth_columns(corners_xy_m: NDArray[np.float64], steps: int) -> NDArray[np.int64] | None:
    """Firing columns whose azimuth falls within the box's angular extent (None: the sensor is inside it)."""
    angles = np.arctan2(corners_xy_m[:, 1], corners_xy_m[:, 0])
    centre = np.arctan2(corners_xy_m[:, 1].mean(), corners_xy_m[:, 0].mean())
    offsets = np.angle(np.exp(1j * (angles - centre)))
    low, high = offsets.min(), offsets.max()
    if high - low > np.pi * 0.95 or np.min(np.linalg.norm(corners_xy_m, axis=1)) < 0.5:
        return None
    step = 2 * np.pi / steps
    first = int(np.floor((centre + low) / step)) - 1
    last = int(np.ceil((centre + high) / step)) + 1
    return np.arange(first, last + 1) % steps
