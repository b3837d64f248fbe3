"""Resuming, sharding and parallel runs of the preprocess stage all give the same artifact."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import DatasetFactory, h5_content
from tiled import materialize  # bench/tiled.py (pytest puts bench/ on the path)

from deflow_pipeline.contracts import av2log
from deflow_pipeline.datasets import Shard
from deflow_pipeline.faults import FAULT_VARIABLE
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.store.files import temporary_path
from deflow_pipeline.workspace import Workspace

CONFIG = PreprocessConfig(dataset="synthetic", split="val")


def artifact_content(artifact_dir: Path) -> dict[str, object]:
    return {path.name: h5_content(path) for path in sorted((artifact_dir / "data").glob("*.h5"))}


@pytest.mark.slow
def test_killed_run_resumes_to_identical_content(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({f"log-{k}": 5 for k in range(3)})  # the kill is placed exactly: short logs suffice
    reference = preprocess(CONFIG, Workspace.at(Store(tmp_path / "reference"), manifest))
    assert reference.status == "complete"

    store = tmp_path / "killed"
    command = [
        sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
        "preprocess", "--dataset", "synthetic", "--split", "val",
    ]  # fmt: skip
    data_dir = store / "preprocess" / reference.artifact_id / "data"
    # Killed (SIGKILL) right after the first group of the second log: one log done (5 sweeps), one half-written.
    killed = subprocess.run(command, capture_output=True, text=True, env={**os.environ, FAULT_VARIABLE: "group-written:6"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]

    artifact = store / "preprocess" / reference.artifact_id
    assert list(data_dir.glob(".log-1.h5.tmp-*")), "a half-written temporary was expected"
    assert not (data_dir / "log-1.h5").exists()
    killed = preprocess(CONFIG, Workspace.at(Store(store), manifest))
    assert killed.status == "complete"
    assert killed.skipped == ("log-0",) and "log-1" in killed.processed
    assert not list(artifact.rglob("*.tmp-*"))
    assert artifact_content(artifact) == artifact_content(reference.artifact_path)
    for path in (artifact / "data").glob("*.h5"):  # byte for byte, too: no timestamps in the files
        assert path.read_bytes() == (reference.artifact_path / "data" / path.name).read_bytes()
    assert (artifact / "index.parquet").read_bytes() == (reference.artifact_path / "index.parquet").read_bytes()


@pytest.mark.slow
def test_temporaries_a_killed_run_left_go_when_the_stage_next_runs(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    """A killed `--force` leaves the temporary of a log that is still done (its old file is intact): the next
    run, which redoes nothing, removes it; a temporary a live process is writing stays."""
    manifest = make_dataset({f"log-{k}": 5 for k in range(3)})
    store = tmp_path / "store"
    first = preprocess(CONFIG, Workspace.at(Store(store), manifest))
    data_dir = first.artifact_path / "data"
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
               "preprocess", "--dataset", "synthetic", "--split", "val", "--force"]  # fmt: skip
    killed = subprocess.run(command, capture_output=True, text=True, env={**os.environ, FAULT_VARIABLE: "group-written:6"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    (left,) = data_dir.glob(".log-1.h5.tmp-*")
    aged = data_dir / ".log-2.h5.tmp-0a1b2c3d"  # named as an older version named them: no writer recorded
    aged.write_bytes(b"x")
    os.utime(aged, (0, 0))
    live = temporary_path(data_dir / "log-0.h5")  # as named while this (live) process writes it
    live.write_bytes(b"partial")
    again = preprocess(CONFIG, Workspace.at(Store(store), manifest))
    assert again.processed == () and again.status == "complete"
    assert not left.exists() and not aged.exists() and live.exists()
    assert sorted(path.name for path in first.artifact_path.rglob("*.tmp-*")) == [live.name]


def test_rerun_skips_done_logs_and_force_redoes_them(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    first = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    path = first.artifact_path / "data" / "log-a.h5"
    mtime = path.stat().st_mtime_ns
    second = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    assert second.artifact_id == first.artifact_id
    assert second.processed == () and second.skipped == ("log-a", "log-b",)
    assert path.stat().st_mtime_ns == mtime
    forced = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest), RunOptions(force=True))
    assert sorted(forced.processed) == ["log-a", "log-b"]
    assert path.stat().st_mtime_ns != mtime


def test_damaged_output_file_is_redone(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3})
    first = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    path = first.artifact_path / "data" / "log-a.h5"
    path.write_bytes(path.read_bytes()[:1000])  # a done log whose file no longer matches its record
    again = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    assert again.processed == ("log-a",) and again.status == "complete"


def test_failed_log_is_redone_after_repair(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    sweep = sorted((manifest.parent / "sensor/val/log-b/sensors/lidar").glob("*.feather"))[1]
    good_bytes = sweep.read_bytes()
    materialize(sweep).write_bytes(good_bytes[:500])
    first = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    assert first.status == "failed" and list(first.failed) == ["log-b"]
    sweep.write_bytes(good_bytes)
    second = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    assert second.processed == ("log-b",) and second.skipped == ("log-a",)
    assert second.status == "complete"


@pytest.mark.slow
def test_shards_cover_every_log_once_and_match_a_single_run(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    logs = {f"log-{k}": 2 + k % 2 for k in range(5)}
    manifest = make_dataset(logs)
    whole = preprocess(CONFIG, Workspace.at(Store(tmp_path / "whole"), manifest))
    seen: list[str] = []
    for index in range(3):
        result = preprocess(CONFIG, Workspace.at(Store(tmp_path / "sharded"), manifest), RunOptions(shard=Shard(index, 3)))
        seen += result.processed
        assert result.status == ("complete" if index == 2 else "incomplete")
    assert sorted(seen) == sorted(logs)
    sharded_dir = tmp_path / "sharded" / "preprocess" / whole.artifact_id
    assert artifact_content(sharded_dir) == artifact_content(whole.artifact_path)


@pytest.mark.slow
def test_parallel_jobs_give_the_same_files(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({f"log-{k}": 3 for k in range(3)})
    serial = preprocess(CONFIG, Workspace.at(Store(tmp_path / "serial"), manifest), RunOptions(jobs=1))
    parallel = preprocess(CONFIG, Workspace.at(Store(tmp_path / "parallel"), manifest), RunOptions(jobs=2))
    assert parallel.status == "complete" and sorted(parallel.processed) == ["log-0", "log-1", "log-2"]
    assert artifact_content(parallel.artifact_path) == artifact_content(serial.artifact_path)


def test_each_input_file_is_read_once_per_log(make_dataset: DatasetFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    manifest = make_dataset({"log-a": 8})
    reads: list[str] = []
    original_read = av2log.read_feather
    original_raster = av2log.GroundHeightLayer.from_file

    def counting_read(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()):
        reads.append(path.name)
        return original_read(path, columns, optional)

    def counting_raster(map_dir: Path):
        reads.append("ground raster")
        return original_raster(map_dir)

    monkeypatch.setattr(av2log, "read_feather", counting_read)
    monkeypatch.setattr(av2log.GroundHeightLayer, "from_file", counting_raster)
    result = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest))
    assert result.manifest.items["log-a"].details["num_pairs"] == 7
    assert reads.count("city_SE3_egovehicle.feather") == 1
    assert reads.count("annotations.feather") == 1
    assert reads.count("ground raster") == 1
    sweep_reads = [name for name in reads if name[0].isdigit()]
    assert len(sweep_reads) == 8 == len(set(sweep_reads))


def test_artifact_id_follows_config_and_dataset(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 2})
    store = Store(tmp_path)
    base = preprocess(CONFIG, Workspace.at(store, manifest)).artifact_id
    assert preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(store, manifest)).artifact_id == base
    other = PreprocessConfig(dataset="synthetic", split="val", ground_height_threshold_m=0.25)
    assert preprocess(other, Workspace.at(store, manifest)).artifact_id != base
    text = manifest.read_text().replace("    root: .\n", "    root: .\n    version: '2'\n")
    manifest.write_text(text)
    version_2 = preprocess(CONFIG, Workspace.at(store, manifest)).artifact_id
    assert version_2 != base
    # The root is not part of the identity: the same data elsewhere gives the same id.
    moved = tmp_path / "moved"
    os.rename(manifest.parent, moved)
    assert preprocess(CONFIG, Workspace.at(store, moved / "data_manifest.yaml")).artifact_id == version_2


@pytest.mark.slow
def test_concurrent_shard_processes_share_one_artifact(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    """Two cluster tasks writing one artifact at once: per-log records and a locked manifest keep both."""
    manifest = make_dataset({f"log-{k}": 4 for k in range(4)})
    store = tmp_path / "store"
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(manifest),
               "preprocess", "--dataset", "synthetic", "--split", "val", "--shard"]  # fmt: skip
    processes = [subprocess.Popen([*command, f"{k}/2"], stdout=subprocess.PIPE, text=True) for k in range(2)]
    outputs = [process.communicate()[0] for process in processes]
    assert [process.returncode for process in processes] == [0, 0], outputs
    whole = preprocess(CONFIG, Workspace.at(Store(tmp_path / "whole"), manifest))
    artifact = store / "preprocess" / whole.artifact_id
    manifest_json = json.loads((artifact / "manifest.json").read_text())
    assert manifest_json["status"] == "complete"
    assert artifact_content(artifact) == artifact_content(whole.artifact_path)


@pytest.mark.slow
def test_jobs_are_capped_at_the_cores_with_a_warning(make_dataset: DatasetFactory, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import os

    from deflow_pipeline.kernel import RunOptions, job_count

    cores = len(os.sched_getaffinity(0))
    assert job_count("preprocess", 1000, 3) == min(3, cores) and job_count("preprocess", 2, 1) == 1
    assert f"preprocess: --jobs 1000 is more than the {cores} core(s) here; using {cores}" in capsys.readouterr().err
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    run = preprocess(CONFIG, Workspace.at(Store(tmp_path), manifest), RunOptions(jobs=1000))
    assert run.status == "complete" and "--jobs 1000 is more than" in capsys.readouterr().err
