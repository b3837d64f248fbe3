"""Benchmark the synthetic AV2 log generator; prints one JSON object.

Renders and writes logs at the default settings (64 beams, 1500 firings per beam and revolution, 100 m):
seconds per sweep in one process, points per sweep, and the whole `synth` stage with --jobs workers.

    python bench/synth.py [--sweeps 20] [--logs 4] [--jobs 2] [--generator-of bench]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.lidar import RayPattern, render_sweep
from deflow_pipeline.synth.scene import build_scene
from deflow_pipeline.synth.writer import write_log
from deflow_pipeline.workspace import Workspace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=20)
    parser.add_argument("--logs", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--generator-of", metavar="DATASET", default=None,
                        help="the generator settings of this data_manifest.yaml dataset (e.g. bench) instead of the defaults")
    args = parser.parse_args()
    settings = {}
    if args.generator_of:
        settings = yaml.safe_load(Path("data_manifest.yaml").read_text())["datasets"][args.generator_of]["generator"]
    generator = {**settings, "sweeps_per_log": args.sweeps, "logs": {"train": args.logs}}
    config = SynthConfig(**generator)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        started = time.perf_counter()
        scene = build_scene(config, "train", 0)
        scene_s = time.perf_counter() - started

        pattern = RayPattern.build(config.lidar)
        render_times, points = [], []
        for timestamp in scene.lidar_timestamps_ns[:5]:
            started = time.perf_counter()
            sweep = render_sweep(scene, pattern, config.lidar, int(timestamp), np.random.default_rng(0))
            render_times.append(time.perf_counter() - started)
            points.append(len(sweep.xyz_ego_m))

        started = time.perf_counter()
        write_log(scene, config, root / "one" / scene.log_id, labelled=True)
        log_s = time.perf_counter() - started

        manifest = root / "data_manifest.yaml"
        manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"bench": {"kind": "synthetic", "generator": generator}}}))
        started = time.perf_counter()
        result = synth("bench", Workspace.at(Store(root / "store"), manifest), RunOptions(jobs=args.jobs))
        stage_s = time.perf_counter() - started
        assert result.status == "complete", result.failed
        size_mib = result.manifest.size_bytes / 2**20

    total_sweeps = args.logs * args.sweeps
    print(
        json.dumps(
            {
                "benchmark": "synth",
                "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
                "settings": {"beams": config.lidar.num_beams, "azimuth_steps": config.lidar.azimuth_steps,
                             "max_range_m": config.lidar.max_range_m, "objects_in_scene": len(scene.objects)},
                "scene_build_s": round(scene_s, 3),
                "render_s_per_sweep": round(float(np.median(render_times)), 3),
                "points_per_sweep": int(np.median(points)),
                "log_write_s_per_sweep_one_process": round(log_s / args.sweeps, 3),
                "stage_logs": args.logs,
                "stage_sweeps": total_sweeps,
                f"stage_s_jobs{args.jobs}": round(stage_s, 2),
                "stage_s_per_sweep": round(stage_s / total_sweeps, 3),
                "output_mib_per_sweep": round(size_mib / total_sweeps, 2),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
