"""The train stage: DeFlow (or FastFlow3D) from preprocess artifacts, on CPU or GPUs, resumable.

One loop for every setting: one process, or DistributedDataParallel under ``torchrun`` or ``srun`` (gloo on
CPU, NCCL on GPUs; ``deflow_pipeline.training.distributed``). The effective batch is a config value; per-device batch
× devices × accumulation must equal it, so the same config means the same training on 1 or 8 devices.
Checkpoints (``checkpoints/last.pt`` every ``checkpoint_every_steps``, after each validation and at the end,
``best.pt`` by the validation metric) hold the model, optimizer, step and best score: a re-run of the same
command resumes from ``last.pt`` and, on CPU with a fixed seed, ends with the same weights as an uninterrupted run. SIGTERM or
SIGUSR1 (cluster preemption) saves ``last.pt`` at the next step boundary, or within one batch of a validation
(which the resumed run then does first), and exits with code 75.

Validation (``deflow_pipeline.training.validation``) runs on every rank, each on its share of the pairs; curves go to
``metrics.jsonl`` and, when the config's ``tracking`` asks, to TensorBoard and W&B (``deflow_pipeline.training.tracking``).

The artifact has one item, ``model``; every process of a DDP job works on it, rank 0 records it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from deflow_pipeline.contracts.pairs import ALL_PARTS, NO_PARTS
from deflow_pipeline.errors import ConfigError, InputError, PipelineError
from deflow_pipeline.inference.predictor import Predictor, resolve_predictor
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
from deflow_pipeline.model.deflow import SceneFlowModel, count_parameters, initialize_weights
from deflow_pipeline.model.losses import batch_loss, loss_targets
from deflow_pipeline.model.seflow_loss import SeFlowWeights, seflow_batch_loss
from deflow_pipeline.model.voxelize import in_grid
from deflow_pipeline.progress import Progress
from deflow_pipeline.references import resolve_data, resolve_pseudolabels, train_artifact_spec
from deflow_pipeline.specs import RUN_CONFIG_FILE, TrainConfig, TrainRunConfig
from deflow_pipeline.store import Artifact, InputArtifact, Manifest, stage_artifact
from deflow_pipeline.training.augment import augment_batch
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState
from deflow_pipeline.training.data import EffectiveBatchPlan, PairBatch, PairDataset, check_labelled, collate_pairs
from deflow_pipeline.training.distributed import Distributed, process_rank, select_device
from deflow_pipeline.training.host_memory import peak_rss_mib, release_freed_memory
from deflow_pipeline.training.metrics_log import METRICS_FILE, read_metrics, rewrite_intact, truncate_metrics
from deflow_pipeline.training.run_log import RunLog
from deflow_pipeline.training.schedule import learning_rate_at
from deflow_pipeline.training.tracking import Tracker, default_run_name
from deflow_pipeline.training.validation import validation_pairs
from deflow_pipeline.training.validator import Validator
from deflow_pipeline.workspace import Workspace

ITEM = "model"
FRESH_DIR = ".fresh"
#: A step whose loss or gradient is NaN/inf is skipped; this many in a row end the run with an error.
MAX_NONFINITE_STEPS_IN_A_ROW = 5
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainPlan:
    config: TrainConfig
    train: InputArtifact
    val: InputArtifact | None
    pseudolabels: InputArtifact | None = None  # loss seflow
    init: Predictor | None = None  # fine-tuning: the checkpoint the weights start from


class TrainStage(Stage[TrainConfig, TrainPlan]):
    name = "train"
    config_type = TrainConfig
    item_noun = "model"
    progress_unit = "model"
    distributed = True

    def open(self, config: TrainConfig, workspace: Workspace) -> Target[TrainPlan]:
        artifact = workspace.store.open(train_artifact_spec(config, workspace))  # the init checkpoint checked there
        train = resolve_data(config.train_data, workspace)
        val = resolve_data(config.val_data, workspace) if config.val_data else None
        init = resolve_predictor(config.init_from, workspace) if config.init_from else None
        plan = TrainPlan(config, train, val, resolve_pseudolabels(config, train, workspace), init)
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
        if state is None or state.status != "done":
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
    if record is None or record.status != "done" or not (artifact.path / METRICS_FILE).is_file():
        return None
    held = [entry for entry in record.files if entry.path != METRICS_FILE]
    if not held or not all(entry.is_present(artifact.path) for entry in held):
        return None
    files = [artifact.path / entry.path for entry in record.files]
    if records:
        try:
            with artifact.item_lock(ITEM, wait=False):
                dropped = rewrite_intact(artifact.path / METRICS_FILE)
                artifact.write_item(ITEM, "done", files=files, details=record.details)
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


class _Training:
    """One process's share of one training run: data, model, optimizer, and the loop over steps."""

    def __init__(self, target: Target[TrainPlan], options: RunOptions, ctx: Distributed, device: torch.device) -> None:
        self.artifact, self.config, self.options, self.ctx, self.device = target.artifact, target.context.config, options, ctx, device
        self.plan = target.context
        config = self.config
        self.workers = _worker_count(options.workers, device, announce=options.announce and ctx.is_main)
        per_device_total = config.batch_size_per_device * ctx.world_size
        if config.effective_batch_size % per_device_total:
            raise ConfigError(
                f"effective_batch_size {config.effective_batch_size} is not a multiple of batch_size_per_device "
                f"{config.batch_size_per_device} × {ctx.world_size} device(s)"
            )
        self.accumulation = config.effective_batch_size // per_device_total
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
            logs = labelled.manifest.items_with("done") if labelled.manifest.status != "complete" else None
            if logs is not None:
                log.warning("train: pseudo-labels of %d of %d logs are done (%s): training on those logs only",
                            len(logs), len(labelled.manifest.items), labelled.path)
            self.train_set = PairDataset(train_path, NO_PARTS, pseudolabels=labelled.path, logs=logs)
            if len(self.train_set) == 0:
                raise InputError(train_path, "train data has no pairs" + (" with pseudo-labels" if logs is not None else ""))
        else:
            self.train_set = PairDataset(train_path)
            check_labelled(self.train_set, "train")
        self.batches = EffectiveBatchPlan(len(self.train_set), config.batch_size_per_device, ctx.world_size,
                                          self.accumulation, config.seed)
        if self.batches.steps_per_epoch == 0:
            raise ConfigError(f"{train_path}: {len(self.train_set)} pairs are fewer than one effective batch of "
                              f"{self.batches.effective_batch}")
        self.validator: Validator | None = None
        if val_path:
            val_set = PairDataset(val_path, ALL_PARTS)  # scored on av2's ground truth, as eval does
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
        self.fresh = options.force or (record is not None and (record.status == "done" or bool(record.details.get("damaged"))))
        self.work_dir = self.artifact.path / FRESH_DIR if self.fresh else self.artifact.path
        self.checkpoints = self.work_dir / "checkpoints"
        self.metrics_path = self.work_dir / METRICS_FILE

    def run(self) -> ItemResult:
        """The loop over optimizer steps, from where last.pt left off (one comment per phase)."""
        config, ctx, batches = self.config, self.ctx, self.batches
        self._open_work_dir()
        model, optimizer = self._model_and_optimizer()
        checkpointer = Checkpointer(self.checkpoints, self.artifact.id, ctx, batches.steps_per_epoch)
        state = checkpointer.resume(model, optimizer)
        run_log = self._open_log(model, state) if ctx.is_main else None
        network, ddp = self._wrapped(model)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if (config.bf16 and self.device.type == "cuda") else contextlib.nullcontext()
        bar = Progress(self.total_steps, "train", "step", self.options.progress if ctx.is_main else "off",
                       self.options.progress_interval_s, initial=state.step)

        def stopped(in_validation: bool, save: bool = True) -> ItemInterrupted:
            state.validation_pending = in_validation
            if save:
                checkpointer.save_last(model, optimizer, state)
            bar.close()
            if run_log is not None:
                run_log.close()
            where = " during its validation" if in_validation else ""
            return ItemInterrupted(f"stopped by a signal at step {state.step}/{self.total_steps}{where}; checkpoint saved")

        with _StopFlag() as stop:
            validate = (functools.partial(self.validator, model, state, self.device, ctx, checkpointer, run_log,
                                          lambda: stop.signal is not None) if self.validator is not None else None)
            # A fine-tuning run validates its starting weights first (step 0); a run stopped in a validation redoes it.
            if validate is not None and (state.validation_pending or (self.plan.init is not None and state.resumed_from is None)):
                if not validate():
                    raise stopped(in_validation=True)
                state.validation_pending = False
                checkpointer.save_last(model, optimizer, state)
            state.validation_pending = False  # (also when there is no validation split to redo it on)
            micro: Iterator[PairBatch] | None = None
            for step in range(state.step, self.total_steps):  # step: the 0-based index of the optimizer step taken now
                epoch, position = divmod(step, batches.steps_per_epoch)
                # Data: each epoch's seeded order, from the position a resumed run starts at.
                if micro is None or position == 0:
                    micro = self._micro_batches(epoch, position)
                # Learning rate: a function of the step (the schedule), so a resumed run agrees.
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate_at(step, batches.steps_per_epoch, config.epochs, config.learning_rate, config.schedule)
                # Forward, backward, clip, update: skipped where any rank saw a non-finite loss or gradient.
                started = time.perf_counter()
                loss, grad_norm, finite = self._step(network, ddp, model, optimizer, micro, autocast, step)
                state.step = step + 1
                self._count_nonfinite(state, finite, loss, grad_norm)
                # Log: the progress line every step, a metrics.jsonl row every log_every_steps.
                bar.update(1, loss=loss, lr=optimizer.param_groups[0]["lr"])
                if run_log is not None and (state.step % config.log_every_steps == 0 or state.step == self.total_steps):
                    self._log_step(run_log, state, epoch, loss, grad_norm, optimizer, time.perf_counter() - started)
                # Validate, keeping best.pt.
                validated = validate is not None and config.validates_after(state.step, batches.steps_per_epoch, self.total_steps)
                if validated and validate is not None and not validate():
                    raise stopped(in_validation=True)
                # Checkpoint last.pt every checkpoint_every_steps, after a validation (its best score with the weights
                # best.pt now holds) and at the end; not at every epoch end: a small dataset's epochs are a few steps.
                saved = validated or state.step % config.checkpoint_every_steps == 0 or state.step == self.total_steps
                if saved:
                    checkpointer.save_last(model, optimizer, state)
                # Stop here when a signal reached any rank: last.pt holds this step.
                if ctx.any(stop.signal is not None):
                    raise stopped(in_validation=False, save=not saved)
        bar.close()
        if run_log is not None:
            run_log.close()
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

    def _model_and_optimizer(self) -> tuple[SceneFlowModel, torch.optim.Optimizer]:
        """The seeded model (or the fine-tuned checkpoint's weights) on the device, and a fresh Adam."""
        config = self.config
        torch.manual_seed(config.seed)
        model = initialize_weights(SceneFlowModel(config.model), config.weight_init)
        if self.plan.init is not None and self.plan.init.model is not None:  # fine-tuning: its weights, a fresh optimizer
            model.load_state_dict(self.plan.init.model.state_dict())
        if self.ctx.world_size > 1 and config.sync_batchnorm and self.device.type == "cuda":  # torch's SyncBatchNorm: GPUs only
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        model = model.to(self.device)
        return model, torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)

    def _open_log(self, model: SceneFlowModel, state: TrainState) -> RunLog:
        """metrics.jsonl cut back to the resumed step, and its "start" row; the tracker when asked for."""
        truncate_metrics(self.metrics_path, state.step)
        self._announce(model, state.step, resumed=state.resumed_from is not None)
        run_log = RunLog(self.metrics_path, self._tracker(model) if self.config.tracking.enabled else None)
        run_log.row({"kind": "start", "step": state.step, "effective_batch_size": self.batches.effective_batch,
                     "batch_size_per_device": self.config.batch_size_per_device, "world_size": self.ctx.world_size,
                     "accumulation_steps": self.accumulation, "cpu_threads": torch.get_num_threads()})
        return run_log

    def _wrapped(self, model: SceneFlowModel) -> tuple[torch.nn.Module, DistributedDataParallel | None]:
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

    def _count_nonfinite(self, state: TrainState, finite: bool, loss: float, grad_norm: float) -> None:
        """A skipped step is counted and warned of; too many in a row end the run (it diverged)."""
        if finite:
            state.bad_in_a_row = 0
            return
        state.skipped_steps += 1
        state.bad_in_a_row += 1
        log.warning("train step %d: non-finite loss %s or gradient norm %s: step skipped", state.step, loss, grad_norm)
        if state.bad_in_a_row >= MAX_NONFINITE_STEPS_IN_A_ROW:
            raise PipelineError(
                f"training diverged: {state.bad_in_a_row} steps in a row up to step {state.step} had a non-finite loss "
                f"or gradient (last loss {loss}); lower learning_rate or check the data ({self.train_path})")

    def _log_step(self, run_log: RunLog, state: TrainState, epoch: int, loss: float, grad_norm: float,
                  optimizer: torch.optim.Optimizer, seconds: float) -> None:
        figures = {"loss": loss, "grad_norm": grad_norm, "learning_rate": optimizer.param_groups[0]["lr"],
                   "pairs_per_s": self.batches.effective_batch / seconds, "host_peak_rss_mib": round(peak_rss_mib()),
                   **_device_memory(self.device)}
        run_log.row({"kind": "train", "step": state.step, "epoch": epoch, **figures, "skipped_steps": state.skipped_steps})
        run_log.curves("train", figures, state.step)

    def _finish(self, model: SceneFlowModel, checkpointer: Checkpointer, state: TrainState) -> ItemResult:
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
                                         if data is not None and data.manifest.status != "complete"]}
        return files, details

    def _step(self, network: torch.nn.Module, ddp: DistributedDataParallel | None, model: SceneFlowModel,
              optimizer: torch.optim.Optimizer, micro: Iterator[PairBatch], autocast: Any, step: int) -> tuple[float, float, bool]:
        """One optimizer step over ``accumulation`` micro-batches; returns (loss, gradient norm before clipping,
        whether the step was taken: not when any process saw a non-finite loss or gradient)."""
        config = self.config
        model.train()
        loss_total = 0.0
        for a in range(self.accumulation):
            # Augmentation draws by (seed, step, this rank's micro-batch): reproducible, and different on each rank.
            batch = augment_batch(next(micro), config.augment, config.seed, step, self.ctx.rank * self.accumulation + a).to(self.device)
            # Gradients are all-reduced once per step, on its last micro-batch.
            sync = ddp.no_sync() if (ddp is not None and a < self.accumulation - 1) else contextlib.nullcontext()
            with sync, autocast:
                output = network(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size)
                if config.loss == "seflow":
                    settings = config.seflow
                    clusters = batch.require_clusters()
                    loss = seflow_batch_loss(
                        batch.pc0, output.flow_residual_m.float(), output.in_range, batch.pc0_batch, clusters.pc0,
                        batch.pc1, in_grid(batch.pc1, model.grid), batch.pc1_batch, clusters.pc1, batch.batch_size,
                        SeFlowWeights(settings.chamfer, settings.dynamic_chamfer, settings.static, settings.cluster),
                        settings.truncate_m ** 2, settings.dynamic_gate_points) / self.accumulation
                else:
                    labels = batch.require_labels()
                    target, use = loss_targets(output.in_range, labels.flow_residual_m, labels.is_valid, config.invalid_points)
                    loss = batch_loss(config.loss, output.flow_residual_m.float(), target, use, labels.category,
                                      batch.pc0_batch, batch.batch_size) / self.accumulation
                loss.backward()
            loss_total += float(loss.detach())
        max_norm = config.grad_clip_norm if config.grad_clip_norm is not None else math.inf
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm))
        # A NaN/inf loss or gradient would poison every weight: skip the update (all ranks alike).
        finite = not self.ctx.any(not (math.isfinite(loss_total) and math.isfinite(grad_norm)))
        if finite:
            optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        release_freed_memory()  # else the heap grows for the whole run (host_memory.py)
        return loss_total, grad_norm, finite

    def _tracker(self, model: SceneFlowModel) -> Tracker:
        config = self.config
        name = config.tracking.run_name or default_run_name(
            config.loss, config.model.decoder, config.model.gru_iterations, config.model.voxel_size_m, self.artifact.id)
        run_config = {**config.to_dict(), "artifact_id": self.artifact.id, "world_size": self.ctx.world_size,
                      "accumulation_steps": self.accumulation, "parameters": count_parameters(model)}
        return Tracker(config.tracking, self.artifact.path, name, self.artifact.id[:32], run_config)

    def _announce(self, model: SceneFlowModel, start: int, resumed: bool) -> None:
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


def _device_memory(device: torch.device) -> dict[str, float]:
    """Peak GPU memory since the last row (MiB), for the curves; nothing on CPU."""
    if device.type != "cuda":
        return {}
    peak = torch.cuda.max_memory_allocated(device) / 2**20
    torch.cuda.reset_peak_memory_stats(device)
    return {"gpu_memory_peak_mib": peak}


def train(config: TrainConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Train (or resume) the model of ``config``; the run says where the artifact is and how far it got."""
    return run_stage(TrainStage(), config, workspace or Workspace.at(), options)


__all__ = ["EXIT_INTERRUPTED", "TrainConfig", "TrainStage", "train"]
