"""The train stage: DeFlow (or FastFlow3D) from preprocess artifacts, on CPU or GPUs, resumable.

One loop for every setting: one process, or DistributedDataParallel under ``torchrun`` (gloo on CPU, NCCL on
GPUs). The effective batch is a config value; per-device batch × devices × accumulation must equal it, so
the same config means the same training on 1 or 8 devices. Checkpoints (``checkpoints/last.pt`` every
``checkpoint_every_steps`` and at each epoch end, ``best.pt`` by the validation metric) hold the model,
optimizer, step and best score: a re-run of the same command resumes from ``last.pt`` and, on CPU with a
fixed seed, ends with the same weights as an uninterrupted run. SIGTERM or SIGUSR1 (cluster preemption)
saves ``last.pt`` at the next step boundary and exits with code 75.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import torch.distributed as dist
from pydantic import Field, model_validator
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from deflow_pipeline.config import StageConfig
from deflow_pipeline.data import EffectiveBatchPlan, PairDataset, check_labelled, collate_pairs
from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.metrics.official import LOWER_IS_BETTER, frame_rows, summarize
from deflow_pipeline.model.checkpoints import make_checkpoint, read_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel, count_parameters
from deflow_pipeline.model.losses import LossName, batch_loss
from deflow_pipeline.stages.preprocess import find_preprocessed
from deflow_pipeline.store import ArtifactSpec, Store, atomic_write_text, stage_artifact, write_json

STAGE = "train"
TRAIN_SCHEMA_VERSION = 1
EXIT_INTERRUPTED = 75  # EX_TEMPFAIL: stopped by a signal with a checkpoint saved; run again to resume
ITEM = "model"
log = logging.getLogger(__name__)


class TrainConfig(StageConfig):
    """What is trained, on what, how. Every key is part of the artifact id."""

    section = "train"

    train_data: str = Field(description="a preprocess artifact id, or DATASET/SPLIT (default preprocess settings)")
    val_data: str | None = Field(None, description="as train_data; None: no validation, last.pt is also best.pt")
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossName = "deflow"
    learning_rate: float = Field(2e-4, gt=0, le=1)
    weight_decay: float = Field(0.0, ge=0)
    epochs: int = Field(15, ge=1)
    max_steps: int | None = Field(None, ge=1, description="stop after this many optimizer steps (smoke runs)")
    effective_batch_size: int = Field(16, ge=1, description="pairs per optimizer step, over all devices")
    batch_size_per_device: int = Field(4, ge=1)
    grad_clip_norm: float | None = Field(5.0, gt=0)
    seed: int = Field(0, ge=0)
    checkpoint_every_steps: int = Field(200, ge=1)
    log_every_steps: int = Field(10, ge=1)
    best_metric: Literal["EPE 3-Way Average", "Dynamic IoU"] = "EPE 3-Way Average"
    bf16: bool = Field(False, description="bfloat16 autocast on CUDA (ignored on CPU)")

    @model_validator(mode="after")
    def _batches(self) -> TrainConfig:
        if self.effective_batch_size % self.batch_size_per_device:
            raise ValueError(
                f"effective_batch_size {self.effective_batch_size} is not a multiple of "
                f"batch_size_per_device {self.batch_size_per_device}"
            )
        return self


@dataclass(frozen=True)
class RunOptions:
    """How to run, not what: none of these change the artifact id."""

    device: str = "auto"
    num_workers: int | None = None  # None: 0 on CPU (workers would compete with the model for the cores), else 4
    force: bool = False
    progress: bool = False
    compile: bool = False
    tensorboard: bool = False
    announce: bool = False  # print the run's plan (effective batch split, steps) to stderr
    stage_data: Path | None = None  # copy the preprocess artifacts to this (node-local) folder and read them there


@dataclass
class TrainResult:
    artifact_path: Path
    artifact_id: str
    status: Literal["complete", "interrupted", "already-done"]
    step: int
    total_steps: int
    best_metric: float | None = None
    resumed_from_step: int | None = None
    summary: dict[str, Any] = field(default_factory=dict)


def slurm_ranks_to_env(environ: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Map a SLURM step's tasks (``srun -n N``) to DDP ranks when no launcher (torchrun) set them.

    Sets RANK, WORLD_SIZE and LOCAL_RANK from SLURM_PROCID, SLURM_NTASKS and SLURM_LOCALID; MASTER_ADDR and
    MASTER_PORT come from the job script (the first node, a port from the job id). Returns whether it mapped.
    """
    if "RANK" in environ or "SLURM_STEP_ID" not in environ or int(environ.get("SLURM_NTASKS", "1")) < 2:
        return False
    environ["RANK"] = environ["SLURM_PROCID"]
    environ["WORLD_SIZE"] = environ["SLURM_NTASKS"]
    environ["LOCAL_RANK"] = environ.get("SLURM_LOCALID", "0")
    environ.setdefault("MASTER_ADDR", "127.0.0.1")
    environ.setdefault("MASTER_PORT", str(29500 + int(environ.get("SLURM_JOB_ID", "0")) % 1000))
    return True


class _Distributed:
    """This process's place in a torchrun job, a SLURM step of several tasks, or a job of one."""

    def __init__(self) -> None:
        slurm_ranks_to_env()
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.started = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def start(self, device: torch.device) -> None:
        if self.world_size > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
            self.started = True

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()

    def any(self, flag: bool) -> bool:
        if self.world_size == 1:
            return flag
        value = torch.tensor([1 if flag else 0], dtype=torch.int64)
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def stop(self) -> None:
        if self.started:
            dist.destroy_process_group()


def select_device(choice: str, local_rank: int = 0) -> torch.device:
    """auto (CUDA if present), cpu or cuda; under torchrun, the process's own GPU."""
    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("device cuda: no CUDA device is available (use --device cpu)")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if choice != "cpu":
        raise ConfigError(f"device {choice!r}: use auto, cpu or cuda")
    return torch.device("cpu")


def resolve_data(reference: str, store: Store, data_manifest: Path | str | None) -> Path:
    """A preprocess artifact by id, or by DATASET/SPLIT with default preprocess settings."""
    if re.fullmatch(r"[0-9a-f]{16}", reference):
        return store.find("preprocess", reference)
    if reference.count("/") == 1:
        dataset, split = reference.split("/")
        return find_preprocessed(dataset, split, store, data_manifest)
    raise ConfigError(f"data {reference!r}: give a preprocess artifact id or DATASET/SPLIT, e.g. demo/train")


def train_spec(config: TrainConfig, train_path: Path, val_path: Path | None) -> ArtifactSpec:
    return ArtifactSpec(
        stage=STAGE,
        config=config.to_dict(),
        inputs={"train": train_path.name, "val": val_path.name if val_path else None},
        schema_version=TRAIN_SCHEMA_VERSION,
    )


def train_artifact_id(config: TrainConfig, store: Store, data_manifest: Path | str | None = None) -> str:
    """The id of the train artifact ``config`` makes (its data must be preprocessed already)."""
    train_path = resolve_data(config.train_data, store, data_manifest)
    val_path = resolve_data(config.val_data, store, data_manifest) if config.val_data else None
    return train_spec(config, train_path, val_path).artifact_id


class _StopFlag:
    """Set by SIGTERM/SIGUSR1; the loop saves and stops at the next step boundary."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        for number in (signal.SIGTERM, signal.SIGUSR1):
            self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, frame: Any) -> None:
        self.signal = number

    def __exit__(self, *exc: Any) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)


def train(
    config: TrainConfig,
    store: Store | None = None,
    data_manifest: Path | str | None = None,
    options: RunOptions = RunOptions(),
) -> TrainResult:
    """Train (or resume) the model of ``config``; returns where the artifact is and how far it got."""
    store = store or Store()
    ctx = _Distributed()
    device = select_device(options.device, ctx.local_rank)
    ctx.start(device)
    # On CPU, deterministic kernels (serial index_add/index_put accumulation) make runs, and resumed runs,
    # bit-identical; without them threads sum in varying order (~1e-7 drift per step). GPUs keep the fast ones.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(device.type == "cpu" or was_deterministic, warn_only=True)
    try:
        return _train(config, store, data_manifest, options, ctx, device)
    finally:
        torch.use_deterministic_algorithms(was_deterministic)
        ctx.stop()


def _train(
    config: TrainConfig,
    store: Store,
    data_manifest: Path | str | None,
    options: RunOptions,
    ctx: _Distributed,
    device: torch.device,
) -> TrainResult:
    workers = options.num_workers if options.num_workers is not None else (0 if device.type == "cpu" else 4)
    train_path = resolve_data(config.train_data, store, data_manifest)
    val_path = resolve_data(config.val_data, store, data_manifest) if config.val_data else None
    artifact = store.open(train_spec(config, train_path, val_path))
    checkpoints = artifact.path / "checkpoints"
    metrics_path = artifact.path / "metrics.jsonl"

    per_device_total = config.batch_size_per_device * ctx.world_size
    if config.effective_batch_size % per_device_total:
        raise ConfigError(
            f"effective_batch_size {config.effective_batch_size} is not a multiple of batch_size_per_device "
            f"{config.batch_size_per_device} × {ctx.world_size} device(s)"
        )
    accumulation = config.effective_batch_size // per_device_total
    if options.stage_data is not None:  # read from node-local disk; the artifact ids stay those of the store
        train_path = stage_artifact(train_path, options.stage_data)
        val_path = stage_artifact(val_path, options.stage_data) if val_path else None
    train_set = PairDataset(train_path)
    check_labelled(train_set, "train")
    val_set = PairDataset(val_path) if val_path else None
    if val_set is not None:
        check_labelled(val_set, "validation")
    plan = EffectiveBatchPlan(len(train_set), config.batch_size_per_device, ctx.world_size, accumulation, config.seed)
    if plan.steps_per_epoch == 0:
        raise ConfigError(f"{train_path}: {len(train_set)} pairs are fewer than one effective batch of {plan.effective_batch}")
    total_steps = plan.steps_per_epoch * config.epochs
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)

    if artifact.item_is_done(ITEM) and not options.force:
        record = artifact.read_item(ITEM) or {}
        return TrainResult(artifact.path, artifact.id, "already-done", total_steps, total_steps, summary=record.get("details", {}))

    if ctx.is_main:
        with artifact.lock():
            artifact.update_manifest([ITEM])
        if options.force:
            for path in (checkpoints / "last.pt", checkpoints / "best.pt", metrics_path):
                path.unlink(missing_ok=True)
            (artifact.path / "items" / f"{ITEM}.json").unlink(missing_ok=True)
        write_json(artifact.path / "config.json", {"train": config.to_dict(), "resolved": {
            "train_artifact": str(train_path), "val_artifact": str(val_path) if val_path else None,
            "world_size": ctx.world_size, "accumulation_steps": accumulation, "device": str(device)}})
    ctx.barrier()

    torch.manual_seed(config.seed)
    model = SceneFlowModel(config.model).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    step, best_value, resumed_from = 0, None, None
    last_path = checkpoints / "last.pt"
    if last_path.is_file():
        payload = read_checkpoint(last_path)
        model.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["training"]["optimizer"])
        step = int(payload["training"]["step"])
        best_value = payload["training"].get("best_value")
        torch.set_rng_state(payload["training"]["torch_rng_state"])
        resumed_from = step
    if ctx.is_main:
        _truncate_metrics(metrics_path, step)
        message = (
            f"train {artifact.path}: {count_parameters(model):,} parameters on {device}; effective batch "
            f"{plan.effective_batch} = {config.batch_size_per_device} per device × {ctx.world_size} device(s) × "
            f"{accumulation} accumulation; {total_steps} steps ({plan.steps_per_epoch} per epoch)"
            + (f"; resuming at step {step}" if resumed_from is not None else "")
        )
        log.info(message)
        if options.announce:
            print(message, file=sys.stderr, flush=True)
        _append_metrics(metrics_path, {"kind": "start", "step": step, "effective_batch_size": plan.effective_batch,
                                       "batch_size_per_device": config.batch_size_per_device,
                                       "world_size": ctx.world_size, "accumulation_steps": accumulation})
    network: torch.nn.Module = model
    ddp: DistributedDataParallel | None = None
    if ctx.world_size > 1:
        network = ddp = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if options.compile:
        network = torch.compile(network)  # type: ignore[assignment]
    writer = _tensorboard(artifact.path) if options.tensorboard and ctx.is_main else None
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if (config.bf16 and device.type == "cuda") else contextlib.nullcontext()

    def save(path: Path) -> None:
        if ctx.is_main:
            save_checkpoint(path, make_checkpoint(
                model, source={"kind": "train", "artifact_id": artifact.id},
                training={"step": step, "optimizer": optimizer.state_dict(), "best_value": best_value,
                          "torch_rng_state": torch.get_rng_state(), "epoch": step // plan.steps_per_epoch}))
        ctx.barrier()

    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", disable=not (options.progress and ctx.is_main))
    interrupted = False
    last_validated = None
    with _StopFlag() as stop:
        while step < total_steps:
            epoch, first = divmod(step, plan.steps_per_epoch)
            loader = DataLoader(
                train_set, batch_sampler=list(plan.micro_batches(epoch, ctx.rank, first)), collate_fn=collate_pairs,
                num_workers=workers, pin_memory=device.type == "cuda",
            )
            micro = iter(loader)
            for _ in range(first, plan.steps_per_epoch):
                started = time.perf_counter()
                model.train()
                loss_total = 0.0
                for a in range(accumulation):
                    batch = next(micro).to(device)
                    # Gradients are all-reduced once per step, on its last micro-batch.
                    sync = ddp.no_sync() if (ddp is not None and a < accumulation - 1) else contextlib.nullcontext()
                    with sync, autocast:
                        output = network(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size)
                        use = output.in_range & batch.flow_is_valid  # type: ignore[operator]
                        loss = batch_loss(config.loss, output.flow_residual_m.float(), batch.flow, use,  # type: ignore[arg-type]
                                          batch.flow_category, batch.pc0_batch, batch.batch_size) / accumulation  # type: ignore[arg-type]
                        loss.backward()
                    loss_total += float(loss.detach())
                max_norm = config.grad_clip_norm if config.grad_clip_norm is not None else math.inf
                grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm))
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                seconds = time.perf_counter() - started
                bar.update(1)
                bar.set_postfix(loss=f"{loss_total:.4f}")
                if ctx.is_main and (step % config.log_every_steps == 0 or step == total_steps):
                    entry = {"kind": "train", "step": step, "epoch": epoch, "loss": loss_total, "grad_norm": grad_norm,
                             "learning_rate": optimizer.param_groups[0]["lr"], "pairs_per_s": plan.effective_batch / seconds}
                    _append_metrics(metrics_path, entry)
                    if writer is not None:
                        writer.add_scalar("train/loss", loss_total, step)
                end_of_epoch = step % plan.steps_per_epoch == 0 or step == total_steps
                if end_of_epoch and val_set is not None:
                    metrics = _validate(model, val_set, device, workers) if ctx.is_main else {}
                    last_validated = step
                    if ctx.is_main:
                        _append_metrics(metrics_path, {"kind": "val", "step": step, "epoch": epoch, **metrics})
                        value = metrics.get(config.best_metric, math.nan)
                        better = LOWER_IS_BETTER[config.best_metric]
                        if not math.isnan(value) and (best_value is None or (value < best_value if better else value > best_value)):
                            best_value = value
                            save_checkpoint(checkpoints / "best.pt", make_checkpoint(
                                model, source={"kind": "train", "artifact_id": artifact.id, "step": step,
                                               config.best_metric: value}))
                        if writer is not None:
                            for name, number in metrics.items():
                                writer.add_scalar(f"val/{name}", number, step)
                    ctx.barrier()
                if end_of_epoch or step % config.checkpoint_every_steps == 0:
                    save(last_path)
                if ctx.any(stop.signal is not None):
                    if not (end_of_epoch or step % config.checkpoint_every_steps == 0):
                        save(last_path)
                    interrupted = True
                    break
                if step >= total_steps:
                    break
            del loader, micro
            if interrupted:
                break
    bar.close()
    if writer is not None:
        writer.close()
    if interrupted:
        log.warning("train %s: stopped by a signal at step %d; checkpoint saved, run again to resume", artifact.path, step)
        return TrainResult(artifact.path, artifact.id, "interrupted", step, total_steps, best_value, resumed_from)

    if ctx.is_main:
        if val_set is None:
            save_checkpoint(checkpoints / "best.pt", make_checkpoint(model, source={"kind": "train", "artifact_id": artifact.id, "step": step}))
        files = sorted(p for p in (last_path, checkpoints / "best.pt", metrics_path, artifact.path / "config.json") if p.is_file())
        details = {"steps": step, "best_metric": config.best_metric, "best_value": best_value,
                   "effective_batch_size": plan.effective_batch, "world_size": ctx.world_size,
                   "accumulation_steps": accumulation, "parameters": count_parameters(model), "validated_at": last_validated}
        artifact.write_item(ITEM, "done", files=files, details=details)
        with artifact.lock():
            artifact.update_manifest([ITEM])
    ctx.barrier()
    return TrainResult(artifact.path, artifact.id, "complete", step, total_steps, best_value, resumed_from)


@torch.no_grad()
def _validate(model: SceneFlowModel, dataset: PairDataset, device: torch.device, num_workers: int) -> dict[str, float]:
    """Official AV2 metrics (av2's functions) over every validation pair, point-weighted."""
    model.eval()
    rows = []
    loader = DataLoader(dataset, batch_size=1, collate_fn=collate_pairs, num_workers=num_workers)
    for batch in loader:
        batch = batch.to(device)
        output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size)
        rows.append(frame_rows(
            batch.pc0.cpu().numpy(), batch.ego1_SE3_ego0[0].cpu().numpy(), output.flow_residual_m.float().cpu().numpy(),
            batch.flow.cpu().numpy(), batch.flow_is_valid.cpu().numpy(), batch.flow_category.cpu().numpy()))  # type: ignore[union-attr]
    model.train()
    return summarize(rows)


def _append_metrics(path: Path, entry: dict[str, Any]) -> None:
    with open(path, "a") as handle:
        handle.write(json.dumps(entry, sort_keys=True) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep only what was logged up to the checkpoint we resume from (a start entry at that very step
    belongs to an attempt that died before its next checkpoint): the resumed run rewrites the rest."""
    if not path.is_file():
        return

    def keep(entry: dict[str, Any]) -> bool:
        return entry["step"] < step or (entry["step"] == step and entry["kind"] != "start")

    kept = [line for line in path.read_text().splitlines() if line.strip() and keep(json.loads(line))]
    atomic_write_text(path, "".join(line + "\n" for line in kept))


def _tensorboard(folder: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise PipelineError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(folder / "tensorboard"))


def read_metrics(artifact_path: Path) -> list[dict[str, Any]]:
    path = Path(artifact_path) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
