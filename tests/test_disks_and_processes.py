"""A full disk, a read-only store, and the resources and concurrency of runs: workers capped and stopped with their parent, identical runs at once, a second training of one artifact.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback (the helpers and fixtures they share are in conftest.py)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import (
    CONFIG,
    CPU,
    REPO,
    TINY_TRAIN,
    DatasetFactory,
    cli,
    h5_content,
    mini_workspace,
    wait_until,
)

from deflow_pipeline.errors import PipelineError
from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.references import train_artifact_id
from deflow_pipeline.specs import EvalConfig, InferConfig, TrainConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.stages.train import _worker_count, train
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

# -- a full disk, a read-only store ---------------------------------------------------------------------


def _mount(*args: str) -> None:
    done = subprocess.run(["mount", *args], capture_output=True, text=True)
    if done.returncode != 0:
        if os.environ.get("DEFLOW_REQUIRE_MOUNTS"):
            raise AssertionError(f"mount {' '.join(args)}: {done.stderr.strip()}")
        pytest.skip(f"cannot mount here ({done.stderr.strip()[:80]}); CI runs this as root")


@pytest.fixture
def small_disk(tmp_path: Path):
    folder = tmp_path / "disk"
    folder.mkdir()
    _mount("-t", "tmpfs", "-o", "size=3m", "tmpfs", str(folder))
    yield folder
    subprocess.run(["umount", "-l", str(folder)], check=False)


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_the_rerun_completes(make_dataset: DatasetFactory, small_disk: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    result = cli("--store", small_disk / "store", "--data-manifest", manifest, "preprocess", "--dataset", "synthetic",
                 "--split", "val", "--jobs", "2")
    assert result.returncode == 1, result.stderr
    assert "no space left on the device of" in result.stdout and "Traceback" not in result.stdout + result.stderr
    assert len(result.stderr.splitlines()) < 10
    assert not [p for p in small_disk.rglob("*") if ".tmp-" in p.name]
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    again = cli("--store", small_disk / "store", "--data-manifest", manifest, "preprocess", "--dataset", "synthetic", "--split", "val")
    assert again.returncode == 0 and "complete (2/2 logs done" in again.stdout


def test_a_full_disk_while_saving_a_checkpoint_is_one_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import deflow_pipeline.store.files as store_files

    model = SceneFlowModel(ModelConfig(voxel_size_m=3.2, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    monkeypatch.setattr(store_files.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10 << 20, 10 << 20, 1 << 20))
    with pytest.raises(PipelineError, match=r"no space left on the device of .* while writing .*last.pt \(1.0 MiB free"):
        save_checkpoint(tmp_path / "last.pt", make_checkpoint(model))
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_finished_artifacts_are_read_from_a_read_only_store(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    workspace, artifact = pairs
    infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    evaluate(EvalConfig(data=artifact.name, subset="all"), workspace, CPU)
    read_only = tmp_path / "read-only"
    read_only.mkdir()
    _mount("--bind", "-o", "ro", str(workspace.store.root), str(read_only))
    try:
        store = ["--store", str(read_only), "--data-manifest", str(workspace.data_manifest)]
        for command in (["preprocess", "--dataset", "synthetic", "--split", "val"],
                        ["infer", "--data", artifact.name, "--checkpoint", "ego-motion", "--device", "cpu"],
                        ["eval", "--data", artifact.name, "--subset", "all", "--device", "cpu"]):
            result = cli(*store, *command)
            assert result.returncode == 0, (command, result.stdout, result.stderr)
            assert "0 processed" in result.stdout
        result = cli(*store, "preprocess", "--dataset", "synthetic", "--split", "val", "--force")
        assert result.returncode == 2 and "cannot be written here (read-only)" in result.stderr and "Traceback" not in result.stderr
        assert "--force redoes 2 log(s)" in result.stderr and "not done" not in result.stderr, result.stderr
        # a presentation setting asks for the report to be drawn again: one line, not an OSError's traceback
        redraw = cli(*store, "eval", "--data", artifact.name, "--subset", "all", "--device", "cpu", "--set", "bev_pairs=3")
        assert redraw.returncode == 2 and "own files are to be written again" in redraw.stderr and "Traceback" not in redraw.stderr
    finally:
        subprocess.run(["umount", "-l", str(read_only)], check=False)


# -- resources and concurrency --------------------------------------------------------------------------


def test_workers_are_capped_by_the_cores() -> None:
    cores = len(os.sched_getaffinity(0))
    assert _worker_count(99999, torch.device("cpu"), announce=False) == cores
    assert _worker_count(None, torch.device("cpu"), announce=False) == 0
    assert _worker_count(1, torch.device("cpu"), announce=False) == 1


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_workers_stop_when_their_parent_is_killed(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({f"log-{k}": 12 for k in range(6)})
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(tmp_path / "store"), "--data-manifest", str(manifest),
               "preprocess", "--dataset", "synthetic", "--split", "val", "--jobs", "2"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    wait_until(lambda: len(list((tmp_path / "store").rglob(".*.h5.tmp-*"))) >= 2, "both workers at work", process)
    workers = [pid for child in _children(process.pid) for pid in [child, *_children(child)]]
    assert workers, "no worker processes found"
    process.send_signal(signal.SIGKILL)
    process.wait()
    # A worker that outlived its parent would go on writing the 12-pair log: it would not end by itself here.
    wait_until(lambda: not any(_alive(pid) for pid in workers), "the workers' end after their parent was killed", poll_s=0.2)


@pytest.mark.slow
def test_identical_forced_runs_at_once_both_succeed(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 6, "log-b": 6})
    reference = preprocess(CONFIG, Workspace.at(Store(tmp_path / "reference"), manifest))
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(tmp_path / "store"), "--data-manifest", str(manifest),
               "preprocess", "--dataset", "synthetic", "--split", "val", "--force"]
    processes = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO) for _ in range(2)]
    outputs = [process.communicate() for process in processes]
    assert [process.returncode for process in processes] == [0, 0], outputs
    artifact = tmp_path / "store" / "preprocess" / reference.artifact_id
    assert json.loads((artifact / "manifest.json").read_text())["status"] == "complete"
    for log_id in ("log-a", "log-b"):
        assert h5_content(artifact / "data" / f"{log_id}.h5") == h5_content(reference.artifact_path / "data" / f"{log_id}.h5")
    assert not [p for p in artifact.rglob("*") if ".tmp-" in p.name]


@pytest.mark.slow
def test_a_second_training_of_one_artifact_says_who_holds_it(mini: Path) -> None:
    workspace = mini_workspace(mini, "two-trainings")
    config = TrainConfig.model_validate({**TINY_TRAIN, "epochs": 20})
    (mini / "long.yaml").write_text(yaml.safe_dump({"train": {**TINY_TRAIN, "epochs": 20}}))
    artifact = workspace.store.root / "train" / train_artifact_id(config, workspace)
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(workspace.store.root), "--data-manifest",
               str(workspace.data_manifest), "train", "--config", str(mini / "long.yaml"), "--device", "cpu"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        wait_until((artifact / "metrics.jsonl").is_file, "the first training's log", process)
        second = train(config, workspace, CPU)
        assert second.status != "complete" and f"is being written by process {process.pid}" in second.failed["model"]
    finally:
        process.kill()
        process.wait()
    lines = [json.loads(line) for line in (artifact / "metrics.jsonl").read_text().splitlines()]
    steps = [entry["step"] for entry in lines if entry["kind"] == "train"]
    assert steps == sorted(set(steps))  # one writer: no step logged twice
