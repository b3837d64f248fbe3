"""The train stage: artifact, resume after SIGKILL, SIGTERM checkpointing, DDP equivalence, batch plans."""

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
from conftest import copy_store, wait_until

from deflow_pipeline.batches import EffectiveBatchPlan
from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.faults import FAULT_VARIABLE
from deflow_pipeline.kernel import EXIT_INTERRUPTED, RunOptions
from deflow_pipeline.model.checkpoints import load_model, read_checkpoint
from deflow_pipeline.settings.training import BUCKETED_METRIC
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store, file_sha256
from deflow_pipeline.workspace import Workspace

# What these tests start (dry runs that leave their scripts for the reader, torchrun's log folders) stays in each test's own folder.
pytestmark = pytest.mark.usefixtures("own_tmpdir")

GENERATOR = {"seed": 11, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 5, "num_structures": 6,
             "lidar": {"azimuth_steps": 240, "num_beams": 32}}  # fmt: skip
TRAIN = {
    "train_data": "mini/train",
    "val_data": "mini/val",
    "model": {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2},
    "learning_rate": 1e-3,
    "epochs": 3,
    "effective_batch_size": 2,
    "batch_size_per_device": 1,
    "checkpoint_every_steps": 2,
    "log_every_steps": 1,
}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store with the 'mini' synthetic dataset generated and preprocessed (8 train pairs, 4 val pairs)."""
    folder = tmp_path_factory.mktemp("train")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": GENERATOR}}}))
    store = Store(folder / "store")
    assert synth("mini", Workspace.at(store, manifest)).status == "complete"
    for split in ("train", "val"):
        assert preprocess(PreprocessConfig(dataset="mini", split=split), Workspace.at(store, manifest)).status == "complete"
    (folder / "pipeline.yaml").write_text(yaml.safe_dump({"train": TRAIN}))
    return folder


def cli(workspace: Path, store: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(workspace / "data_manifest.yaml"),
            "train", "--config", str(workspace / "pipeline.yaml"), "--workers", "0", "--device", "cpu", *extra]


def weights(artifact: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(artifact / "checkpoints" / "last.pt")["state_dict"]


def assert_same_parameters(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], atol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if "running_" in key or "num_batches" in key:
            continue
        difference = float((a[key].double() - b[key].double()).abs().max()) if a[key].numel() else 0.0
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=0 if atol == 0 else 1e-5,
                                   msg=f"{key}: max |difference| {difference:.3g} (atol {atol})")


@pytest.fixture(scope="module")
def reference(workspace: Path):
    store = copy_store(workspace, "reference")
    result = train(TrainConfig.model_validate(TRAIN), Workspace.at(Store(store), workspace / "data_manifest.yaml"), RunOptions(device="cpu", workers=0))
    return result


@pytest.mark.slow
def test_train_writes_a_complete_artifact(reference, workspace: Path) -> None:
    assert reference.status == "complete" and reference.processed == ("model",) and reference.details["steps"] == 12
    assert reference.notes[0].startswith("trained 12 steps, best ") and "resumed" not in reference.notes[0]
    artifact = reference.artifact_path
    metrics = read_metrics(artifact)
    train_entries = [m for m in metrics if m["kind"] == "train"]
    val_entries = [m for m in metrics if m["kind"] == "val"]
    assert [m["step"] for m in train_entries] == list(range(1, 13))
    assert {"loss", "learning_rate", "pairs_per_s", "grad_norm"} <= set(train_entries[0])
    assert [m["epoch"] for m in val_entries] == [0, 1, 2] and "EPE 3-Way Average" in val_entries[0]
    (start,) = [m for m in metrics if m["kind"] == "start"]
    assert (start["effective_batch_size"], start["world_size"], start["accumulation_steps"]) == (2, 1, 2)
    # best.pt by the authors' choice: the lowest 2024 challenge metric of the validations
    assert reference.details["best_metric"] == BUCKETED_METRIC
    best = min(m[BUCKETED_METRIC] for m in val_entries)
    assert reference.details["best_value"] == pytest.approx(best)
    model, payload = load_model(artifact / "checkpoints" / "best.pt")
    assert payload["source"][BUCKETED_METRIC] == pytest.approx(best)
    manifest = json.loads((artifact / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["items"]["model"]["details"]["effective_batch_size"] == 2
    assert manifest["inputs"]["train"] and json.loads((artifact / "config.json").read_text())["train"]["epochs"] == 3
    again = train(TrainConfig.model_validate(TRAIN), Workspace.at(Store(artifact.parent.parent), workspace / "data_manifest.yaml"), RunOptions(device="cpu", workers=0))
    assert again.status == "complete" and again.skipped == ("model",) and again.processed == ()


@pytest.mark.slow
def test_training_from_node_local_copies_gives_the_same_artifact_and_weights(reference, workspace: Path, tmp_path: Path) -> None:
    store = copy_store(workspace, "staged")
    staged = train(TrainConfig.model_validate(TRAIN), Workspace.at(Store(store), workspace / "data_manifest.yaml"), RunOptions(device="cpu", workers=0, stage_data=tmp_path / "node"))
    assert staged.artifact_id == reference.artifact_id and staged.status == "complete"
    resolved = json.loads((staged.artifact_path / "config.json").read_text())["resolved"]
    assert resolved["train_artifact"].startswith(str(tmp_path / "node" / "deflow-staged" / "preprocess"))
    assert sorted(p.name for p in (tmp_path / "node" / "deflow-staged" / "preprocess").iterdir() if not p.name.startswith(".")) == sorted(
        {Path(resolved["train_artifact"]).name, Path(resolved["val_artifact"]).name})
    assert_same_parameters(weights(staged.artifact_path), weights(reference.artifact_path))


@pytest.mark.slow
def test_killed_training_resumes_to_the_same_weights(reference, workspace: Path) -> None:
    store = copy_store(workspace, "killed")
    last = store / "train" / reference.artifact_id / "checkpoints" / "last.pt"
    # Killed (SIGKILL: no handler runs) right after its third last.pt: an exact place, whatever the machine's load.
    killed = subprocess.run(cli(workspace, store), capture_output=True, text=True,
                            env={**os.environ, FAULT_VARIABLE: "checkpoint-saved:3"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    killed_at = read_checkpoint(last)["training"]["step"]
    assert 4 <= killed_at < 12
    # status and the listing once said "incomplete / missing model" and 0 B beside a last.pt: now where it can go on.
    listing_command = [*cli(workspace, store)[:7], "artifacts", "--stage", "train"]
    (row,) = subprocess.run(listing_command, capture_output=True, text=True).stdout.strip().splitlines()[1:]
    assert f"resumable at step {killed_at}" in row and " 0 B " not in row and f"{killed_at} steps" in row, row
    status = subprocess.run([*cli(workspace, store)[:7], "status", "--no-slurm", reference.artifact_id[:6]], capture_output=True, text=True)
    assert f"resumable at step {killed_at} (last.pt, " in status.stdout, status.stdout
    resumed = subprocess.run(cli(workspace, store), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "complete (1/1 models done)" in resumed.stdout
    # the summary says how the 12 steps were taken: resumed from the checkpoint the killed run left
    assert f"trained 12 steps, resumed at step {killed_at}" in resumed.stdout
    (row,) = subprocess.run(listing_command, capture_output=True, text=True).stdout.strip().splitlines()[1:]
    assert " complete " in row and "12 steps; best " in row and "at step " in row, row
    assert_same_parameters(weights(last.parent.parent), weights(reference.artifact_path))
    steps = [m["step"] for m in read_metrics(last.parent.parent) if m["kind"] == "train"]
    assert steps == list(range(1, 13))  # the resumed run rewrote what the killed one had logged after its checkpoint


@pytest.mark.slow
# SIGUSR1 (SLURM's warning before a time limit) is sent to a real job in tests/test_slurm.py.
@pytest.mark.parametrize("signal_number", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_preemption_signal_saves_a_checkpoint_and_exits_75(reference, workspace: Path, signal_number: int) -> None:
    store = copy_store(workspace, f"preempted-{signal_number}")
    process = subprocess.Popen(cli(workspace, store), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = store / "train" / reference.artifact_id / "metrics.jsonl"
    wait_until(lambda: metrics.is_file() and metrics.read_text().count('"kind": "train"') >= 3, "3 logged steps", process)
    process.send_signal(signal_number)
    _, stderr = process.communicate()
    assert process.returncode == EXIT_INTERRUPTED, stderr[-2000:]
    assert "run the same command again to resume" in stderr and "Aborted!" not in stderr  # Ctrl-C ended as "Aborted!"
    step = read_checkpoint(metrics.parent / "checkpoints" / "last.pt")["training"]["step"]
    assert 3 <= step < 12
    finished = subprocess.run(cli(workspace, store), capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    assert_same_parameters(weights(metrics.parent), weights(reference.artifact_path))
    # Round three: the resumed run's last.pt held another RNG state than the uninterrupted run's, so what was built
    # from `ID:last` got another id. Both checkpoints are now the same bytes however the run was interrupted.
    for name in ("last.pt", "best.pt"):
        assert file_sha256(metrics.parent / "checkpoints" / name) == file_sha256(reference.artifact_path / "checkpoints" / name), name


@pytest.mark.slow
def test_two_processes_with_ddp_match_one_process(reference, workspace: Path) -> None:
    store = copy_store(workspace, "ddp")
    # --standalone: torchrun binds a free port itself (a port probed here and released could be taken by another
    # test worker before torchrun binds it).
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "deflow_pipeline", *cli(workspace, store)[3:]]  # fmt: skip
    # torchrun would give each process one thread; the reference ran with this process's count, and the
    # thread count changes float summation order.
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    completed = subprocess.run(command, capture_output=True, text=True, env=env)
    assert completed.returncode == 0, completed.stderr[-3000:]
    artifact = store / "train" / reference.artifact_id
    details = json.loads((artifact / "manifest.json").read_text())["items"]["model"]["details"]
    assert details["world_size"] == 2 and details["accumulation_steps"] == 1
    # 1 process × 1 pair × 2 accumulation = 2 processes × 1 pair: the same micro-batches, and a gradient
    # g0/2 + g1/2 either way. (Adam's first steps move every weight by about ±lr whatever its gradient's
    # size, so anything short of equal gradients would show here as lr-sized differences.)
    assert_same_parameters(weights(artifact), weights(reference.artifact_path), atol=1e-6)


@pytest.mark.parametrize(("world", "accumulation"), [(1, 4), (2, 2), (4, 1)])
def test_batch_plan_gives_each_step_the_same_pairs(world: int, accumulation: int) -> None:
    plan = EffectiveBatchPlan(num_items=23, per_device=2, world_size=world, accumulation=accumulation, seed=5)
    single = EffectiveBatchPlan(num_items=23, per_device=8, world_size=1, accumulation=1, seed=5)
    assert plan.effective_batch == 8 and plan.steps_per_epoch == 2
    per_rank = [list(plan.micro_batches(epoch=1, rank=r)) for r in range(world)]
    for step in range(2):
        pairs = sorted(i for r in range(world) for batch in per_rank[r][step * accumulation:(step + 1) * accumulation] for i in batch)
        assert pairs == sorted(list(single.micro_batches(epoch=1, rank=0))[step])
    assert list(plan.micro_batches(1, 0, first_step=1)) == per_rank[0][accumulation:]
    assert plan.permutation(0).tolist() != plan.permutation(1).tolist()


@pytest.mark.slow
def test_config_errors(workspace: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a multiple of batch_size_per_device"):
        TrainConfig.model_validate({**TRAIN, "effective_batch_size": 3, "batch_size_per_device": 2})
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "synth").symlink_to(workspace / "store" / "synth")  # generated, not preprocessed
    empty = Store(tmp_path / "empty")
    with pytest.raises(ConfigError, match="run `deflow-pipeline preprocess --dataset mini --split train` first"):
        train(TrainConfig.model_validate(TRAIN), Workspace.at(empty, workspace / "data_manifest.yaml"), RunOptions(device="cpu"))
    with pytest.raises(ConfigError, match="give a preprocess artifact id or DATASET/SPLIT"):
        train(TrainConfig.model_validate({**TRAIN, "train_data": "nonsense"}), Workspace.at(empty, workspace / "data_manifest.yaml"), RunOptions(device="cpu"))


def _val_rows(artifact: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in ("wall_time", "elapsed_s")} for row in read_metrics(artifact) if row["kind"] == "val"]


@pytest.mark.slow
def test_a_signal_during_validation_stops_it_and_the_resumed_run_validates_first(reference, workspace: Path, monkeypatch) -> None:
    import deflow_pipeline.training.validation as validation

    store = copy_store(workspace, "preempted-in-validation")
    calls = {"n": 0}
    original = validation._batch_scores

    def signalling(model, batch, scoring, device):  # the 2nd validation's first batch: a preemption notice arrives
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGUSR1)
        return original(model, batch, scoring, device)

    monkeypatch.setattr(validation, "_batch_scores", signalling)
    run_workspace = Workspace.at(Store(store), workspace / "data_manifest.yaml")
    stopped = train(TrainConfig.model_validate(TRAIN), run_workspace, RunOptions(device="cpu", workers=0))
    assert stopped.interrupted and stopped.status != "complete"
    artifact = store / "train" / reference.artifact_id
    training = read_checkpoint(artifact / "checkpoints" / "last.pt")["training"]
    assert training["step"] == 8 and training["validation_pending"] is True  # epoch 2 ended, its validation did not
    assert [row["step"] for row in _val_rows(artifact)] == [4]
    monkeypatch.setattr(validation, "_batch_scores", original)
    finished = train(TrainConfig.model_validate(TRAIN), run_workspace, RunOptions(device="cpu", workers=0))
    assert finished.status == "complete"
    assert _val_rows(artifact) == _val_rows(reference.artifact_path)  # the interrupted validation ran on resume
    assert_same_parameters(weights(artifact), weights(reference.artifact_path))
    assert_same_parameters(read_checkpoint(artifact / "checkpoints" / "best.pt")["state_dict"],
                           read_checkpoint(reference.artifact_path / "checkpoints" / "best.pt")["state_dict"])


def _tensorboard_scalars(folder: Path) -> dict[str, dict[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = [path for path in folder.iterdir() if path.is_dir()]
    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: {e.step: e.value for e in events.Scalars(tag)} for tag in events.Tags()["scalars"]}


def _wandb_history(folder: Path) -> tuple[str, list[dict]]:
    """The run name and history rows of an offline W&B run, read from its .wandb file (a leveldb-style log of
    protobuf records in 32 KiB blocks, after a 7-byte header)."""
    import struct

    from wandb.proto import wandb_internal_pb2

    (path,) = folder.glob("wandb/offline-run-*/run-*.wandb")
    data, position, chunks, records = path.read_bytes(), 7, [], []
    while position + 7 <= len(data):
        left = 32768 - position % 32768
        if left < 7:
            position += left
            continue
        _, length, kind = struct.unpack("<IHB", data[position:position + 7])
        position += 7
        if length == 0 and kind == 0:
            position += left - 7
            continue
        chunks.append(data[position:position + length])
        position += length
        if kind in (1, 4):  # a full record, or the last part of one
            records.append(b"".join(chunks))
            chunks = []
    name, history = "", []
    for raw in records:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(raw)
        kind = record.WhichOneof("record_type")
        if kind == "run":
            name = record.run.display_name
        elif kind == "history":
            history.append({item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item})
    return name, history


@pytest.mark.slow
def test_tensorboard_and_wandb_offline_hold_the_curves_of_metrics_jsonl(reference, workspace: Path) -> None:
    pytest.importorskip("tensorboard")
    pytest.importorskip("wandb")
    store = copy_store(workspace, "tracked")
    config = TrainConfig.model_validate({**TRAIN, "tracking": {"tensorboard": True, "wandb": True, "run_name": "mini-gru2"}})
    run = train(config, Workspace.at(Store(store), workspace / "data_manifest.yaml"), RunOptions(device="cpu", workers=0))
    assert run.status == "complete" and run.artifact_id == reference.artifact_id  # where curves go is not what is trained
    artifact = run.artifact_path
    rows = read_metrics(artifact)
    train_rows = [row for row in rows if row["kind"] == "train"]
    val_rows = [row for row in rows if row["kind"] == "val"]
    scalars = _tensorboard_scalars(artifact / "tensorboard")
    for name in ("loss", "learning_rate", "grad_norm", "pairs_per_s"):
        assert scalars[f"train/{name}"] == pytest.approx({row["step"]: row[name] for row in train_rows}, rel=1e-6), name
    assert scalars["val/EPE 3-Way Average"] == pytest.approx({row["step"]: row["EPE 3-Way Average"] for row in val_rows}, rel=1e-6)
    name, history = _wandb_history(artifact)
    assert name == "mini-gru2"
    logged = {row["_step"]: row for row in history}
    for row in train_rows:
        assert logged[row["step"]]["train/loss"] == pytest.approx(row["loss"], rel=1e-12)
        assert logged[row["step"]]["train/learning_rate"] == row["learning_rate"]
    for row in val_rows:
        assert logged[row["step"]]["val/Dynamic IoU"] == pytest.approx(row["Dynamic IoU"], rel=1e-12)
    assert_same_parameters(weights(artifact), weights(reference.artifact_path))


@pytest.mark.slow
def test_the_report_marks_best_pt_and_warns_when_it_was_chosen_on_the_evaluated_split(reference, workspace: Path) -> None:
    from deflow_pipeline.stages import evaluate
    from deflow_pipeline.stages.eval import EvalConfig

    ws = Workspace.at(Store(reference.artifact_path.parent.parent), workspace / "data_manifest.yaml")
    best_step = min((m for m in read_metrics(reference.artifact_path) if m["kind"] == "val"), key=lambda m: m[BUCKETED_METRIC])["step"]
    on_val = evaluate(EvalConfig(data="mini/val", runs=[reference.artifact_id], subset="all", bev_pairs=0), ws, RunOptions(device="cpu"))
    report = (on_val.artifact_path / "report.md").read_text()
    assert f"`:best` was chosen on this very split (step {best_step}, {BUCKETED_METRIC}" in report
    assert (on_val.artifact_path / "figures" / "training_curves.png").read_bytes()[:4] == b"\x89PNG"
    for data, run in (("mini/train", reference.artifact_id), ("mini/val", f"{reference.artifact_id}:last")):
        other = evaluate(EvalConfig(data=data, runs=[run], subset="all", bev_pairs=0), ws, RunOptions(device="cpu"))
        assert "was chosen on this very split" not in (other.artifact_path / "report.md").read_text(), (data, run)
    # Two runs of one name (the second is shown with its id): each is warned of, by its checkpoint, not its name.
    twice = evaluate(EvalConfig(data="mini/val", runs=[reference.artifact_id, f"{reference.artifact_id}:best"], subset="all",
                                bev_pairs=0), ws, RunOptions(device="cpu"))
    names = [run.name for run in twice.details["summary"].runs][1:]
    assert len(set(names)) == 2 and names[1].startswith(f"{names[0]} ("), names
    assert (twice.artifact_path / "report.md").read_text().count("was chosen on this very split") == 2


@pytest.mark.slow
def test_a_bit_flipped_best_pt_of_the_same_size_and_time_is_refused_by_its_content(reference, workspace: Path) -> None:
    from deflow_pipeline.errors import InputError
    from deflow_pipeline.inference.predictor import resolve_predictor

    store = workspace / "bitrot"
    shutil.copytree(workspace / "reference", store, symlinks=True)
    best = store / "train" / reference.artifact_id / "checkpoints" / "best.pt"
    recorded = best.stat()
    data = bytearray(best.read_bytes())
    data[len(data) // 2] ^= 0x01  # a weight's bit: the file keeps its size
    best.write_bytes(bytes(data))
    os.utime(best, ns=(recorded.st_atime_ns, recorded.st_mtime_ns))  # and its time: the cheap check trusts it
    with pytest.raises(InputError, match=r"best.pt: content changed since the training wrote it"):
        resolve_predictor(f"{reference.artifact_id}:best", Workspace.at(Store(store), workspace / "data_manifest.yaml"))


@pytest.mark.slow
def test_a_run_whose_steps_were_mostly_skipped_is_not_complete(workspace: Path) -> None:
    store = copy_store(workspace, "diverged")
    config = TrainConfig.model_validate({**TRAIN, "learning_rate": 1.0, "grad_clip_norm": None, "val_data": None})
    run = train(config, Workspace.at(Store(store), workspace / "data_manifest.yaml"), RunOptions(device="cpu", workers=0))
    assert run.status != "complete" and "training diverged" in run.failed["model"], run.failed


@pytest.mark.slow
def test_a_garbage_line_in_the_log_never_costs_the_trained_checkpoints(reference, workspace: Path) -> None:
    store = workspace / "garbage-log"
    shutil.copytree(workspace / "reference", store, symlinks=True)
    artifact = store / "train" / reference.artifact_id
    best, last = (artifact / "checkpoints" / name for name in ("best.pt", "last.pt"))
    before = file_sha256(best), file_sha256(last)  # hashes: a failing diff of 27 MiB files is no message
    with open(artifact / "metrics.jsonl", "a") as handle:
        handle.write('{"kind": "train", "step": \x00garbage\n')  # a torn or tampered last line
    again = train(TrainConfig.model_validate(TRAIN), Workspace.at(Store(store), workspace / "data_manifest.yaml"),
                  RunOptions(device="cpu", workers=0))
    assert again.status == "complete" and again.processed == (), again.failed  # nothing was trained again
    assert (file_sha256(best), file_sha256(last)) == before
    assert "garbage" not in (artifact / "metrics.jsonl").read_text()  # the log rebuilt from its intact entries
    steps = [m["step"] for m in read_metrics(artifact) if m["kind"] == "train"]
    assert steps == list(range(1, 13))
