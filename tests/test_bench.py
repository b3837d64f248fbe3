"""The GPU check script runs on CPU too (what needs CUDA reported as skipped) and prints the JSON it promises."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
GENERATOR = {"seed": 3, "logs": {"train": 1}, "sweeps_per_log": 4, "num_structures": 4,
             "lidar": {"azimuth_steps": 180, "num_beams": 16}}  # fmt: skip


@pytest.mark.slow
def test_the_gpu_check_runs_on_cpu_and_reports_every_part(tmp_path: Path) -> None:
    # The check's logic on a small model (the demo's 1 m pillars) and tiny data, with no deadline: its timings are
    # the benchmark's business (bench/gpu_check.sh), never this test's. GPU_CHECK_TIMEOUT_S=0: no time limit.
    manifest = tmp_path / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"tiny": {"kind": "synthetic", "generator": GENERATOR}}}))
    out = tmp_path / "check.json"
    done = subprocess.run([str(REPO / "bench" / "gpu_check.sh"), "--quick", "--device", "cpu", "--train-seconds", "1", "--batch", "1",
                           "--model-from", str(REPO / "pipelines" / "demo.yaml"), "--data-manifest", str(manifest),
                           "--demo-dataset", "tiny", "--store", str(tmp_path / "store"), "--out", str(out)],
                          capture_output=True, text=True, cwd=tmp_path, env={**os.environ, "GPU_CHECK_TIMEOUT_S": "0"})
    assert done.returncode == 0, done.stderr[-3000:]
    printed = json.loads(done.stdout)
    assert printed == json.loads(out.read_text())
    assert printed["device"] == "cpu" and printed["paper"]["fps"] == 20.49 and printed["model"]["voxel_size_m"] == 1.0
    fp32 = printed["fp32_compile_off"]
    assert fp32["inference_pairs_per_s"] > 0 and fp32["train_pairs_per_s"] > 0 and fp32["train_peak_mib"] is None
    assert all(printed[key] == "skipped: needs CUDA" for key in ("fp32_compile_on", "bf16_compile_off", "bf16_compile_on"))
    excerpt, demo = printed["training"]
    for run in (excerpt, demo):
        assert run["stopped_by_signal"] and run["steps"] >= 1 and run["pairs_per_s"] > 0 and run["loss_first"] > 0, run
    assert excerpt["data"] == "av2-sample/val" and demo["data"] == "tiny/train"
