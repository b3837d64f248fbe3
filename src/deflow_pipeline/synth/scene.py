"""A synthetic driving scene in the city frame (metres, seconds, radians; z up): terrain, a road along the ego
vehicle's path, agents and structures placed in road coordinates (arc length s, lateral offset d, left positive),
each checked against those placed before so no two boxes overlap. One numpy Generator: a seed fixes the scene.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.geometry import SE3
from deflow_pipeline.synth.config import SynthConfig

Maneuver = Literal["straight", "turning", "stopping"]
MANEUVERS: tuple[Maneuver, ...] = ("straight", "turning", "stopping")
LIDAR_PERIOD_NS = 100_000_000  # 10 Hz
POSE_PERIOD_NS = 10_000_000  # 100 Hz, plus every lidar timestamp exactly
TRAJECTORY_DT_S = 0.005
STRUCTURE_KINDS = ("BUILDING", "WALL", "POLE")
VEGETATION_KINDS = ("TRUNK", "CANOPY", "BUSH")
BACKGROUND_KINDS = STRUCTURE_KINDS + VEGETATION_KINDS  # not annotated, like AV2's background

# Road layout, lateral offsets d in metres (positive to the left of the ego's direction of travel).
SAME_DIRECTION_LANES = (0.0, 3.5)
ONCOMING_LANES = (7.0, 10.5)
BIKE_LANE = -2.6
PARKING_LANE = -4.5
SIDEWALKS = (-7.0, 13.5)

#: (category, length, width, height ranges in metres, speed range m/s, sampling weight) of moving agents.
AGENT_TYPES: tuple[tuple[str, tuple[float, float], tuple[float, float], tuple[float, float], tuple[float, float], float], ...] = (
    ("REGULAR_VEHICLE", (4.0, 5.0), (1.75, 2.0), (1.4, 1.8), (0.0, 15.0), 0.42),
    ("PEDESTRIAN", (0.5, 0.9), (0.5, 0.8), (1.5, 1.9), (0.0, 1.8), 0.24),
    ("BICYCLIST", (1.6, 1.9), (0.6, 0.8), (1.6, 1.9), (2.0, 7.0), 0.10),
    ("BUS", (11.0, 12.5), (2.5, 2.6), (3.0, 3.3), (0.0, 12.0), 0.08),
    ("BOX_TRUCK", (6.0, 8.0), (2.3, 2.5), (3.0, 3.6), (0.0, 12.0), 0.08),
    ("MOTORCYCLIST", (1.9, 2.3), (0.7, 0.9), (1.4, 1.7), (0.0, 15.0), 0.08),
)  # fmt: skip


def smoothstep(x: NDArray[np.float64]) -> NDArray[np.float64]:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class Terrain:
    """Ground height ``h(x, y)`` in the city frame: a tilt, long gentle waves and one smooth step."""

    base_m: float
    slope: NDArray[np.float64]  # (2,) dh/dx, dh/dy
    wave_amplitude_m: NDArray[np.float64]  # (W,)
    wave_vector: NDArray[np.float64]  # (W, 2) rad/m
    wave_phase: NDArray[np.float64]  # (W,)
    step_height_m: float
    step_normal: NDArray[np.float64]  # (2,) unit
    step_offset_m: float
    step_width_m: float
    origin_xy_m: NDArray[np.float64]  # (2,) keeps the maths local (city coordinates are thousands of metres)

    @classmethod
    def random(cls, rng: np.random.Generator, origin_xy_m: NDArray[np.float64]) -> Terrain:
        direction = rng.uniform(0, 2 * np.pi)
        wavelengths = rng.uniform(90, 260, 3)
        angles = rng.uniform(0, 2 * np.pi, 3)
        wave_vector = (2 * np.pi / wavelengths)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        # Each wave's steepest slope is amplitude * wavenumber: keep it under 1.5 %.
        amplitude = rng.uniform(0.3, 1.0, 3) * 0.015 / np.linalg.norm(wave_vector, axis=1)
        step_angle = rng.uniform(0, 2 * np.pi)
        return cls(
            base_m=float(rng.uniform(10, 60)),  # low enough that float16 raster heights keep 3 cm steps
            slope=rng.uniform(0.0, 0.025) * np.array([np.cos(direction), np.sin(direction)]),
            wave_amplitude_m=amplitude,
            wave_vector=wave_vector,
            wave_phase=rng.uniform(0, 2 * np.pi, 3),
            step_height_m=float(rng.uniform(-1.0, 1.0)),
            step_normal=np.array([np.cos(step_angle), np.sin(step_angle)]),
            step_offset_m=float(rng.uniform(-40, 40)),
            step_width_m=float(rng.uniform(15, 30)),
            origin_xy_m=np.asarray(origin_xy_m, dtype=np.float64),
        )

    def height_m(self, xy_m: NDArray[np.float64]) -> NDArray[np.float64]:
        local = np.asarray(xy_m, dtype=np.float64)[..., :2] - self.origin_xy_m
        h = self.base_m + local @ self.slope
        h = h + np.sin(local @ self.wave_vector.T + self.wave_phase) @ self.wave_amplitude_m
        u = (local @ self.step_normal - self.step_offset_m) / self.step_width_m
        return h + self.step_height_m * 0.5 * (1 + np.tanh(u))

    def gradient(self, xy_m: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.height_and_gradient(xy_m)[1]

    def height_and_gradient(self, xy_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``h`` and ``(dh/dx, dh/dy)`` together, sharing the work (the ray caster's inner loop)."""
        local = np.asarray(xy_m, dtype=np.float64)[..., :2] - self.origin_xy_m
        phase = local @ self.wave_vector.T + self.wave_phase
        u = (local @ self.step_normal - self.step_offset_m) / self.step_width_m
        tanh = np.tanh(u)
        height = self.base_m + local @ self.slope + np.sin(phase) @ self.wave_amplitude_m
        height = height + self.step_height_m * 0.5 * (1 + tanh)
        gradient = self.slope + (np.cos(phase) * self.wave_amplitude_m) @ self.wave_vector
        step = self.step_height_m * 0.5 * (1 - tanh * tanh) / self.step_width_m  # d/du tanh = 1 - tanh²
        return height, gradient + step[..., None] * self.step_normal


@dataclass(frozen=True)
class Trajectory:
    """Planar motion sampled on a time grid: position (city xy) and yaw, linearly interpolated."""

    times_s: NDArray[np.float64]  # (T,)
    xy_m: NDArray[np.float64]  # (T, 2)
    yaw_rad: NDArray[np.float64]  # (T,) unwrapped

    def at(self, t_s: float | NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        x = np.interp(t_s, self.times_s, self.xy_m[:, 0])
        y = np.interp(t_s, self.times_s, self.xy_m[:, 1])
        return np.stack([x, y], axis=-1), np.asarray(np.interp(t_s, self.times_s, self.yaw_rad), dtype=np.float64)

    @classmethod
    def static(cls, times_s: NDArray[np.float64], xy_m: NDArray[np.float64], yaw_rad: float) -> Trajectory:
        count = len(times_s)
        return cls(times_s, np.tile(np.asarray(xy_m, np.float64), (count, 1)), np.full(count, float(yaw_rad)))


@dataclass(frozen=True)
class SceneObject:
    """A box: an annotated agent (av2 category) or background (a structure or vegetation, BACKGROUND_KINDS).

    A box stands on the terrain, or floats ``base_height_m`` above it (a tree's canopy above its trunk).
    """

    category: str
    size_lwh_m: NDArray[np.float64]  # (3,)
    trajectory: Trajectory
    track_uuid: str
    intensity: int
    base_height_m: float = 0.0

    @property
    def annotated(self) -> bool:
        return self.category not in BACKGROUND_KINDS

    def city_SE3_object(self, terrain: Terrain, t_s: float) -> SE3:
        xy, yaw = self.trajectory.at(t_s)
        z = float(terrain.height_m(xy)) + self.base_height_m + self.size_lwh_m[2] / 2
        c, s = np.cos(float(yaw)), np.sin(float(yaw))
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return SE3(rotation, np.array([xy[0], xy[1], z]))


class Road:
    """Arc-length parametrisation of the ego's path, extended straight 400 m beyond both ends."""

    def __init__(self, ego: Trajectory) -> None:
        steps = np.linalg.norm(np.diff(ego.xy_m, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(steps)])
        moving = np.concatenate([[True], np.diff(s) > 1e-6])
        s, xy, yaw = s[moving], ego.xy_m[moving], ego.yaw_rad[moving]
        if len(s) < 2:  # the ego never moves: the road points along its heading
            s = np.array([0.0, 1.0])
            xy = np.stack([ego.xy_m[0], ego.xy_m[0] + [np.cos(ego.yaw_rad[0]), np.sin(ego.yaw_rad[0])]])
            yaw = np.array([ego.yaw_rad[0], ego.yaw_rad[0]])
        self._s, self._xy, self._yaw = s, xy, yaw

    def heading(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.interp(s, self._s, self._yaw)

    def point(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self._s, self._xy[:, 0])
        y = np.interp(s, self._s, self._xy[:, 1])
        xy = np.stack([x, y], axis=-1)
        before, after = s < self._s[0], s > self._s[-1]
        for mask, index in ((before, 0), (after, -1)):
            if np.any(mask):
                delta = (s[mask] - self._s[index])[..., None]
                direction = np.array([np.cos(self._yaw[index]), np.sin(self._yaw[index])])
                xy[mask] = self._xy[index] + delta * direction
        return xy

    def pose(self, s: NDArray[np.float64], d: NDArray[np.float64] | float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        heading = self.heading(s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        return self.point(s) + np.asarray(d)[..., None] * normal, heading


@dataclass(frozen=True)
class Scene:
    """Everything needed to render and annotate one log."""

    log_id: str
    city: str
    maneuver: Maneuver
    terrain: Terrain
    ego: Trajectory
    objects: tuple[SceneObject, ...]
    lidar_timestamps_ns: NDArray[np.int64]
    pose_timestamps_ns: NDArray[np.int64]
    start_ns: int
    map_min_xy_m: NDArray[np.float64]  # mapped area (ground raster is NaN outside it)
    map_max_xy_m: NDArray[np.float64]
    ground_intensity: int

    def time_s(self, timestamp_ns: int | NDArray[np.int64]) -> NDArray[np.float64]:
        return (np.asarray(timestamp_ns, dtype=np.int64) - self.start_ns) / 1e9

    def city_SE3_ego(self, timestamp_ns: int) -> SE3:
        """The ego pose: on the terrain, yawed along its path, pitched and rolled with the ground slope."""
        t = float(self.time_s(timestamp_ns))
        xy, yaw = self.ego.at(t)
        gradient = self.terrain.gradient(xy)
        normal = np.array([-gradient[0], -gradient[1], 1.0])
        normal /= np.linalg.norm(normal)
        c, s = np.cos(float(yaw)), np.sin(float(yaw))
        forward = np.array([c, s, gradient[0] * c + gradient[1] * s])
        forward /= np.linalg.norm(forward)
        left = np.cross(normal, forward)
        rotation = np.stack([forward, left, normal], axis=1)
        return SE3(rotation, np.array([xy[0], xy[1], float(self.terrain.height_m(xy))]))

    def city_SE3_object(self, index: int, timestamp_ns: int) -> SE3:
        return self.objects[index].city_SE3_object(self.terrain, float(self.time_s(timestamp_ns)))


def _random_uuid(rng: np.random.Generator) -> str:
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def log_id_for(seed: int, split: str, index: int) -> str:
    """A deterministic AV2-style log id (a version-4 UUID) for log ``index`` of ``split``."""
    digest = np.random.default_rng(np.random.SeedSequence([seed, *split.encode(), index, 7])).bytes(16)
    return str(uuid.UUID(bytes=digest, version=4))


def _ego_trajectory(rng: np.random.Generator, maneuver: Maneuver, duration_s: float, times_s: NDArray[np.float64]) -> Trajectory:
    t = times_s
    if maneuver == "straight":
        speed = rng.uniform(7, 13) + rng.uniform(-0.6, 0.6) * t
        yaw_rate = np.full_like(t, rng.uniform(-0.01, 0.01))
    elif maneuver == "turning":
        speed = rng.uniform(4, 8) + 0 * t
        yaw_rate = rng.choice([-1, 1]) * rng.uniform(0.25, 0.45) * smoothstep((t - 0.1 * duration_s) / (0.3 * duration_s))
    else:  # stopping: brake smoothly to a standstill at 70 % of the log, then wait
        speed = rng.uniform(5, 10) * (1 - smoothstep((t - 0.1 * duration_s) / (0.6 * duration_s)))
        yaw_rate = np.zeros_like(t)
    speed = np.maximum(speed, 0.0)
    yaw = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[1:] * np.diff(t))])
    velocity = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    origin = np.array([rng.uniform(1000, 6000), rng.uniform(1000, 4000)])
    xy = origin + np.concatenate([[[0.0, 0.0]], np.cumsum(velocity[1:] * np.diff(t)[:, None], axis=0)])
    # Shift so that the ego is at `origin` at t = 0.
    xy = xy - np.array([np.interp(0.0, t, xy[:, 0]), np.interp(0.0, t, xy[:, 1])]) + origin
    return Trajectory(t, xy, yaw)


def _speed_profile(rng: np.random.Generator, low: float, high: float, times_s: NDArray[np.float64], duration_s: float) -> NDArray[np.float64]:
    """Cruise, stop or start: v goes smoothly from v_a to v_b around a random time."""
    kind = rng.choice(["cruise", "cruise", "stop", "start"])
    cruise = rng.uniform(max(low, 0.3 * high), high)
    v_a, v_b = {"cruise": (cruise, cruise), "stop": (cruise, 0.0), "start": (0.0, cruise)}[kind]
    centre, width = rng.uniform(0, duration_s), rng.uniform(0.6, 2.0)
    return v_a + (v_b - v_a) * smoothstep((times_s - centre) / width + 0.5)


def _discs(size_lwh_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Centres (along the box's length, in its frame) and radius of discs that cover its footprint."""
    length, width = size_lwh_m[0], size_lwh_m[1]
    count = max(1, int(np.ceil(length / width)))
    centres = (np.arange(count) + 0.5) * length / count - length / 2
    return centres, float(np.hypot(width / 2, length / (2 * count)))


class _Placer:
    """Accepts boxes only if they never come within a margin of any box accepted before (at check times). Each footprint
    keeps its bounding box, so a candidate is compared disc by disc only with those within reach: the same decisions
    as comparing with all, in time that does not grow with a cluttered scene's static boxes."""

    def __init__(self, check_times_s: NDArray[np.float64], margin_m: float = 0.4) -> None:
        self.times = check_times_s
        self.margin = margin_m
        self.accepted: list[tuple[NDArray[np.float64], float]] = []  # (T or 1, D, 2) disc centres, radius
        self._boxes = np.empty((0, 4))  # (A, 4) min x, min y, max x, max y of the discs' union

    def _footprint(self, trajectory: Trajectory, size: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        xy, yaw = trajectory.at(self.times)
        offsets, radius = _discs(size)
        direction = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (T, 2)
        centres = xy[:, None, :] + offsets[None, :, None] * direction[:, None, :]
        if np.all(centres == centres[:1]):
            centres = centres[:1]
        return centres, radius

    def try_add(self, trajectory: Trajectory, size: NDArray[np.float64]) -> bool:
        centres, radius = self._footprint(trajectory, size)
        flat = centres.reshape(-1, 2)
        box = np.concatenate([flat.min(axis=0) - radius, flat.max(axis=0) + radius])
        near = np.flatnonzero(
            np.all(self._boxes[:, :2] < box[2:] + self.margin, axis=1) & np.all(self._boxes[:, 2:] > box[:2] - self.margin, axis=1)
        )
        for k in near:
            other, other_radius = self.accepted[k]
            gaps = np.linalg.norm(centres[:, :, None, :] - other[:, None, :, :], axis=-1)
            if np.any(gaps < radius + other_radius + self.margin):
                return False
        self.accepted.append((centres, radius))
        self._boxes = np.vstack([self._boxes, box[None]])
        return True


#: Where vegetation grows (lateral offset ranges, m): the verges between sidewalk and buildings, and the
#: yards behind the first row of buildings (where a gap between buildings lets the lidar see it).
VEGETATION_BANDS_M = ((-9.4, -7.8), (14.4, 15.9), (-24.0, -10.0), (16.5, 30.0))


def _add_vegetation(
    rng: np.random.Generator, ego_s0: float, static_at: Callable[..., Trajectory], add: Callable[..., bool], objects: list[SceneObject]
) -> bool:
    """One bush or tree (a canopy on a trunk) at a random free spot; False if the spot was taken."""
    low, high = VEGETATION_BANDS_M[rng.integers(len(VEGETATION_BANDS_M))]
    s, d = ego_s0 + rng.uniform(-70, 110), rng.uniform(low, high)
    yaw = rng.uniform(-np.pi, np.pi)
    if rng.uniform() < 0.5:
        size = np.array([rng.uniform(1.0, 6.0), rng.uniform(0.6, 1.8), rng.uniform(0.8, 2.5)])
        return add("BUSH", size, static_at(s, d, yaw), rng.uniform(20, 70))
    trunk_height_m = rng.uniform(1.8, 3.0)
    crown = rng.uniform(2.0, 5.0)
    canopy = np.array([crown, crown * rng.uniform(0.7, 1.0), rng.uniform(2.0, 5.0)])
    trajectory = static_at(s, d, yaw)
    # The canopy's footprint claims the space (the trunk stands inside it, so it needs no check of its own).
    if not add("CANOPY", canopy, trajectory, rng.uniform(20, 70), trunk_height_m):
        return False
    trunk = np.array([rng.uniform(0.25, 0.5)] * 2 + [trunk_height_m])
    objects.append(SceneObject("TRUNK", trunk, trajectory, _random_uuid(rng), int(rng.uniform(30, 90))))
    return True


def build_scene(config: SynthConfig, split: str, index: int) -> Scene:
    """Scene of log ``index`` of ``split``; deterministic in (seed, split, index)."""
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, *split.encode(), index]))
    log_id = log_id_for(config.seed, split, index)
    maneuver = MANEUVERS[index % len(MANEUVERS)]
    num_sweeps = config.sweeps_per_log
    duration_s = (num_sweeps - 1) * LIDAR_PERIOD_NS / 1e9
    start_ns = 315_000_000_000_000_000 + int(rng.integers(0, 10**15))
    jitter_ns = rng.integers(-300_000, 300_000, num_sweeps)
    jitter_ns[0] = 0
    lidar_ns = start_ns + np.arange(num_sweeps, dtype=np.int64) * LIDAR_PERIOD_NS + jitter_ns
    pose_grid = np.arange(start_ns - 50_000_000, lidar_ns[-1] + 50_000_000, POSE_PERIOD_NS, dtype=np.int64)
    pose_ns = np.unique(np.concatenate([pose_grid + 3_000_000, lidar_ns]))

    times = np.arange(-1.0, duration_s + 1.0 + TRAJECTORY_DT_S, TRAJECTORY_DT_S)
    ego = _ego_trajectory(rng, maneuver, duration_s, times)
    road = Road(ego)
    ego_s0 = float(np.interp(0.0, times, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ego.xy_m, axis=0), axis=1))])))
    terrain = Terrain.random(rng, ego.at(0.0)[0])
    check_times = np.linspace(0.0, duration_s, max(2, int(duration_s / 0.05) + 1))
    placer = _Placer(check_times)
    placer.try_add(ego, np.array([4.9, 1.95, 1.7]))  # the ego vehicle itself (its origin is the rear axle)

    objects: list[SceneObject] = []

    def add(category: str, size: NDArray[np.float64], trajectory: Trajectory, intensity: float, base_height_m: float = 0.0) -> bool:
        if not placer.try_add(trajectory, size):
            return False
        objects.append(
            SceneObject(category, size, trajectory, _random_uuid(rng), int(np.clip(intensity, 0, 255)), base_height_m)
        )
        return True

    def static_at(s: float, d: float, yaw_offset: float = 0.0) -> Trajectory:
        xy, heading = road.pose(np.array([s]), d)
        return Trajectory.static(times, xy[0], float(heading[0]) + yaw_offset)

    # Background structures along both sides of the road.
    for _ in range(config.num_structures):
        for _attempt in range(30):
            kind = rng.choice(STRUCTURE_KINDS, p=[0.5, 0.2, 0.3])
            side = rng.choice([-1, 1])
            s = ego_s0 + rng.uniform(-70, 110)
            if kind == "BUILDING":
                size = np.array([rng.uniform(8, 30), rng.uniform(8, 20), rng.uniform(5, 25)])
                d = -9.5 - size[1] / 2 if side < 0 else 16.0 + size[1] / 2
                intensity = rng.uniform(10, 60)
            elif kind == "WALL":
                size = np.array([rng.uniform(6, 25), 0.3, rng.uniform(1.5, 3.5)])
                d = -9.0 if side < 0 else 15.5
                intensity = rng.uniform(20, 60)
            else:
                size = np.array([0.3, 0.3, rng.uniform(4, 9)])
                d = -6.2 if side < 0 else 12.6
                intensity = rng.uniform(120, 230)
            if add(str(kind), size, static_at(s, d), intensity):
                break

    # Parked vehicles: annotated, never moving.
    for _ in range(config.num_parked_vehicles):
        for _attempt in range(30):
            size = np.array([rng.uniform(4.0, 5.0), rng.uniform(1.75, 2.0), rng.uniform(1.4, 1.8)])
            s = ego_s0 + rng.uniform(-40, 90)
            if add("REGULAR_VEHICLE", size, static_at(s, PARKING_LANE, rng.uniform(-0.05, 0.05)), rng.uniform(20, 90)):
                break

    # Moving agents: lane traffic both ways, cyclists, pedestrians walking along or across the road.
    weights = np.array([entry[-1] for entry in AGENT_TYPES])
    for _ in range(config.num_moving_agents):
        for _attempt in range(40):
            category, length, width, height, speeds, _ = AGENT_TYPES[rng.choice(len(AGENT_TYPES), p=weights / weights.sum())]
            size = np.array([rng.uniform(*length), rng.uniform(*width), rng.uniform(*height)])
            speed = _speed_profile(rng, speeds[0], speeds[1], times, duration_s)
            travelled = np.concatenate([[0.0], np.cumsum(speed[1:] * np.diff(times))])
            travelled -= np.interp(0.0, times, travelled)
            if category == "PEDESTRIAN" and rng.uniform() < 0.35:  # crossing the road
                s = ego_s0 + rng.uniform(8, 60)
                direction = rng.choice([-1, 1])
                d = (SIDEWALKS[0] if direction > 0 else SIDEWALKS[1]) + direction * travelled + rng.uniform(-1, 3) * direction
                xy, heading = road.pose(np.full_like(times, s), d)
                trajectory = Trajectory(times, xy, heading + direction * np.pi / 2)
            else:
                if category == "PEDESTRIAN":
                    lane, direction = SIDEWALKS[rng.integers(2)] + rng.uniform(-0.6, 0.6), rng.choice([-1, 1])
                elif category == "BICYCLIST":
                    lane, direction = BIKE_LANE, 1
                elif rng.uniform() < 0.5:
                    lane, direction = SAME_DIRECTION_LANES[rng.integers(2)], 1
                else:
                    lane, direction = ONCOMING_LANES[rng.integers(2)], -1
                # Start positions reach past the sensor range so that agents drive into and out of view.
                s = ego_s0 + rng.uniform(-60, 115) + direction * travelled
                xy, heading = road.pose(s, lane)
                trajectory = Trajectory(times, xy, np.unwrap(heading + (np.pi if direction < 0 else 0.0)))
            if add(category, size, trajectory, rng.uniform(5, 90)):
                break

    # Vegetation last, so that a dataset without it draws the same scene as before it existed.
    for _ in range(config.num_vegetation):
        for _attempt in range(30):
            if _add_vegetation(rng, ego_s0, static_at, add, objects):
                break

    ego_path = ego.at(np.linspace(0.0, duration_s, 50))[0]
    reach = config.lidar.max_range_m + 5.0
    return Scene(
        log_id=log_id,
        city=config.city,
        maneuver=maneuver,
        terrain=terrain,
        ego=ego,
        objects=tuple(objects),
        lidar_timestamps_ns=lidar_ns,
        pose_timestamps_ns=pose_ns,
        start_ns=int(start_ns),
        map_min_xy_m=ego_path.min(axis=0) - reach,
        map_max_xy_m=ego_path.max(axis=0) + reach,
        ground_intensity=int(rng.integers(3, 15)),
    )
