"""The train stage: DeFlow, FastFlow3D or DeltaFlow from preprocess artifacts, on CPU or GPUs, resumable.

One process, or DDP under ``torchrun`` or ``srun`` (``deflow_pipeline.devices``); per-device batch × devices ×
accumulation equals the config's effective batch, so a config means the same training on 1 or 8 devices.
``checkpoints/last.pt`` (saved periodically, after each validation and at the end) resumes a re-run of the same
command; ``best.pt`` keeps the best validation. SIGTERM or SIGUSR1 saves ``last.pt`` at the next step boundary (or
within a batch of a validation) and exits 75. The artifact has one item, ``model``; rank 0 records it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from deflow_pipeline.batches import EffectiveBatchPlan, PairBatch, PairDataset, check_labelled, collate_pairs
from deflow_pipeline.contracts.checkpoint_header import checkpoint_step
from deflow_pipeline.contracts.metrics_log import METRICS_FILE, read_metrics, rewrite_intact, truncate_metrics
from deflow_pipeline.contracts.pairs import ALL_PARTS, NO_PARTS
from deflow_pipeline.devices import Distributed, process_rank, select_device
from deflow_pipeline.errors import ConfigError, InputError, PipelineError
from deflow_pipeline.kernel import (
    EXIT_INTERRUPTED,
    ItemInterrupted,
    ItemResult,
    ItemWork,
    RunOptions,
    Stage,
    StageRun,
    Target,
    run_stage,
)
from deflow_pipeline.model.checkpoints import PointsFrame, load_model
from deflow_pipeline.model.deflow import count_parameters
from deflow_pipeline.model.init import initialize_weights
from deflow_pipeline.model.registry import FlowModel, build_model
from deflow_pipeline.model.sparse import convert_sync_batchnorm
from deflow_pipeline.progress import Progress
from deflow_pipeline.references import Request, data_points_frame, resolve_train
from deflow_pipeline.specs import RUN_CONFIG_FILE, TrainConfig, TrainRunConfig
from deflow_pipeline.store import Artifact, ArtifactStatus, InputArtifact, ItemStatus, Manifest, stage_artifact
from deflow_pipeline.training.augment import augment_batch
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState
from deflow_pipeline.training.loop import LoopSetup, choose_objective, train_loop
from deflow_pipeline.training.run_log import RunLog
from deflow_pipeline.training.schedule import learning_rate_at
from deflow_pipeline.training.tracking import Tracker, default_run_name
from deflow_pipeline.training.validation import validation_pairs
from deflow_pipeline.training.validator import Validator
from deflow_pipeline.workspace import Workspace

ITEM = "model"
FRESH_DIR = ".fresh"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainPlan:
    config: TrainConfig
    train: InputArtifact
    val: InputArtifact | None
    pseudolabels: InputArtifact | None = None  # loss seflow
    init: FlowModel | None = None  # fine-tuning: the model of the checkpoint the weights start from
    points_frame: PointsFrame = "ego"  # the data's (an import of the authors' files may be up_lidar): the weights'
    init_step: int = 0  # fine-tuning: the step its checkpoint was saved at (its curves go on from there)


class TrainStage(Stage[TrainConfig, TrainPlan]):
    name = "train"
    config_type = TrainConfig
    item_noun = "model"
    progress_unit = "model"
    distributed = True

    resolve = staticmethod(resolve_train)

    def open(self, request: Request, workspace: Workspace) -> Target[TrainPlan]:
        config: TrainConfig = request.config
        artifact = workspace.store.open(request.spec)
        train, val = request.inputs["train"], request.inputs.get("val")
        checkpoint = request.predictors[0].checkpoint if request.predictors else None  # checked to fit the config's model
        init = load_model(checkpoint)[0] if checkpoint is not None else None
        init_step = checkpoint_step(checkpoint) if checkpoint is not None else 0
        plan = TrainPlan(config, train, val, request.inputs.get("pseudolabels"), init, data_points_frame(train), init_step)  # type: ignore[arg-type]
        return Target(artifact, (ITEM,), plan, records=process_rank() == 0)

    @contextlib.contextmanager
    def prepare(self, target: Target[TrainPlan], options: RunOptions, todo: Sequence[str]) -> Iterator[ItemWork]:
        finished = None if (options.force or not todo) else _finished_run(target.artifact, target.records)
        if finished is not None:  # trained, only its log was damaged: the log rebuilt, the model kept
            yield lambda item: finished
            return
        if not todo:  # trained already: no process group, no device
            _remove_abandoned_fresh_run(target.artifact)
            yield functools.partial(self.run_item, target)
            return
        ctx = Distributed()
        device = select_device(options.device, ctx.local_rank)
        ctx.start(device, options.collective_timeout_s)
        # On CPU, deterministic kernels (serial index_add/index_put accumulation) make runs, and resumed runs,
        # bit-identical; without them threads sum in varying order (~1e-7 drift per step). GPUs keep the fast ones.
        was_deterministic = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(device.type == "cpu" or was_deterministic, warn_only=True)
        try:
            yield lambda item: _Training(target, options, ctx, device).run()
            ctx.barrier()  # rank 0 has recorded the model: every rank sees the same artifact when it returns
        finally:
            torch.use_deterministic_algorithms(was_deterministic)
            ctx.stop()

    def summarize(self, target: Target[TrainPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        state = manifest.items.get(ITEM)
        if state is None or state.status != ItemStatus.DONE:
            return "", [], {}
        details = dict(state.details)
        best = details.get("best_value")
        best_text = f", best {details.get('best_metric')} {best:.4f}" if best is not None else ""
        # How the steps were taken, from the run's own log: one process, or resumed where a stopped one left off.
        starts = [entry["step"] for entry in read_metrics(target.artifact.path) if entry.get("kind") == "start"]
        resumed = f", resumed at step {', '.join(str(step) for step in starts[1:])}" if len(starts) > 1 else ""
        skipped = f", {details['skipped_steps']} skipped (non-finite loss)" if details.get("skipped_steps") else ""
        notes = [f"trained {details.get('steps')} steps{resumed}{skipped}{best_text}",
                 "files: checkpoints/last.pt, checkpoints/best.pt, metrics.jsonl"]
        return "", notes, details


def _finished_run(artifact: Artifact, records: bool) -> ItemResult | None:
    """The files and details of a finished training whose only damage is to metrics.jsonl (a torn or appended
    line): the checkpoints, not the log, hold the training, so it is never trained again for that. The process
    that records rebuilds the log from its intact entries and records the run done again. None: not such a run."""
    record = artifact.read_item(ITEM)
    if record is None or record.status != ItemStatus.DONE or not (artifact.path / METRICS_FILE).is_file():
        return None
    held = [entry for entry in record.files if entry.path != METRICS_FILE]
    if not held or not all(entry.is_present(artifact.path) for entry in held):
        return None
    files = [artifact.path / entry.path for entry in record.files]
    if records:
        try:
            with artifact.item_lock(ITEM, wait=False):
                dropped = rewrite_intact(artifact.path / METRICS_FILE)
                artifact.write_item(ITEM, ItemStatus.DONE, files=files, details=record.details)
        except PipelineError:  # another process holds the run: the usual path says who
            return None
        message = (f"train {artifact.path}: {METRICS_FILE} had {dropped} line(s) that are not log entries: rebuilt from "
                   "the intact ones; the trained model is kept")
        log.warning(message)
        print(message, file=sys.stderr, flush=True)
    return files, dict(record.details)


def _remove_abandoned_fresh_run(artifact: Artifact) -> None:
    """A forced run killed before it completed leaves its .fresh/ (checkpoints: 100 MiB and more) beside the model
    it would have replaced; once no process trains this artifact it is only garbage (a new --force starts over)."""
    fresh = artifact.path / FRESH_DIR
    if not fresh.is_dir() or not os.access(artifact.path, os.W_OK):
        return
    with contextlib.suppress(PipelineError), artifact.item_lock(ITEM, wait=False):  # held: a run is at work there
        shutil.rmtree(fresh, ignore_errors=True)


class _Training:
    """One process's share of one training run: data, model, optimizer, and the loop over steps."""

    def __init__(self, target: Target[TrainPlan], options: RunOptions, ctx: Distributed, device: torch.device) -> None:
        self.artifact, self.config, self.options, self.ctx, self.device = target.artifact, target.context.config, options, ctx, device
        self.plan = target.context
        config = self.config
        self.workers = _worker_count(options.workers, device, announce=options.announce and ctx.is_main)
        self.accumulation = config.accumulation_for(ctx.world_size)
        train_path = target.context.train.path
        val_path = target.context.val.path if target.context.val else None
        if options.stage_data is not None:  # read from node-local disk; the artifact ids stay those of the store
            train_path = stage_artifact(train_path, options.stage_data)
            val_path = stage_artifact(val_path, options.stage_data) if val_path else None
        self.train_path, self.val_path = train_path, val_path
        if target.context.pseudolabels is not None:
            # Self-supervised: the pairs without any flow label (the split may have none), and the pseudo-labels.
            labelled = target.context.pseudolabels
            # An incomplete pseudolabel artifact (--allow-incomplete): train on the logs it has labels for, and say so.
            logs = labelled.manifest.items_with(ItemStatus.DONE) if labelled.manifest.status != ArtifactStatus.COMPLETE else None
            if logs is not None:
                log.warning("train: pseudo-labels of %d of %d logs are done (%s): training on those logs only",
                            len(logs), len(labelled.manifest.items), labelled.path)
            self.train_set = PairDataset(train_path, NO_PARTS, pseudolabels=labelled.path, logs=logs, num_frames=config.model.num_frames,
                                         whole_windows=config.train_windows == "whole")
            if len(self.train_set) == 0:
                raise InputError(train_path, "train data has no pairs" + (" with pseudo-labels" if logs is not None else ""))
        else:
            self.train_set = PairDataset(train_path, num_frames=config.model.num_frames, whole_windows=config.train_windows == "whole")
            check_labelled(self.train_set, "train")
        self.batches = EffectiveBatchPlan(len(self.train_set), config.batch_size_per_device, ctx.world_size,
                                          self.accumulation, config.seed)
        if self.batches.steps_per_epoch == 0:
            raise ConfigError(f"{train_path}: {len(self.train_set)} pairs are fewer than one effective batch of "
                              f"{self.batches.effective_batch}")
        self.validator: Validator | None = None
        if val_path:
            # Scored on av2's ground truth, as eval does: every pair (history repeats at a log's start, as in eval).
            val_set = PairDataset(val_path, ALL_PARTS, num_frames=config.model.num_frames, whole_windows=False)
            check_labelled(val_set, "validation")
            self.validator = Validator(val_set, validation_pairs(val_set, config.val_subset), config.best_metric.value,
                                       config.val_batch_size, self.workers, options.progress,
                                       options.progress_interval_s, self.batches.steps_per_epoch)
        self.total_steps = self.batches.steps_per_epoch * config.epochs
        if config.max_steps is not None:
            self.total_steps = min(self.total_steps, config.max_steps)
        # Start over (--force, or a finished run whose files were damaged) beside the old result, in .fresh/,
        # and put it in place only when complete: a killed forced run loses nothing. Otherwise resume in place.
        record = self.artifact.read_item(ITEM)
        self.fresh = options.force or (record is not None and (record.status == ItemStatus.DONE or bool(record.details.get("damaged"))))
        self.work_dir = self.artifact.path / FRESH_DIR if self.fresh else self.artifact.path
        self.checkpoints = self.work_dir / "checkpoints"
        self.metrics_path = self.work_dir / METRICS_FILE

    def run(self) -> ItemResult:
        """Wire the loop (``training.loop``): the model and optimizer from last.pt or fresh, this rank's batches, the
        objective, the checkpointer and the validation; then run it and put the result in place."""
        config, ctx, batches = self.config, self.ctx, self.batches
        self._open_work_dir()
        model, optimizer = self._model_and_optimizer()
        checkpointer = Checkpointer(self.checkpoints, self.artifact.id, ctx, batches.steps_per_epoch, self.plan.points_frame)
        state = checkpointer.resume(model, optimizer)
        run_log = self._open_log(model, state) if ctx.is_main else None
        network, ddp = self._wrapped(model)
        validator = self.validator
        setup = LoopSetup(
            model=model, network=network, ddp=ddp, optimizer=optimizer,
            objective=choose_objective(config.loss, model, config.invalid_points, config.seflow),
            micro_batches=self._micro_batches,
            # Augmentation draws by (seed, step, micro-batch): reproducible, and different on each rank.
            augment=lambda batch, step, index: augment_batch(batch, config.augment, config.seed, step, index),
            learning_rate=lambda step: learning_rate_at(step, batches.steps_per_epoch, config.epochs, config.learning_rate, config.schedule),
            checkpointer=checkpointer,
            validate=(None if validator is None else
                      lambda state, stopped: validator(model, state, self.device, ctx, checkpointer, run_log, stopped)),
            validates_after=lambda done: config.validates_after(done, batches.steps_per_epoch, self.total_steps),
            validate_first=self.plan.init is not None and state.resumed_from is None,
            ctx=ctx, device=self.device,
            autocast=torch.autocast("cuda", dtype=torch.bfloat16) if (config.bf16 and self.device.type == "cuda") else contextlib.nullcontext(),
            accumulation=self.accumulation, steps_per_epoch=batches.steps_per_epoch, effective_batch=batches.effective_batch,
            total_steps=self.total_steps, log_every_steps=config.log_every_steps, checkpoint_every_steps=config.checkpoint_every_steps,
            grad_clip_norm=config.clip_norm_of_mean, run_log=run_log, data_path=self.train_path,
            bar=Progress(self.total_steps, "train", "step", self.options.progress if ctx.is_main else "off",
                         self.options.progress_interval_s, initial=state.step))
        try:
            stopped = train_loop(setup, state)
        finally:
            setup.bar.close()
            if run_log is not None:
                run_log.close()
        if stopped is not None:
            raise ItemInterrupted(stopped)
        return self._finish(model, checkpointer, state)

    def _open_work_dir(self) -> None:
        """The folder the run writes in (rank 0 makes it), with the run's own config beside the checkpoints."""
        if self.ctx.is_main:
            if self.fresh:
                shutil.rmtree(self.work_dir, ignore_errors=True)
            self.checkpoints.mkdir(parents=True, exist_ok=True)
            TrainRunConfig(self.config.to_dict(), str(self.train_path), str(self.val_path) if self.val_path else None,
                           self.ctx.world_size, self.accumulation, str(self.device)).write(self.work_dir)
        self.ctx.barrier()

    def _model_and_optimizer(self) -> tuple[FlowModel, torch.optim.Optimizer]:
        """The seeded model (or the fine-tuned checkpoint's weights) on the device, and a fresh Adam."""
        config = self.config
        model = seeded_model(config)
        if self.plan.init is not None:  # fine-tuning: its weights, a fresh optimizer
            model.load_state_dict(self.plan.init.state_dict())
        if self.ctx.world_size > 1 and config.sync_batchnorm and self.device.type == "cuda":  # torch's SyncBatchNorm: GPUs only
            model = convert_sync_batchnorm(model)  # type: ignore[assignment]
        model = model.to(self.device)
        return model, torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)

    def _open_log(self, model: FlowModel, state: TrainState) -> RunLog:
        """metrics.jsonl cut back to the resumed step, and its "start" row; the tracker when asked for."""
        truncate_metrics(self.metrics_path, state.step)
        self._announce(model, state.step, resumed=state.resumed_from is not None)
        run_log = RunLog(self.metrics_path, self._tracker(model) if self.config.tracking.enabled else None)
        run_log.row({"kind": "start", "step": state.step, "effective_batch_size": self.batches.effective_batch,
                     "batch_size_per_device": self.config.batch_size_per_device, "world_size": self.ctx.world_size,
                     "accumulation_steps": self.accumulation, "cpu_threads": torch.get_num_threads(),
                     **({"init_step": self.plan.init_step} if self.plan.init is not None else {})})
        return run_log

    def _wrapped(self, model: FlowModel) -> tuple[torch.nn.Module, DistributedDataParallel | None]:
        """What the step calls: the model, under DDP with several processes, compiled when asked."""
        network: torch.nn.Module = model
        ddp: DistributedDataParallel | None = None
        if self.ctx.world_size > 1:
            network = ddp = DistributedDataParallel(model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        if self.options.compile:
            network = torch.compile(network)  # type: ignore[assignment]
        return network, ddp

    def _micro_batches(self, epoch: int, position: int) -> Iterator[PairBatch]:
        return iter(DataLoader(self.train_set, batch_sampler=list(self.batches.micro_batches(epoch, self.ctx.rank, position)),
                               collate_fn=collate_pairs, num_workers=self.workers, pin_memory=self.device.type == "cuda"))

    def _finish(self, model: FlowModel, checkpointer: Checkpointer, state: TrainState) -> ItemResult:
        """The finished run's files in place (a fresh run replaces the old one only now), and its record."""
        config, ctx = self.config, self.ctx
        steps_done = max(state.step, self.total_steps)
        ran = steps_done - (state.resumed_from or 0)
        if ran > 0 and state.skipped_steps * 2 > ran:  # not a trained model: never complete, never read downstream
            raise PipelineError(
                f"training diverged: {state.skipped_steps} of the {ran} steps of this run had a non-finite loss or gradient "
                f"and were skipped; lower learning_rate (or set grad_clip_norm) and train again with --force")
        if ctx.is_main and self.validator is None:
            checkpointer.save_best(model, steps_done)
        names = ("checkpoints/last.pt", "checkpoints/best.pt", METRICS_FILE, RUN_CONFIG_FILE)
        if ctx.is_main and self.fresh:  # the new run is complete: now it replaces the old one
            for name in names:
                if (self.work_dir / name).is_file():
                    (self.artifact.path / name).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(self.work_dir / name, self.artifact.path / name)
            shutil.rmtree(self.work_dir, ignore_errors=True)
        files = sorted(self.artifact.path / name for name in names if (self.artifact.path / name).is_file())
        details = {"steps": steps_done, "best_metric": config.best_metric.value, "best_value": state.best_value,
                   "effective_batch_size": self.batches.effective_batch, "world_size": ctx.world_size,
                   "accumulation_steps": self.accumulation, "parameters": count_parameters(model),
                   "validated_at": state.last_validated, "skipped_steps": state.skipped_steps,
                   "incomplete_inputs": [f"{data.manifest.stage} {data.id}: {data.manifest.status}"
                                         for data in (self.plan.train, self.plan.val, self.plan.pseudolabels)
                                         if data is not None and data.manifest.status != ArtifactStatus.COMPLETE]}
        return files, details

    def _tracker(self, model: FlowModel) -> Tracker:
        config = self.config
        name = config.tracking.run_name or default_run_name(config.loss, config.model, self.artifact.id)
        run_config = {**config.to_dict(), "artifact_id": self.artifact.id, "world_size": self.ctx.world_size,
                      "accumulation_steps": self.accumulation, "parameters": count_parameters(model)}
        return Tracker(config.tracking, self.artifact.path, name, self.artifact.id[:32], run_config)

    def _announce(self, model: FlowModel, start: int, resumed: bool) -> None:
        message = (
            f"train {self.artifact.path}: {count_parameters(model):,} parameters on {self.device}; effective batch "
            f"{self.batches.effective_batch} = {self.config.batch_size_per_device} per device × {self.ctx.world_size} "
            f"device(s) × {self.accumulation} accumulation; {self.total_steps} steps ({self.batches.steps_per_epoch} per epoch)"
            + (f"; resuming at step {start}" if resumed else "")
        )
        log.info(message)
        if self.options.announce:
            print(message, file=sys.stderr, flush=True)


def _worker_count(requested: int | None, device: torch.device, announce: bool) -> int:
    """DataLoader workers: as asked, but never more than this machine's cores (each worker is a process)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if requested is None:
        return 0 if device.type == "cpu" else min(4, cores)
    if requested > cores:
        message = f"train: --workers {requested} is more than the {cores} core(s) here; using {cores}"
        log.warning(message)
        if announce:
            print(message, file=sys.stderr, flush=True)
        return cores
    return requested


def train(config: TrainConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Train (or resume) the model of ``config``; the run says where the artifact is and how far it got."""
    return run_stage(TrainStage(), config, workspace or Workspace.at(), options)


def seeded_model(config: TrainConfig) -> FlowModel:
    """The network a run starts from: built under its seed, then initialised as ``weight_init`` says (the authors'
    trainer applies its rule to every model it builds, DeltaFlow too)."""
    torch.manual_seed(config.seed)
    return initialize_weights(build_model(config.model), config.weight_init)  # type: ignore[return-value]


__all__ = ["EXIT_INTERRUPTED", "seeded_model", "TrainConfig", "TrainStage", "train"]
