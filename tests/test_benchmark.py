"""The benchmark is a fair comparison (its runs differ only where an ablation says), its scenes have AV2's mix
of static and moving points, and the statistics that say so count what they claim."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from split_stats import split_stats  # bench/split_stats.py (pytest puts bench/ on the path)

from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.pipeline import pipeline_steps
from deflow_pipeline.specs import EvalConfig, TrainConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.lidar import RayPattern, render_sweep
from deflow_pipeline.synth.scene import VEGETATION_KINDS, Trajectory, _discs, _Placer, build_scene
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
BENCHMARK = REPO / "pipelines" / "benchmark"
EVALS = ("report", "train-fit", "report-deltaflow", "train-fit-deltaflow")  # the eval configs; every other file is a run
#: What each benchmark run may change against the headline DeFlow run; everything else must be equal.
ABLATED = {"model", "loss", "seed"}
#: The elements of the authors' recipe the FastFlow3D recipe runs change, one each.
RECIPE = {"weight_init", "grad_clip_norm", "invalid_points"}
#: DeltaFlow's benchmark recipe against DeFlow's: PyTorch's init (or the authors'), the authors' clipping rule, every
#: pair an epoch (the history padded as evaluation pads it), and the equal-compute run's epochs.
DELTAFLOW_RECIPE = {"weight_init", "grad_clip_norm", "grad_clip_sum_norm", "train_windows", "epochs"}


def _runs() -> dict[str, TrainConfig]:
    return {path.stem: TrainConfig.load(path) for path in sorted(BENCHMARK.glob("*.yaml")) if path.stem not in EVALS}


def test_every_benchmark_run_shares_data_budget_and_optimiser_and_the_report_scores_each_on_unseen_data() -> None:
    runs = _runs()
    reference = runs["deflow"].identity()
    generator = yaml.safe_load((REPO / "data_manifest.yaml").read_text())["datasets"]["bench"]["generator"]
    pairs = generator["logs"]["train"] * (generator["sweeps_per_log"] - 1)  # DeFlow's pairs; padded windows: as many
    for name, config in runs.items():
        differing = {key for key, value in config.identity().items() if reference.get(key) != value}
        grid = config.model.point_cloud_range_m
        if name.startswith(("deltaflow", "deflow-z8")):
            # DeltaFlow's grid is DeFlow's in x-y, z ±8 m (four stride-2 levels need 16 voxels); deflow-z8 is DeFlow on
            # that z range, so the two face the same points. Every DeltaFlow epoch reads every pair (padded history).
            assert differing <= ABLATED | DELTAFLOW_RECIPE, (name, differing)
            assert grid == (-32.0, -32.0, -8.0, 32.0, 32.0, 8.0), name
            assert config.model.voxel_size_m == (0.5 if name == "deltaflow-0.5m" else 1.0), name
            if config.model.num_frames > 2:
                assert config.train_windows == "padded" and config.clip_norm_of_mean == 2.5, name
            steps = pairs // config.effective_batch_size * config.epochs
            deflow_steps = pairs // runs["deflow"].effective_batch_size * runs["deflow"].epochs
            assert steps == (1100 if name == "deltaflow-equal-compute" else deflow_steps), name
            continue
        assert config.model.voxel_size_m == runs["deflow"].model.voxel_size_m  # "at the same resolution"
        assert differing <= ABLATED | RECIPE | {"pseudolabels", "seflow"}, (name, differing)
        assert grid == runs["deflow"].model.point_cloud_range_m
    assert {runs[name].model.num_frames for name in runs if name.startswith("deltaflow-2frames")} == {2}
    assert {runs[name].model.num_frames for name in runs if name.startswith("deltaflow") and "2frames" not in name} == {5}
    assert {runs[name].loss for name in runs if name.startswith("deltaflow-deflow-loss")} == {"deflow"}
    assert {(runs[name].weight_init, runs[name].model.head_norm) for name in runs if name.startswith("deltaflow-authors-init")} == {  # type: ignore[union-attr]
        ("xavier_uniform", "per_sample")}
    headlines = ("deflow", "fastflow3d", "fastflow3d-pytorch-init", "deflow-z8", "deltaflow", "deltaflow-2frames", "deltaflow-deflow-loss",
                 "deltaflow-authors-init")
    for headline in headlines:  # three seeds each: the spread verdicts are read against
        assert [runs[name].seed for name in (headline, f"{headline}-seed1", f"{headline}-seed2")] == [0, 1, 2]
    assert [runs[name].model.gru_iterations for name in ("deflow-gru2", "deflow", "deflow-gru8")] == [2, 4, 8]
    baseline = runs["fastflow3d"].identity()
    changed = {name: {key for key, value in config.identity().items() if baseline.get(key) != value}
               for name, config in runs.items() if name.startswith("fastflow3d-") and "seed" not in name}
    assert sorted(changed.values(), key=sorted) == [{"grad_clip_norm"}, {"invalid_points"}, {"weight_init"}], changed
    assert {runs[name].loss for name in ("fastflow3d", "linear-zeroflow-loss", "linear-deflow-loss")} == {"fastflow3d", "zeroflow", "deflow"}

    report = EvalConfig.load(BENCHMARK / "report.yaml")
    assert sorted(Path(run).stem for run in report.runs) == sorted(runs)
    deltaflow_report = EvalConfig.load(BENCHMARK / "report-deltaflow.yaml")
    assert sorted(Path(run).stem for run in deltaflow_report.runs) == sorted(n for n in runs if n.startswith(("deltaflow", "deflow-z8")))
    assert deltaflow_report.model_dump() == report.model_copy(update={"runs": deltaflow_report.runs, "name": "report-deltaflow"}).model_dump()
    fit = EvalConfig.load(BENCHMARK / "train-fit.yaml")
    assert fit.data == "bench/train" and {Path(run).stem for run in fit.runs} <= set(runs)
    assert report.data == "bench-holdout/val" and {config.val_data for config in runs.values()} == {"bench/val"}
    datasets = yaml.safe_load((REPO / "data_manifest.yaml").read_text())["datasets"]
    seen, unseen = datasets["bench"]["generator"], datasets["bench-holdout"]["generator"]
    assert {key for key in seen.keys() | unseen.keys() if seen.get(key) != unseen.get(key)} == {"seed", "logs"}
    assert {config.train_data for config in runs.values()} == {"bench/train"}
    makefile = (REPO / "Makefile").read_text()
    listed = re.search(r"BENCH_RUNS = ((?:.*\\\n)*.*)", makefile)
    assert listed is not None and sorted(listed.group(1).replace("\\\n", " ").split()) == sorted(runs)
    # Every file is a valid pipeline (the SeFlow run chains its pseudo-labels).
    workspace = Workspace.at(Store(REPO / "no-store"), REPO / "data_manifest.yaml")
    steps = pipeline_steps(BENCHMARK / "seflow.yaml", workspace)
    assert steps[-1].stage == "train" and "pseudolabel" in steps[-1].needs and "pseudolabel" in [step.key for step in steps[:-1]]


@pytest.mark.slow
def test_the_benchmark_generator_draws_avs_mix_of_static_clutter_and_few_movers() -> None:
    generator = yaml.safe_load((REPO / "data_manifest.yaml").read_text())["datasets"]["bench"]["generator"]
    config = SynthConfig(**{**generator, "logs": {"train": 3}})
    pattern = RayPattern.build(config.lidar)
    moving = static = background = 0
    for index in range(3):
        scene = build_scene(config, "train", index)
        sweep = render_sweep(scene, pattern, config.lidar, int(scene.lidar_timestamps_ns[2]), np.random.default_rng(0))
        close = np.all(np.abs(sweep.xyz_ego_m[:, :2]) <= 35, axis=1) & (sweep.hit_object >= 0)
        for k in sweep.hit_object[close]:
            obj = scene.objects[k]
            if not obj.annotated:
                background += 1
            else:
                xy, _ = obj.trajectory.at(np.array([0.19, 0.21]))
                moving += np.linalg.norm(xy[1] - xy[0]) / 0.02 > 0.5
                static += np.linalg.norm(xy[1] - xy[0]) / 0.02 <= 0.5
    total = moving + static + background
    # AV2's excerpt: 11 % foreground, 2.4 % moving; the demo's scenes: 59 % and 36 %.
    assert 0.05 < (moving + static) / total < 0.25 and moving / total < 0.06 and background > 3 * (moving + static)


def test_vegetation_is_background_and_trees_hold_their_canopies_up() -> None:
    config = SynthConfig(seed=4, sweeps_per_log=2, num_moving_agents=4, num_vegetation=150, lidar={"azimuth_steps": 400})
    scene = build_scene(config, "train", 0)
    kinds = {obj.category for obj in scene.objects}
    assert set(VEGETATION_KINDS) <= kinds
    assert not any(obj.annotated for obj in scene.objects if obj.category in VEGETATION_KINDS)
    sweep = render_sweep(scene, RayPattern.build(config.lidar), config.lidar, int(scene.lidar_timestamps_ns[0]), np.random.default_rng(0))
    ego = scene.city_SE3_ego(int(scene.lidar_timestamps_ns[0]))
    points_city = ego.transform_points(sweep.xyz_ego_m)
    height_above_ground = points_city[:, 2] - scene.terrain.height_m(points_city[:, :2])
    for k, obj in enumerate(scene.objects):
        hits = sweep.hit_object == k
        if obj.category == "CANOPY" and hits.any():
            assert height_above_ground[hits].min() > obj.base_height_m - 0.1  # nothing under a canopy is canopy
    trunks = [obj for obj in scene.objects if obj.category == "TRUNK"]
    canopies = [obj for obj in scene.objects if obj.category == "CANOPY"]
    assert len(trunks) == len(canopies) and all(t.size_lwh_m[2] == pytest.approx(c.base_height_m) for t, c in zip(trunks, canopies))


def test_the_placer_s_shortcut_accepts_exactly_what_comparing_every_pair_accepts() -> None:
    rng = np.random.default_rng(0)
    times = np.linspace(0.0, 1.0, 21)
    fast, slow = _Placer(times), _Placer(times)
    slow_accepted: list[tuple[np.ndarray, float]] = []

    def slow_try_add(trajectory: Trajectory, size: np.ndarray) -> bool:  # the definition: every pair, every time
        xy, yaw = trajectory.at(times)
        offsets, radius = _discs(size)
        direction = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
        centres = xy[:, None, :] + offsets[None, :, None] * direction[:, None, :]
        for other, other_radius in slow_accepted:
            if np.any(np.linalg.norm(centres[:, :, None] - other[:, None], axis=-1) < radius + other_radius + slow.margin):
                return False
        slow_accepted.append((centres, radius))
        return True

    decisions = []
    for _ in range(400):
        size = np.array([rng.uniform(0.3, 12), rng.uniform(0.3, 3), 1.5])
        start, yaw = rng.uniform(-40, 40, 2), rng.uniform(-np.pi, np.pi)
        velocity = rng.uniform(-12, 12, 2) if rng.uniform() < 0.3 else np.zeros(2)
        trajectory = Trajectory(times, start + times[:, None] * velocity, np.full(len(times), yaw))
        decisions.append((fast.try_add(trajectory, size), slow_try_add(trajectory, size)))
    assert all(a == b for a, b in decisions)
    assert 20 < sum(a for a, _ in decisions) < 380  # both outcomes were exercised


@pytest.fixture(scope="module")
def excerpt_pairs(excerpt_val: Path) -> Path:
    return excerpt_val


def test_split_statistics_count_av2s_own_dynamic_flags_on_the_excerpt(excerpt_pairs: Path) -> None:
    stats = split_stats(excerpt_pairs)
    (pair,) = [pair for path in sorted((excerpt_pairs / "data").rglob("*.h5")) for pair in iter_pairs(path)]
    close = pair.labels.is_valid & np.all(np.abs(pair.pc0_ego1_m[:, :2]) <= 35, axis=1)
    # av2's is_dynamic flag (made by av2's own recipe from the same labels) agrees with the speed rule.
    assert stats.dynamic_share * stats.scored_points_per_pair == pytest.approx(int(pair.av2_truth.is_dynamic[close].sum()))
    assert stats.pairs == 1 and stats.raw_points_per_sweep == pair.sweep0.num_points_raw
    assert 0.05 < stats.foreground_share < 0.2 and 0.01 < stats.dynamic_share < 0.05
    assert max(stats.category_share_of_foreground, key=stats.category_share_of_foreground.get) == "REGULAR_VEHICLE"
    assert sum(stats.speed_share_of_dynamic.values()) == pytest.approx(1.0)
    # The points a ±3 m grid never predicts: counted in the ego frame of t1, over the same scored points.
    high = close & (pair.pc0_ego1_m[:, 2] > 3.0)
    assert stats.above_grid_share * stats.scored_points_per_pair == pytest.approx(int(high.sum())) and high.sum() > 100
    assert stats.above_grid_static_share == pytest.approx(1 - int(pair.av2_truth.is_dynamic[high].sum()) / int(high.sum()))


def test_split_statistics_of_a_world_where_nothing_moves(tmp_path: Path) -> None:
    manifest = tmp_path / "data_manifest.yaml"
    generator = {"seed": 2, "logs": {"val": 1}, "sweeps_per_log": 3, "num_moving_agents": 0, "num_parked_vehicles": 6,
                 "lidar": {"azimuth_steps": 300, "num_beams": 32}}
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"still": {"kind": "synthetic", "generator": generator}}}))
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    synth("still", workspace)
    stats = split_stats(preprocess(PreprocessConfig(dataset="still", split="val"), workspace).artifact_path)
    assert stats.pairs == 2 and stats.dynamic_share == 0.0 and stats.foreground_share > 0
    assert set(stats.category_share_of_foreground) == {"REGULAR_VEHICLE"}
