"""Stages on a real SLURM (Debian's 22.05 on localhost, started by ../shared/tools/slurm): arrays over shards,
a failing shard re-submitted alone, an artifact equal to a local run's, and a 2-task training that requeues.

Where SLURM cannot start (no root, no apt, ports taken) the tests skip with the reason; the sharding and
merging logic they rely on is tested without SLURM in test_preprocess_resume and here (scripts, re-submission).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
import yaml
from conftest import REPO, SHARED, VAL_LOG, wait_until, write_manifest
from tiled import tile_log  # bench/tiled.py (pytest puts bench/ on the path)

from deflow_pipeline.datasets import Shard
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.model.checkpoints import read_checkpoint
from deflow_pipeline.slurm import SlurmConfig, read_submissions, submit
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

# What these tests start (dry runs that leave their scripts for the reader, torchrun's log folders) stays in each test's own folder.
pytestmark = pytest.mark.usefixtures("own_tmpdir")

# One cluster per machine (fixed ports): `make test` runs with --dist loadfile, so this file stays on one worker.
START = SHARED / "tools" / "slurm" / "start_slurm.sh"
STOP = SHARED / "tools" / "slurm" / "stop_slurm.sh"
LOGS = [f"log-{k}" for k in range(4)]
MINI = {"seed": 11, "logs": {"train": 2}, "sweeps_per_log": 5, "num_structures": 6, "lidar": {"azimuth_steps": 240, "num_beams": 32}}
TRAIN = {
    "train_data": "synthetic/val", "val_data": "synthetic/val",
    "model": {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2},
    "learning_rate": 1e-3, "epochs": 2, "effective_batch_size": 2, "batch_size_per_device": 1,
    "checkpoint_every_steps": 1, "log_every_steps": 1,
}  # fmt: skip


@pytest.fixture(scope="module")
def cluster() -> Iterator[dict[str, str]]:
    """A running single-node SLURM; the environment that reaches it."""
    if not START.is_file() and not os.environ.get("DEFLOW_REQUIRE_SLURM"):  # a clone alone: a developer's scripts
        pytest.skip(f"SLURM cannot start here: the scripts that start a local one ({START.parent}) are not beside this clone")
    if shutil.which("apt-get") is None and shutil.which("slurmctld") is None and not os.environ.get("DEFLOW_REQUIRE_SLURM"):
        pytest.skip("SLURM cannot start here: no slurmctld and no apt-get to install it")
    # munged wants every folder above its socket searchable by all: pytest's own temporary folders are not.
    folder = Path(tempfile.mkdtemp(prefix="deflow-slurm-", dir="/tmp"))
    folder.chmod(0o755)
    env = {**os.environ, "LOCAL_SLURM_CPUS": "8", "LOCAL_SLURM_MINJOBAGE": "5", "SLURM_CONF": str(folder / "slurm.conf")}
    for attempt in range(3):  # a cluster stopped just before may hold its ports for a few seconds
        started = subprocess.run(["bash", str(START), str(folder)], capture_output=True, text=True, env=env)
        if started.returncode == 0:
            break
        subprocess.run(["bash", str(STOP), str(folder)], capture_output=True, text=True, env=env)
        time.sleep(5 * (attempt + 1))
    else:
        reason = (started.stderr.strip() or started.stdout.strip()).splitlines()[-1:] or ["no output"]
        print(f"SLURM did not start: {started.stderr}", file=sys.stderr)
        shutil.rmtree(folder, ignore_errors=True)
        if os.environ.get("DEFLOW_REQUIRE_SLURM"):  # CI: these tests must run
            raise AssertionError(f"SLURM did not start: {started.stderr}")
        pytest.skip(f"SLURM cannot start here: {reason[0]}")
    env["PYTHONPATH"] = str(REPO / "src")
    env["DEFLOW_SLURM_DIR"] = str(folder)
    try:
        yield env
    finally:
        subprocess.run(["bash", str(STOP), str(folder)], capture_output=True, text=True, env=env)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four labelled AV2-format logs (3 sweeps each) and a pipeline file with SLURM resources."""
    folder = tmp_path_factory.mktemp("cluster")
    root = folder / "data"
    for k, log_id in enumerate(LOGS):
        tile_log(VAL_LOG, root / "sensor" / "val", log_id, 3, first_sweep=7 * k)
    write_manifest(root)
    (folder / "pipeline.yaml").write_text(yaml.safe_dump({
        "preprocess": {"dataset": "synthetic", "split": "val"},
        "eval": {"data": "synthetic/val", "subset": "all", "bev_pairs": 1},
        "train": TRAIN,
        "slurm": {"preprocess": {"shards": 2, "cpus_per_task": 1, "mem": "2G", "time": "00:10:00"},
                  "eval": {"shards": 2, "cpus_per_task": 1, "mem": "2G", "time": "00:10:00"},
                  "train": {"tasks_per_node": 2, "cpus_per_task": 1, "mem": "4G", "time": "00:10:00"}, "signal_seconds": 10},
    }))
    return folder


def cli(env: dict[str, str], workspace: Path, store: Path, *args: str, manifest: Path | None = None) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest",
               str(manifest or workspace / "data" / "data_manifest.yaml"), *args]
    here = {"TMPDIR": os.environ["TMPDIR"]} if "TMPDIR" in os.environ else {}  # the test's own (own_tmpdir), not the cluster's
    return subprocess.run(command, capture_output=True, text=True, env={**env, **here}, cwd=workspace)


def wait_for(env: dict[str, str], job_ids: list[str]) -> None:
    """Until SLURM has none of these jobs pending or running (no deadline: a slow machine's jobs end later; a job
    that fails ends too, and the test's assertions on its artifacts say how)."""

    def ended() -> bool:
        queued = subprocess.run(["squeue", "-h", "-j", ",".join(job_ids), "-o", "%i %T"], capture_output=True, text=True, env=env)
        return queued.returncode == 0 and not queued.stdout.strip()

    wait_until(ended, f"jobs {job_ids}", poll_s=1)


def job_states(env: dict[str, str]) -> dict[str, str]:
    """Job id → final state, from the cluster's job-completion log."""
    states = {}
    path = Path(env["DEFLOW_SLURM_DIR"]) / "log" / "jobcomp.txt"
    for line in path.read_text().splitlines() if path.is_file() else []:
        fields = dict(part.split("=", 1) for part in line.split() if "=" in part)
        states[fields.get("JobId", "")] = fields.get("JobState", "")
    return states


def comparable(manifest: dict[str, object]) -> dict[str, object]:
    """A manifest without what differs between any two runs (times, durations)."""
    items = {}
    for name, entry in manifest["items"].items():  # type: ignore[union-attr]
        details = {k: v for k, v in entry.get("details", {}).items() if k != "seconds"}
        items[name] = {**entry, "details": details}
    return {"id": manifest["id"], "status": manifest["status"], "items": items,
            "files": sorted((f["path"], f["size_bytes"], f["sha256"]) for f in manifest["files"])}  # type: ignore[union-attr]


@pytest.mark.slow
def test_preprocess_array_fails_one_shard_then_the_resubmission_completes_it_as_a_local_run(
    cluster: dict[str, str], workspace: Path
) -> None:
    store = workspace / "store-slurm"
    victim = workspace / "data" / "sensor" / "val" / LOGS[1] / "sensors" / "lidar"
    sweep = sorted(victim.iterdir())[1]
    original = sweep.read_bytes()
    sweep.unlink()
    sweep.write_bytes(original[:100])  # a truncated sweep (the log's files are symlinks: replace, do not write through)

    first = cli(cluster, workspace, store, "submit", "preprocess", "--config", "pipeline.yaml")
    assert first.returncode == 0, first.stderr
    artifact = next((store / "preprocess").iterdir())
    (record,) = read_submissions(artifact)
    assert record["array_indices"] == [0, 1] and record["shards"] == 2
    wait_for(cluster, list(record["job_ids"].values()))
    states = job_states(cluster)
    assert states[record["job_ids"]["finalize"]] == "CANCELLED"  # afterok: a failed shard stops the finalizer
    status = cli(cluster, workspace, store, "status", "--stage", "preprocess")
    assert "shard 0/2: done: 2 done" in status.stdout
    assert "shard 1/2: FAILED: 1 done, 1 failed" in status.stdout and f"failed  {LOGS[1]}: log {LOGS[1]}: {sweep}" in status.stdout

    sweep.unlink()
    sweep.write_bytes(original)  # repaired
    again = cli(cluster, workspace, store, "submit", "preprocess", "--config", "pipeline.yaml")
    assert again.returncode == 0, again.stderr
    record = read_submissions(artifact)[-1]
    assert record["array_indices"] == [1]  # only the shard with a failed log
    wait_for(cluster, list(record["job_ids"].values()))
    assert job_states(cluster)[record["job_ids"]["finalize"]] == "COMPLETED"

    local = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(workspace / "store-local"), workspace / "data" / "data_manifest.yaml"))
    assert local.artifact_id == artifact.name and local.status == "complete"
    assert comparable(json.loads((artifact / "manifest.json").read_text())) == comparable(local.manifest.to_json())
    for path in sorted((local.artifact_path / "data").glob("*.h5")):
        assert (artifact / "data" / path.name).read_bytes() == path.read_bytes(), path.name
    pd.testing.assert_frame_equal(pd.read_parquet(artifact / "index.parquet"), pd.read_parquet(local.artifact_path / "index.parquet"))

    nothing = cli(cluster, workspace, store, "submit", "preprocess", "--config", "pipeline.yaml")
    assert nothing.returncode == 0 and "every shard is done" in nothing.stdout and len(read_submissions(artifact)) == 2


@pytest.mark.slow
def test_a_partition_slurm_lacks_is_refused_before_anything_is_queued(cluster: dict[str, str], workspace: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    for partition, refused in (("nosuch", True), ("debug", False)):
        resources = tmp_path / f"{partition}.yaml"
        resources.write_text(yaml.safe_dump({"slurm": {"preprocess": {"partition": partition, "time": "00:10:00", "shards": 2}}}))
        done = cli(cluster, workspace, store, "submit", "preprocess", "--config", "pipeline.yaml", "--slurm-config", str(resources),
                   "--dry-run")
        assert done.returncode == (2 if refused else 0), done.stdout + done.stderr
        assert ("slurm.preprocess.partition 'nosuch': SLURM has no such partition" in done.stdout + done.stderr) == refused, done.stderr
    assert not store.exists()


@pytest.mark.slow
def test_sharded_eval_array_equals_a_local_eval(cluster: dict[str, str], workspace: Path) -> None:
    store = workspace / "store-eval"
    manifest = workspace / "data" / "data_manifest.yaml"
    preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(store), manifest))
    submitted = cli(cluster, workspace, store, "submit", "eval", "--config", "pipeline.yaml")
    assert submitted.returncode == 0, submitted.stderr
    artifact = next((store / "eval").iterdir())
    record = read_submissions(artifact)[-1]
    wait_for(cluster, list(record["job_ids"].values()))
    assert job_states(cluster)[record["job_ids"]["finalize"]] == "COMPLETED", cli(cluster, workspace, store, "status").stdout
    ours = json.loads((artifact / "metrics.json").read_text())

    local_store = Store(workspace / "store-eval-local")
    preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(local_store, manifest))
    local = evaluate(EvalConfig(data="synthetic/val", subset="all", bev_pairs=1), Workspace.at(local_store, manifest), RunOptions(device="cpu"))
    assert local.artifact_id == artifact.name and "summary" in local.details
    assert [run["official"] for run in ours["runs"]] == [run.official for run in local.details["summary"].runs]
    infer_dir = store / "infer" / ours["runs"][0]["infer_artifact"]
    assert (infer_dir / "submission.zip").is_file()  # the eval finalizer finalized the predictions too


@pytest.mark.slow
def test_training_under_srun_two_tasks_and_requeue_after_a_preemption_signal(cluster: dict[str, str], workspace: Path) -> None:
    # Small synthetic scenes (~7k points a sweep): the test is about the job, not the model.
    manifest = workspace / "mini_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    store = workspace / "store-train"
    synth("mini", Workspace.at(Store(store), manifest))
    preprocess(PreprocessConfig(dataset="mini", split="train"), Workspace.at(Store(store), manifest))
    config = TrainConfig.model_validate({**TRAIN, "train_data": "mini/train", "val_data": None, "epochs": 2, "checkpoint_every_steps": 2})
    (workspace / "long.yaml").write_text(yaml.safe_dump({"train": config.to_dict(), "slurm": yaml.safe_load(
        (workspace / "pipeline.yaml").read_text())["slurm"]}))

    submitted = cli(cluster, workspace, store, "submit", "train", "--config", "long.yaml", "--device", "cpu", manifest=manifest)
    assert submitted.returncode == 0, submitted.stderr
    artifact = next((store / "train").iterdir())
    job = read_submissions(artifact)[-1]["job_ids"]["train"]
    def running_or_done() -> bool:
        queued = subprocess.run(["squeue", "-h", "-j", job, "-o", "%T"], capture_output=True, text=True, env=cluster)
        return (artifact / "checkpoints" / "last.pt").is_file() or (queued.returncode == 0 and not queued.stdout.strip())

    wait_until(running_or_done, "the job's first checkpoint", poll_s=0.5)
    assert (artifact / "checkpoints" / "last.pt").is_file(), "the job ended without a checkpoint"
    subprocess.run(["scancel", "--signal=USR1", job], check=True, env=cluster)  # what SLURM sends before a preemption
    signalled = time.monotonic()

    def trained() -> bool:  # squeue can show no job for many seconds while one is requeued: ask the record
        path = artifact / "items" / "model.json"
        return path.is_file() and json.loads(path.read_text()).get("status") == "done"

    def ended_for_good() -> bool:  # the job's final state (scontrol keeps a finished job for MinJobAge, 300 s)
        shown = subprocess.run(["scontrol", "-o", "show", "job", job], capture_output=True, text=True, env=cluster)
        return any(f"JobState={state} " in shown.stdout for state in ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL"))

    hurried = False
    while not trained():
        assert not ended_for_good() or trained(), "the requeued job ended without training the model"
        queued = subprocess.run(["squeue", "-h", "-j", job, "-o", "%T %r"], capture_output=True, text=True, env=cluster)
        if queued.stdout.strip() == "PENDING BeginTime" and not hurried:
            # Requeued: SLURM holds the job until the killed run's job credential expires (~2 min). Not "now": a
            # start within the second of the requeue meets that credential still revoked, and SLURM kills the job
            # for good ("Job credential revoked", seen here once in a few runs).
            subprocess.run(["scontrol", "update", f"JobId={job}", "StartTime=now+5"], env=cluster, capture_output=True)
            hurried = True
        time.sleep(1)
    wait_for(cluster, [job])
    print(f"signal to the end of the requeued job: {time.monotonic() - signalled:.0f} s")
    log = "\n".join(path.read_text() for path in (artifact / "slurm" / "logs").iterdir())
    assert "requeueing job" in log, log
    starts = [e for e in map(json.loads, (artifact / "metrics.jsonl").read_text().splitlines()) if e["kind"] == "start"]
    assert len(starts) == 2 and starts[1]["step"] > 0 and {s["world_size"] for s in starts} == {2}
    assert {s["cpu_threads"] for s in starts} == {1}  # a rank's threads are its --cpus-per-task, not the node's cores
    record = json.loads((artifact / "items" / "model.json").read_text())
    assert record["status"] == "done" and record["details"]["world_size"] == 2 and record["details"]["steps"] == 8

    again = cli(cluster, workspace, store, "submit", "train", "--config", "long.yaml", manifest=manifest)
    assert again.returncode == 0 and "trained already: nothing submitted" in again.stdout

    # The same training in one local process (same effective batch) ends with the same weights.
    local_store = Store(store.with_name("store-train-local"))
    synth("mini", Workspace.at(local_store, manifest))
    preprocess(PreprocessConfig(dataset="mini", split="train"), Workspace.at(local_store, manifest))
    # With the ranks' thread count (their --cpus-per-task: 1): the thread count changes float summation order.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        reference = train(config, Workspace.at(local_store, manifest), RunOptions(device="cpu", workers=0))
    finally:
        torch.set_num_threads(threads)
    theirs = read_checkpoint(reference.artifact_path / "checkpoints" / "last.pt")["state_dict"]
    ours = read_checkpoint(artifact / "checkpoints" / "last.pt")["state_dict"]
    for key, value in theirs.items():
        if "running_" not in key and "num_batches" not in key:
            assert (ours[key] - value).abs().max() <= 1e-5, key


def _chain_jobs(output: str, store: Path) -> list[str]:
    (record,) = [json.loads(line) for line in (next((store / "pipelines").iterdir()) / "submissions.jsonl").read_text().splitlines()][-1:]
    return [job for step in record["steps"] for job in step["job_ids"].values()]


@pytest.mark.slow
def test_a_pipeline_file_runs_as_one_chain_of_jobs_and_resumes_from_a_failed_step(cluster: dict[str, str], workspace: Path) -> None:
    manifest = workspace / "chain_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    slurm = yaml.safe_load((workspace / "pipeline.yaml").read_text())["slurm"]
    slurm["synth"] = {"shards": 2, "cpus_per_task": 1, "mem": "2G", "time": "00:10:00"}
    slurm["infer"] = {"shards": 2, "cpus_per_task": 1, "mem": "2G", "time": "00:10:00"}  # the default (8 shards of 16G) runs one task at a time here
    (workspace / "chain.yaml").write_text(yaml.safe_dump({
        "train": {**TRAIN, "train_data": "mini/train", "val_data": None},
        "eval": {"data": "mini/train", "runs": ["chain.yaml"], "subset": "all", "bev_pairs": 0}, "slurm": slurm}))
    store = workspace / "store-chain"

    # First try: the training asks for a GPU this node does not have, so it fails and the eval after it is cancelled.
    first = cli(cluster, workspace, store, "submit", "pipeline", "--config", "chain.yaml", "--device", "cuda", manifest=manifest)
    assert first.returncode == 0, first.stderr
    assert [line.split(":")[0].strip() for line in first.stdout.splitlines()[1:]] == [
        "synth mini", "preprocess mini/train", "train", "infer ego-motion", "infer chain.yaml", "eval"]
    assert "preprocess mini/train: submitted before its inputs exist" in first.stdout
    wait_for(cluster, _chain_jobs(first.stdout, store))
    assert (store / "preprocess").is_dir() and not (store / "eval").exists()  # eval never ran
    assert len(list((store / "infer").iterdir())) == 1  # the baseline's predictions, which need no training
    status = cli(cluster, workspace, store, "status", manifest=manifest)
    assert "pipeline " in status.stdout and "  train: train " in status.stdout, status.stdout

    # Again, on CPU: synth and preprocess are complete and skipped; train runs, then eval.
    again = cli(cluster, workspace, store, "submit", "pipeline", "--config", "chain.yaml", "--device", "cpu", manifest=manifest)
    assert again.returncode == 0, again.stderr
    assert "synth mini: complete" in again.stdout and "preprocess mini/train: complete" in again.stdout
    assert "infer ego-motion: complete" in again.stdout and "infer chain.yaml: submitted before its inputs exist" in again.stdout
    assert "train: submitted" in again.stdout and "eval: submitted before its inputs exist" in again.stdout
    wait_for(cluster, _chain_jobs(again.stdout, store))
    (evaluation,) = list((store / "eval").iterdir())
    report = json.loads((evaluation / "metrics.json").read_text())
    assert json.loads((evaluation / "manifest.json").read_text())["status"] == "complete" and len(report["runs"]) == 2

    done = cli(cluster, workspace, store, "submit", "pipeline", "--config", "chain.yaml", "--device", "cpu", manifest=manifest)
    assert done.returncode == 0 and done.stdout.count(": complete, nothing submitted") == 6, done.stdout


def test_deferred_steps_of_one_stage_keep_their_own_scripts_and_configs(tmp_path: Path, own_tmpdir: Path) -> None:
    from deflow_pipeline.slurm import SlurmConfig, submit_pipeline

    # Both splits' preprocessing wait for synth, both predictions for their inputs: four deferred steps, two
    # stages, written in the same second into the chain's one folder.
    workspace = Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml")
    timed = {stage: {"time": "01:00:00"} for stage in ("synth", "preprocess", "train", "infer", "eval")}
    chain = submit_pipeline(REPO / "pipelines" / "demo.yaml", SlurmConfig.model_validate(timed), workspace, dry_run=True)
    assert not (tmp_path / "store").exists(), "a dry run wrote to the store"
    configs = [yaml.safe_load(path.read_text()) for path in sorted(chain.folder.glob("*-config.yaml"))]
    assert sorted(config["preprocess"]["split"] for config in configs if "preprocess" in config) == ["train", "val"]
    assert sorted(config["infer"]["checkpoint"] for config in configs if "infer" in config) == ["ego-motion", "pipelines/demo.yaml"]
    scripts = [step["scripts"] for step in chain.steps if step["state"] == "deferred"]
    assert len({script for step_scripts in scripts for script in step_scripts}) == sum(map(len, scripts))
    # It says where its scripts are, and that those folders are temporary (round four: 18 were left in /tmp).
    described = chain.describe()
    assert "a dry run: the record and the scripts above are in" in described and "temporary folder" in described
    assert all(f"script: {script}" in described for step_scripts in scripts for script in step_scripts)
    assert chain.folder.parent == own_tmpdir


def test_dry_run_scripts_carry_resources_and_fixed_shard_count(workspace: Path, tmp_path: Path, own_tmpdir: Path) -> None:
    """No SLURM needed: the scripts a submission would run, and the shard count an artifact keeps."""
    store = Store(tmp_path / "store")
    manifest = workspace / "data" / "data_manifest.yaml"
    slurm = SlurmConfig.model_validate({"setup": ["source /opt/venv/bin/activate"],
                                        "preprocess": {"shards": 3, "partition": "cpu", "time": "01:00:00", "cpus_per_task": 8,
                                                       "mem": "16G", "array_parallelism": 2, "extra_sbatch": ["--constraint=ssd"]}})
    config = PreprocessConfig(dataset="synthetic", split="val")
    first = submit("preprocess", config, slurm, Workspace.at(store, manifest), dry_run=True)
    assert not store.root.exists() or not any(store.root.iterdir()), "a dry run wrote to the store"
    assert not first.scripts[0].is_relative_to(store.root)
    assert f"temporary folder {first.scripts[0].parent}" in first.describe()
    array_script = first.scripts[0].read_text()
    for expected in ("#SBATCH --array=0-2%2", "#SBATCH --partition=cpu", "#SBATCH --time=01:00:00", "#SBATCH --cpus-per-task=8",
                     "#SBATCH --mem=16G", "#SBATCH --constraint=ssd", "source /opt/venv/bin/activate",
                     '--shard "${SLURM_ARRAY_TASK_ID}/3"', '--jobs "${SLURM_CPUS_PER_TASK:-1}"',
                     'export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"'):
        assert expected in array_script, expected
    assert "--finalize" in first.scripts[1].read_text() and "--array" not in first.scripts[1].read_text()
    subprocess.run(["bash", "-n", str(first.scripts[0])], check=True)  # valid shell

    # The shards left: those with a log not done (a dry run fixes no shard count; a submission does, test above).
    preprocess(config, Workspace.at(store, manifest), RunOptions(shard=Shard(1, 3)))
    second = submit("preprocess", config, slurm, Workspace.at(store, manifest), dry_run=True)
    assert second.shards == 3 and second.array_indices == [0, 2]  # shard 1 is done
    listed = sorted(path.name for path in store.root.rglob("*"))
    submit("preprocess", config, slurm, Workspace.at(store, manifest), dry_run=True)
    assert sorted(path.name for path in store.root.rglob("*")) == listed  # the artifact as the local run left it


def test_a_submission_the_node_would_refuse_is_refused_before_anything_is_written(tmp_path: Path, own_tmpdir: Path) -> None:
    """Found by a new user: demo.yaml (then effective batch 4; now 2) with cluster.yaml's 4 ranks × 2 a device was queued and
    would have failed on the node; a file without a slurm section got SLURM's defaults, no time limit; a dry run,
    and a start on a missing GPU, each left an incomplete artifact behind."""
    from click.testing import CliRunner

    from deflow_pipeline.cli import main

    store = tmp_path / "store"

    def submit_(*args: str) -> Any:
        return CliRunner().invoke(main, ["--store", str(store), "--data-manifest", str(REPO / "data_manifest.yaml"), "submit", *args])

    def listed() -> list[Path]:
        return sorted(path.relative_to(store) for path in store.rglob("*"))

    assert CliRunner().invoke(main, ["--store", str(store), "preprocess", "--dataset", "av2-sample", "--split", "val"]).exit_code == 0
    before = listed()
    cluster_file = REPO / "pipelines" / "cluster.yaml"
    refused = submit_("train", "--config", "pipelines/demo.yaml", "--slurm-config", str(cluster_file), "--dry-run")
    assert refused.exit_code == 2 and refused.output.count("\n") == 1, refused.output
    assert "effective_batch_size 2 is not a multiple of batch_size_per_device 2 × 4 device(s) = 8" in refused.output
    assert "--set effective_batch_size=8" in refused.output
    fixed = submit_("train", "--config", "pipelines/demo.yaml", "--slurm-config", str(cluster_file), "--set", "effective_batch_size=8",
                    "--set", "train_data=av2-sample/val", "--set", "val_data=null", "--dry-run")
    assert fixed.exit_code == 0, fixed.output
    assert "would submit the train job" in fixed.output and listed() == before, "a dry run wrote to the store"

    bare = submit_("train", "--config", "pipelines/demo.yaml", "--dry-run")
    assert bare.exit_code == 2 and "pipelines/demo.yaml: no 'slurm' section" in bare.output
    untimed = tmp_path / "untimed.yaml"
    untimed.write_text(yaml.safe_dump({"slurm": {"preprocess": {"shards": 2}}}))
    for args, message in ((("--slurm-config", str(untimed)), "slurm.preprocess.time is not set"),
                          (("--slurm-config", str(cluster_file), "--set", "compression_level=4"), None)):
        result = submit_("preprocess", "--dataset", "av2-sample", "--split", "val", *args, "--dry-run")
        assert (result.exit_code, message is None or message in result.output) == (2 if message else 0, True), result.output
    assert listed() == before
    # The stage command with --device cuda on a machine without one: refused before the artifact is opened.
    if not torch.cuda.is_available():
        cuda = CliRunner().invoke(main, ["--store", str(store), "eval", "--data", "av2-sample/val", "--device", "cuda"])
        assert cuda.exit_code == 2 and "device cuda: no CUDA device is available" in cuda.output
        assert listed() == before


def test_slurm_time_limits_read_as_sbatch_reads_them() -> None:
    from deflow_pipeline.slurm import time_limit_s

    assert [time_limit_s(text) for text in ("30", "10:00", "01:00:00", "2-00", "1-12:30", "1-00:00:01", "UNLIMITED", "4h", "")] == [
        1800, 600, 3600, 172800, 131400, 86401, -1, None, None]


def test_a_pipeline_file_is_a_chain_of_steps_each_after_what_it_reads(workspace: Path, tmp_path: Path) -> None:
    from deflow_pipeline.pipeline import pipeline_steps

    steps = pipeline_steps(REPO / "pipelines" / "demo.yaml", Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml"))
    assert [(step.key, step.needs) for step in steps] == [
        ("synth demo", ()),
        ("preprocess demo/train", ("synth demo",)),
        ("preprocess demo/val", ("synth demo",)),
        ("train", ("preprocess demo/train", "preprocess demo/val")),
        ("infer", ("preprocess demo/val", "train")),
        # eval reads each run's predictions: the infer section's (the same model on the same data) and the baseline's.
        ("infer ego-motion", ("preprocess demo/val",)),
        ("eval", ("preprocess demo/val", "infer ego-motion", "infer")),
    ]
    cluster_steps = pipeline_steps(REPO / "pipelines" / "cluster.yaml", Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml"))
    assert [step.key for step in cluster_steps] == ["preprocess av2/train", "preprocess av2/val", "train", "infer ego-motion",
                                                    "infer pipelines/cluster.yaml", "eval"]
    # A self-supervised run: its pseudo-labels after the preprocessing of its train data, the training after them.
    seflow = pipeline_steps(REPO / "pipelines" / "seflow.yaml", Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml"))
    assert [(step.key, step.needs) for step in seflow] == [
        ("preprocess av2/train", ()), ("pseudolabel", ("preprocess av2/train",)), ("preprocess av2/val", ()),
        ("train", ("preprocess av2/train", "preprocess av2/val", "pseudolabel")),
        ("infer ego-motion", ("preprocess av2/val",)), ("infer pipelines/seflow.yaml", ("preprocess av2/val", "train")),
        ("eval", ("preprocess av2/val", "infer ego-motion", "infer pipelines/seflow.yaml")),
    ]
    # The multi-frame recipe is the same chain: its windows come from the same per-sweep preprocessing.
    deltaflow = pipeline_steps(REPO / "pipelines" / "deltaflow.yaml", Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml"))
    assert [(step.key, step.needs) for step in deltaflow] == [
        ("preprocess av2/train", ()), ("preprocess av2/val", ()), ("train", ("preprocess av2/train", "preprocess av2/val")),
        ("infer", ("preprocess av2/val", "train")), ("infer ego-motion", ("preprocess av2/val",)),
        ("eval", ("preprocess av2/val", "infer ego-motion", "infer")),
    ]
    assert deltaflow[2].config.model.name == "deltaflow" and deltaflow[2].config.model.num_frames == 5
    # A step is one per stage and config: two sections that read the same split share its preprocessing.
    assert len({(step.stage, step.config.config_hash()) for step in steps + cluster_steps}) == len(steps) + len(cluster_steps)


@pytest.mark.slow
def test_the_local_pipeline_command_runs_the_chain_and_then_has_nothing_left(workspace: Path, tmp_path: Path) -> None:
    manifest = tmp_path / "mini_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump({
        "train": {**TRAIN, "train_data": "mini/train", "val_data": None, "epochs": 1},
        "eval": {"data": "mini/train", "runs": ["chain.yaml"], "subset": "all", "bev_pairs": 0},
        "slurm": {"train": {"time": "00:10:00"}}}))
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(tmp_path / "store"), "--data-manifest", str(manifest),
               "pipeline", "--config", "chain.yaml", "--device", "cpu"]
    first = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    assert [line for line in first.stdout.splitlines() if line.startswith("==")] == [
        "== synth mini", "== preprocess mini/train", "== train", "== infer ego-motion", "== infer chain.yaml", "== eval"]
    (evaluation,) = list((tmp_path / "store" / "eval").iterdir())
    assert len(json.loads((evaluation / "metrics.json").read_text())["runs"]) == 2
    again = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path)
    assert again.returncode == 0 and again.stdout.count(" 0 processed, ") == 6, again.stdout
    # Tracking through a submission: --set reaches the job's config; where curves go does not change the id.
    base = command[:7]
    dry = subprocess.run([*base, "submit", "train", "--config", "chain.yaml", "--set", "epochs=2", "--set", "tracking.wandb=true",
                          "--set", "tracking.run_name=chain-r1", "--dry-run"], capture_output=True, text=True, cwd=tmp_path)
    plain = subprocess.run([*base, "train", "--config", "chain.yaml", "--set", "epochs=2", "--dry-run"], capture_output=True,
                           text=True, cwd=tmp_path)
    assert dry.returncode == 0 and plain.returncode == 0, dry.stderr + plain.stderr
    assert dry.stdout.split("train artifact ")[1].split(":")[0] == plain.stdout.split("# train artifact ")[1].split(":")[0]
    script = Path(dry.stdout.split("script: ")[1].split()[0])
    (config_file,) = script.parent.glob("*-train-config.yaml")
    assert yaml.safe_load(config_file.read_text())["train"]["tracking"] == {
        "tensorboard": False, "wandb": True, "wandb_project": "deflow-pipeline", "wandb_mode": "offline", "run_name": "chain-r1"}
