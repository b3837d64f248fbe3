"""The ``deflow-pipeline`` command: a thin click layer over the stage functions."""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import logging
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import yaml

from deflow_pipeline import __version__
from deflow_pipeline.config import expand_sweep, merge_settings, nearest_key
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import ConfigError, InputError, NotMadeYet, PipelineError
from deflow_pipeline.kernel import EXIT_INTERRUPTED, RunOptions, describe, run_stage
from deflow_pipeline.progress import DEFAULT_INTERVAL_S, progress_mode
from deflow_pipeline.settings.training import Subset
from deflow_pipeline.slurm import SlurmConfig
from deflow_pipeline.specs import RUN_CONFIG_FILE, TrainConfig
from deflow_pipeline.stages import STAGE_NAMES, STAGES, artifact_spec, get_stage, preflight, run_with_inputs
from deflow_pipeline.store import ArtifactStatus, Store, verify_artifact
from deflow_pipeline.workspace import Workspace

#: The stages a cluster runs: those the pipeline file's slurm section has resources for.
CLUSTER_STAGES = [name for name in STAGE_NAMES if name in SlurmConfig.model_fields]


def _human_bytes(size: int) -> str:
    if size < 1024:
        return f"{size} B"
    value = size / 1024
    for unit in ("KiB", "MiB"):
        if value < 1024:
            return f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} GiB"


def _user_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Print a PipelineError as one clean message (no traceback) and exit 2."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except PipelineError as error:
            click.echo(f"error: {error}", err=True)
            sys.exit(2)
        except OSError as error:
            if error.errno != errno.ENAMETOOLONG:
                raise
            # A path the user chose (an --out, a config's file) past the file system's limits: theirs to shorten.
            click.echo(f"error: {str(error.filename)[:120]}…: {error.strerror} (a name may have 255 bytes, a path 4,096)", err=True)
            sys.exit(2)

    return wrapper


def _options(*options: Callable[[Any], Any]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Several click options as one decorator, in the order given."""

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


PROGRESS = click.option("--progress/--no-progress", default=None,
                        help="Progress [default: a bar on a terminal, else a line every --progress-every seconds].")
PROGRESS_EVERY = click.option("--progress-every", "progress_every", default=DEFAULT_INTERVAL_S, show_default=True,
                              type=click.FloatRange(min=0), help="Seconds between progress lines in a log file.")


#: The command-line parameters that are run options, by :class:`RunOptions` field: the one place a command's
#: flags become how a stage runs (the commands take them as ``**run_flags``, unread).
_RUN_OPTION_PARAMETERS = {
    "shard": "shard_text", "jobs": "jobs", "force": "force", "progress": "progress", "progress_interval_s": "progress_every",
    "finalize_only": "finalize", "device": "device", "batch_size": "batch_size", "workers": "workers",
    "compile": "compile_model", "collective_timeout_s": "collective_timeout", "stage_data": "stage_data",
}


def _run_options(**fixed: Any) -> RunOptions:
    """The run options of the command being run: its flags (those it has), then ``fixed``."""
    parameters = click.get_current_context().params
    given = {field: parameters[name] for field, name in _RUN_OPTION_PARAMETERS.items() if name in parameters}
    if "shard" in given:
        given["shard"] = Shard.parse(given["shard"])
    given["progress"] = progress_mode(given.get("progress"))  # a bar on a terminal, else a line every --progress-every s
    return RunOptions(**{**given, **fixed})


def _run(name: str, workspace: Workspace, config_path: Path | None, overrides: dict[str, Any],
         settings: tuple[str, ...] = (), dry_run: bool = False, resumed: Path | None = None, **fixed_options: Any) -> None:
    """Run stage ``name`` with the config of ``config_path`` (its section) or of the train artifact ``resumed``,
    ``overrides`` and ``settings`` (``--set``), after the inputs it makes on demand, and print its summary; ``dry_run``:
    print the config and the artifact id. A sweep (``--set lr=1e-4,2e-4``) is a run per value, in turn. Exits 75 when a
    signal stopped it, 1 if an item failed or a finalizer left the artifact incomplete (a sweep's other runs go on)."""
    sweep = expand_sweep(settings)
    failed = False
    for number, one in enumerate(sweep, 1):
        if len(sweep) > 1:
            click.echo(f"== {name} {number}/{len(sweep)}: {' '.join(one)}")
        failed |= _run_one(name, workspace, config_path, overrides, one, dry_run, resumed, fixed_options)
    if failed:
        sys.exit(1)


def _run_one(name: str, workspace: Workspace, config_path: Path | None, overrides: dict[str, Any], settings: tuple[str, ...],
             dry_run: bool, resumed: Path | None, fixed_options: dict[str, Any]) -> bool:
    """One run of :func:`_run`; True if it failed."""
    config_type = STAGES[name].config_type
    config = config_type.load(config_path, overrides, settings) if resumed is None else _resumed_config(resumed, overrides, settings, workspace)
    preflight(name, config)  # a setting whose package is not installed fails here, before anything is written
    if dry_run:
        shown = yaml.safe_dump({config_type.section or name: config.to_dict()}, sort_keys=True).rstrip()
        try:
            spec = artifact_spec(name, config, workspace)
        except NotMadeYet as missing:  # the config is what a user checks before the hours of preprocessing
            click.echo(f"{shown}\n# {name} artifact: its id is known once its inputs are made ({missing}); dry run, nothing done")
            return False
        click.echo(f"{shown}\n# {name} artifact {spec.artifact_id}: {workspace.store.root / spec.stage / spec.artifact_id}"
                   f" ({'exists' if workspace.store.manifest(spec.stage, spec.artifact_id) else 'not made yet'}); dry run, nothing done")
        return False
    from deflow_pipeline.devices import process_rank  # imports torch: only for the commands that run a stage

    options = _run_options(**fixed_options)
    run = run_with_inputs(name, config, workspace, options)
    if process_rank() != 0:  # one summary per job, from rank 0
        return False
    click.echo(describe(run))
    if run.interrupted:
        sys.exit(EXIT_INTERRUPTED)
    return bool(run.failed or (options.finalize_only and run.status != ArtifactStatus.COMPLETE))


def _resumed_config(artifact: Path, overrides: dict[str, Any], settings: tuple[str, ...], workspace: Workspace) -> TrainConfig:
    """The config train artifact ``artifact`` recorded, with the settings that leave its id (``tracking.*``); a change
    that would make another artifact is refused (a resumed run keeps its config)."""
    recorded = artifact / RUN_CONFIG_FILE
    try:
        values = json.loads(recorded.read_text())["train"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputError(recorded, f"cannot read the config the run recorded ({error}): resume it with the --config it was started with") from None
    given = {key: value for key, value in overrides.items() if value is not None}
    config = TrainConfig.build(merge_settings({**values, **given}, settings), f"{recorded} with command-line options")
    made = artifact_spec("train", config, workspace).artifact_id
    if made != artifact.name:
        changed = " ".join([*(f"--{key.replace('_', '-')} {value}" for key, value in given.items()), *(f"--set {s}" for s in settings)])
        raise ConfigError(f"--resume {artifact.name}: with {changed} the config makes train artifact {made}, another run; a resumed "
                          f"run keeps its config. To go on from its weights with other settings, fine-tune: --init-from {artifact.name}:last")
    return config


def _config_options(*examples: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """--set and --dry-run, for every stage that reads a config; ``examples``: keys of that stage's config (a
    test holds every example of every --help to its config)."""
    shown = " ".join(f"--set {example}" for example in examples)
    return _options(
        click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
                     help=f"Override one config key (repeatable; dotted for nested keys, the value read as YAML), e.g. {shown}."),
        click.option("--dry-run", is_flag=True, help="Print the resolved config and the artifact id it makes; run nothing."))


#: Run options other tools take as settings: the flag that does it here (suggested only where the command has it).
_FLAG_HABITS = {"num_workers": ("--workers", "--jobs"), "workers": ("--workers", "--jobs"), "jobs": ("--jobs",),
                "accelerator": ("--device",), "device": ("--device",), "batch_size": ("--batch-size",)}
#: What sets the number of GPUs here (no setting does: the launcher's processes are the ranks).
_GPUS = ("one process per GPU: torchrun --nproc_per_node N -m deflow_pipeline ... (or, on SLURM, slurm.train.gpus_per_node "
         "in the pipeline file); the effective batch stays effective_batch_size")


def _config_keys(model: type[Any], prefix: str = "") -> list[str]:
    """Every dotted key of a config type (through its nested sections)."""
    keys = []
    for name, field in model.model_fields.items():
        nested = field.annotation
        if isinstance(nested, type) and hasattr(nested, "model_fields"):
            keys += _config_keys(nested, f"{prefix}{name}.")
        keys.append(f"{prefix}{name}")
    return keys


class StageCommand(click.Command):
    """A stage's command: a bare ``KEY=VALUE`` argument (``train optimizer.lr=2e-4``, another tool's habit) is
    answered with what does it here (the ``--set`` key meant, or the flag), not with click's bare "unexpected extra
    argument"; every suggestion is one the command accepts (a test feeds them back)."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.allow_extra_args = True
        rest = super().parse_args(ctx, args)
        if ctx.args:
            flags = {name for param in self.params for name in getattr(param, "opts", [])}
            raise click.UsageError(_unexpected(str(self.name), list(ctx.args), flags), ctx)
        return rest


def _unexpected(stage: str, arguments: list[str], flags: set[str]) -> str:
    lines = []
    keys = _config_keys(STAGES[stage].config_type) if stage in STAGES else []
    for argument in arguments:
        key, equals, value = argument.partition("=")
        if not equals:
            lines.append(f"unexpected argument {argument!r}")
            continue
        bare = key.lstrip("+~")
        meant = nearest_key(bare, keys)
        flag = next((flag for flag in _FLAG_HABITS.get(bare, ()) if flag in flags), None)
        if meant is not None:
            note = f" ({meant!r} is the nearest key of {stage}'s config)" if meant != bare else ""
            lines.append(f"unexpected argument {argument!r}: a setting is given as --set KEY=VALUE: --set {meant}={value}{note}")
        elif flag is not None:
            lines.append(f"unexpected argument {argument!r}: here that is the flag {flag} {value}")
        elif bare in ("gpus", "num_gpus", "devices", "nproc_per_node"):
            lines.append(f"unexpected argument {argument!r}: no setting sets the GPUs; {_GPUS}")
        else:
            lines.append(f"unexpected argument {argument!r}: {stage}'s config has no key like {bare!r} (--dry-run prints "
                         f"them all; `deflow-pipeline {stage} --help` lists the flags)")
    return "\n".join(lines)


#: The run options of every stage over logs: shard, force, finalize, progress.
_item_options = _options(
    click.option("--shard", "shard_text", default="0/1", show_default=True, help="Do shard I/N of the logs (0-based I)."),
    click.option("--force", is_flag=True, help="Redo logs that are already done."),
    click.option("--finalize", is_flag=True,
                 help="Process no log: merge what the shards wrote (a cluster array's last job); exit 1 unless complete."),
    PROGRESS, PROGRESS_EVERY)


def _allowing_incomplete(workspace: Workspace, allow: bool) -> Workspace:
    return dataclasses.replace(workspace, allow_incomplete=True) if allow else workspace


ALLOW_INCOMPLETE = click.option(
    "--allow-incomplete", is_flag=True,
    help="Read inputs that are incomplete or failed (refused otherwise); the results say so.")


#: The run options infer and eval add to those over logs: device, batch, and whether incomplete inputs may be read.
_prediction_options = _options(
    ALLOW_INCOMPLETE,
    click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda (for the forward passes)."),
    click.option("--batch-size", default=1, show_default=True, type=click.IntRange(min=1), help="Pairs per forward pass."),
    _item_options)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="deflow-pipeline")
@click.option(
    "--store",
    "store_root",
    type=click.Path(file_okay=False, path_type=Path),
    envvar="DEFLOW_STORE",
    help="Artifact store folder [env DEFLOW_STORE; default ./artifacts].",
)
@click.option(
    "--data-manifest",
    type=click.Path(dir_okay=False, path_type=Path),
    envvar="DEFLOW_DATA_MANIFEST",
    help="Dataset declarations [env DEFLOW_DATA_MANIFEST; default ./data_manifest.yaml].",
)
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.pass_context
def main(ctx: click.Context, store_root: Path | None, data_manifest: Path | None, verbose: int) -> None:
    """DeFlow scene flow on Argoverse 2: preprocess, train, infer, eval.

    Every stage writes a versioned artifact under the store, <store>/<stage>/<id>/, with a manifest.json.
    Re-running a stage with the same inputs and config resumes it; --force redoes it.
    """
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        ctx.obj = Workspace.at(Store(store_root), data_manifest)
    except PipelineError as error:  # a --store the file system cannot hold
        click.echo(f"error: {error}", err=True)
        sys.exit(2)


@main.command(cls=StageCommand)
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'preprocess' section).")
@click.option("--dataset", help="Dataset name from the data manifest (overrides the config).")
@click.option("--split", help="Split to preprocess, e.g. train, val, test (overrides the config).")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel worker processes.")
@_item_options
@_config_options("ground_height_threshold_m=0.25", "nonfinite_points=error")
@click.pass_obj
@_user_errors
def preprocess(workspace: Workspace, config_path: Path | None, dataset: str | None, split: str | None,
               settings: tuple[str, ...], dry_run: bool, **run_flags: Any) -> None:
    """Raw AV2 logs (or the authors' per-log HDF5 files, an osf-h5 dataset) -> the per-sweep store of ground-removed
    sweeps with flow labels, read as frame pairs and N-frame windows.

    Exits 1 if any log failed (the others are kept; re-run to redo only the failed ones).
    """
    _run("preprocess", workspace, config_path, {"dataset": dataset, "split": split}, settings, dry_run)


@main.command(cls=StageCommand)
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'pseudolabel' section).")
@click.option("--data", help="Preprocess artifact id or DATASET/SPLIT, labelled or not (overrides the config).")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel worker processes.")
@_item_options
@ALLOW_INCOMPLETE
@_config_options("dufomap.resolution_m=0.15", "min_sweeps=10")
@click.pass_obj
@_user_errors
def pseudolabel(workspace: Workspace, config_path: Path | None, data: str | None, allow_incomplete: bool,
                settings: tuple[str, ...], dry_run: bool, **run_flags: Any) -> None:
    """SeFlow's self-supervision labels (DUFOMap dynamic/static, HDBSCAN clusters) for preprocessed pairs.

    Reads the store's whole sweeps, never a flow label nor a raw log; writes <store>/pseudolabel/<id>/data/<log_id>.h5,
    which `train` reads for `loss: seflow`. Exits 1 if any log failed (the others are kept).
    """
    _run("pseudolabel", _allowing_incomplete(workspace, allow_incomplete), config_path, {"data": data}, settings, dry_run)


@main.command()
@click.option("--dataset", required=True, help="A synthetic dataset declared in the data manifest, e.g. demo.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel worker processes.")
@_item_options
@click.pass_obj
@_user_errors
def synth(workspace: Workspace, dataset: str, **run_flags: Any) -> None:
    """Generate a synthetic dataset as true AV2 sensor logs (ray-cast lidar, poses, cuboids, map).

    The settings come from the dataset's 'generator' entry in the data manifest; the logs go to
    <store>/synth/<id>/sensor/<split>/<log_id>/, where preprocess finds them.
    """
    _run("synth", workspace, None, {"dataset": dataset})


@main.command(cls=StageCommand)
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'train' section).")
@click.option("--resume", "resume_id", metavar="ID", help="Resume train artifact ID (or its first 4+ digits) with the config it "
              "recorded, instead of --config (settings that change no id, such as --set tracking.wandb=true, may be added).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda (under torchrun: one GPU per process).")
@click.option("--workers", type=click.IntRange(min=0), help="DataLoader worker processes [default: 0 on CPU, 4 on GPU].")
@click.option("--max-steps", type=click.IntRange(min=1), help="Override the config's max_steps (changes the artifact id).")
@click.option("--init-from", help="Fine-tune: start from this checkpoint (a .pt file, a train id ID[:best|:last], a pipeline "
                                  "file) with a fresh optimizer (= --set init_from=...; its SHA-256 enters the id).")
@click.option("--force", is_flag=True, help="Start over instead of resuming.")
@click.option("--compile", "compile_model", is_flag=True, help="torch.compile the model (CUDA).")
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard curves (= --set tracking.tensorboard=true).")
@click.option("--wandb", is_flag=True, help="Also write W&B curves, offline (= --set tracking.wandb=true).")
@click.option("--collective-timeout", type=click.FloatRange(min=1), help="Seconds a DDP collective may wait [default: PyTorch's].")
@click.option("--stage-data", type=click.Path(file_okay=False, path_type=Path),
              help="Copy the preprocess artifacts to this node-local folder first and read them there (e.g. $TMPDIR).")
@PROGRESS
@PROGRESS_EVERY
@ALLOW_INCOMPLETE
@_config_options("learning_rate=2e-4", "model.voxel_size_m=0.1")
@click.pass_obj
@_user_errors
def train(workspace: Workspace, config_path: Path | None, resume_id: str | None, max_steps: int | None, init_from: str | None,
          tensorboard: bool, wandb: bool, allow_incomplete: bool, settings: tuple[str, ...], dry_run: bool, **run_flags: Any) -> None:
    """Train DeFlow, FastFlow3D or DeltaFlow from preprocess artifacts; re-running resumes from the last checkpoint.

    Several devices: torchrun --nproc_per_node N -m deflow_pipeline train --config ..., or srun -n N
    (each SLURM task becomes a rank).
    Exits 75 when stopped by SIGTERM, SIGUSR1 or Ctrl-C after saving a checkpoint: the same command (or --resume ID)
    goes on from it.
    """
    if (config_path is None) == (resume_id is None):
        raise ConfigError("train needs --config FILE (a pipeline file's train section) or --resume ID (a run to go on with), "
                          "one of them")
    resumed = workspace.store.find("train", resume_id) if resume_id is not None else None
    tracking = (("tracking.tensorboard=true",) if tensorboard else ()) + (("tracking.wandb=true",) if wandb else ())
    _run("train", _allowing_incomplete(workspace, allow_incomplete), config_path, {"max_steps": max_steps, "init_from": init_from},
         settings + tracking, dry_run, resumed, announce=True)


@main.command(cls=StageCommand)
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'infer' section).")
@click.option("--data", help="Preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", help="ego-motion, a train artifact id (ID, ID:best, ID:last) or a checkpoint file (overrides the config).")
@click.option("--mask-file", type=click.Path(dir_okay=False), help="The official av2 mask archive, for a test-split submission.")
@click.option("--own-masks", is_flag=True, help="A test split without --mask-file: pack submission.zip against this project's "
              "masks, for a local check (= --set own_masks=true; not what a leaderboard scores).")
@_prediction_options
@_config_options("full_flow=false", "submission=false")
@click.pass_obj
@_user_errors
def infer(workspace: Workspace, config_path: Path | None, data: str | None, checkpoint: str | None, mask_file: str | None,
          own_masks: bool, allow_incomplete: bool, settings: tuple[str, ...], dry_run: bool, **run_flags: Any) -> None:
    """Predicted flow for every pair of a preprocess artifact, and the AV2 challenge submission.zip.

    Writes <store>/infer/<id>/: data/<log>.h5 (residual flow of the kept points, full flow of every raw
    point of t0), submission/ and submission.zip (checked by av2's own validator).
    """
    _run("infer", _allowing_incomplete(workspace, allow_incomplete), config_path,
         {"data": data, "checkpoint": checkpoint, "mask_file": mask_file, "own_masks": own_masks or None}, settings, dry_run)


@main.command("eval", cls=StageCommand)
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'eval' section).")
@click.option("--data", help="Labelled preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", "checkpoints", multiple=True,
              help="A run to evaluate (repeatable): train artifact id, ID:last, or checkpoint file. Replaces the config's runs; "
                   "the ego-motion baseline is always added.")
@click.option("--subset", type=click.Choice([subset.value for subset in Subset]), help="official: av2's every-5th-pair subset (overrides the config).")
@click.option("--submission", "submissions", multiple=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A submission archive in av2's format (repeatable): anyone's predictions, evaluated beside the runs. "
                   "Replaces the config's submissions.")
@click.option("--annotations", type=click.Path(file_okay=False, path_type=Path),
              help="A folder of av2's annotation files (make_annotation_files): the ground truth and frames of the 2023 metrics.")
@_prediction_options
@_config_options("bev_pairs=4", "subset=all")
@click.pass_obj
@_user_errors
def eval_command(workspace: Workspace, config_path: Path | None, data: str | None, checkpoints: tuple[str, ...], subset: str | None,
                 submissions: tuple[Path, ...], annotations: Path | None, allow_incomplete: bool, settings: tuple[str, ...],
                 dry_run: bool, **run_flags: Any) -> None:
    """Official AV2 metrics of runs and submissions beside the ego-motion baseline, and a report with figures.

    Predicts what is not predicted yet (infer artifacts are reused), then writes <store>/eval/<id>/:
    metrics.json, metrics.csv, report.md and figures/. Presentation settings (--set bev_pairs=4, ...)
    redraw the report of an evaluation already made, without evaluating again.
    """
    _run("eval", _allowing_incomplete(workspace, allow_incomplete), config_path,
         {"data": data, "subset": subset, "runs": list(checkpoints) or None,
          "submissions": [str(path) for path in submissions] or None,
          "annotations": str(annotations) if annotations else None}, settings, dry_run)


#: --set of the pipeline commands: a section's key, applied to that section (references to the file follow it).
PIPELINE_SETTINGS = click.option(
    "--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
    help="Override one key of one section (repeatable), e.g. --set train.learning_rate=2e-4; a,b sweeps: a chain per value.")


def _pipeline_files(config_path: Path, settings: tuple[str, ...], workspace: Workspace, dry_run: bool) -> list[Path]:
    """The pipeline files to run: ``config_path``, or one per run of the sweep ``settings`` ask for, each with them
    applied (written beside the store's pipeline records; a dry run's to a temporary folder), each said."""
    if not settings:
        return [config_path]
    from deflow_pipeline.pipeline import with_settings

    folder = Path(tempfile.mkdtemp(prefix="deflow-pipeline-dry-run-")) if dry_run else workspace.store.root / "pipelines" / "with-settings"
    files = []
    for one in expand_sweep(settings):
        files.append(with_settings(config_path, one, folder))
        click.echo(f"# {config_path} with {' '.join(one)}: {files[-1]}")
    return files


@main.command()
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline YAML file: every stage section it has, in order.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Worker processes (synth, preprocess).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda (train, infer, eval).")
@click.option("--dry-run", is_flag=True, help="Print each step, its artifact id where its inputs exist, and whether it is done; run nothing.")
@PIPELINE_SETTINGS
@PROGRESS
@PROGRESS_EVERY
@click.pass_obj
@_user_errors
def pipeline(workspace: Workspace, config_path: Path, device: str, dry_run: bool, settings: tuple[str, ...], **run_flags: Any) -> None:
    """Run every stage of a pipeline file here, in order: synth and preprocess of every split it reads, train,
    infer, eval (what is complete is skipped). `submit pipeline` runs the same chain on SLURM. --set names the section
    (train.learning_rate=2e-4); the file's infer and eval sections then read the training it made."""
    from deflow_pipeline.devices import check_device
    from deflow_pipeline.pipeline import pipeline_steps, planned_steps

    files = _pipeline_files(config_path, settings, workspace, dry_run)
    chains = [pipeline_steps(path, workspace) for path in files]
    for step in [step for steps in chains for step in steps]:  # every step's packages before the first runs
        preflight(step.stage, step.config, step.key)
    if not dry_run:
        check_device(device)  # a missing GPU is said now, not after the data steps
    for path, steps in zip(files, chains):
        if len(files) > 1:
            click.echo(f"# {path}")
        if dry_run:
            click.echo("\n".join(planned_steps(steps, workspace)))
            continue
        options = _run_options(announce=True)
        for step in steps:  # in order: a step's inputs are earlier steps
            click.echo(f"== {step.key}")
            run = run_stage(get_stage(step.stage), step.config, workspace, options)
            click.echo(describe(run))
            if run.interrupted:
                sys.exit(EXIT_INTERRUPTED)
            if run.failed:
                raise PipelineError(f"{step.key} failed for {len(run.failed)} item(s): the later steps were not run; fix it and run again")
    if dry_run:
        click.echo("# dry run, nothing done")


@main.command()
@click.argument("stage", type=click.Choice([*CLUSTER_STAGES, "pipeline"]))
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline YAML file: the stage's section, and the 'slurm' section for resources (unless --slurm-config); "
                   "without it the stage's config is the options and --set alone, as for the stage's own command.")
@click.option("--dataset", help="preprocess: dataset (overrides the config).")
@click.option("--split", help="preprocess: split (overrides the config).")
@click.option("--data", help="infer, eval: preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", "checkpoints", multiple=True, help="infer: the predictor; eval: runs (repeatable).")
@click.option("--slurm-config", type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline file whose 'slurm' section gives the resources [default: --config].")
@click.option("--shards", type=click.IntRange(min=1), help="Array tasks over the logs (overrides slurm.<stage>.shards; "
              "an artifact keeps the count it was first submitted with).")
@click.option("--device", default="auto", show_default=True, help="train: auto, cpu or cuda.")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="Override one key of the stage's config, as the stage commands do (e.g. --set tracking.wandb=true); "
                   "pipeline: SECTION.KEY=VALUE. a,b sweeps: a submission per value.")
@click.option("--dry-run", is_flag=True, help="Write the sbatch scripts, submit nothing.")
@click.pass_obj
@_user_errors
def submit(
    workspace: Workspace, stage: str, config_path: Path, dataset: str | None, split: str | None, data: str | None,
    checkpoints: tuple[str, ...], slurm_config: Path | None, shards: int | None, device: str, settings: tuple[str, ...],
    dry_run: bool,
) -> None:
    """Run a stage on SLURM: an array over log shards and a finalizer (synth, preprocess, infer, eval), or one
    training job that requeues itself when preempted. `pipeline`: every stage the file names, as jobs chained
    by afterok (synth, preprocess of every split it reads, train, infer, eval).

    Judged by the artifact's manifest: submitting the same batch again submits only the shards with logs
    missing or failed, and a pipeline resumes from the step that failed. `deflow-pipeline status` shows the
    result per shard and the chain.
    """
    from deflow_pipeline.slurm import submit as submit_stage
    from deflow_pipeline.slurm import submit_pipeline

    if slurm_config is None and config_path is None:
        raise ConfigError("submit needs --slurm-config FILE or --config FILE: a pipeline file's 'slurm' section says what the "
                          "jobs ask for (pipelines/cluster.yaml shows every key)")
    if stage == "pipeline":
        if config_path is None:
            raise ConfigError("submit pipeline needs --config: the pipeline file whose stages it queues")
        if dataset or split or data or checkpoints or shards:
            raise ConfigError("submit pipeline takes its stages' settings from --config and --set SECTION.KEY=VALUE only (no "
                              "--dataset/--split/--data/--checkpoint/--shards)")
        if slurm_config is not None and any(setting.startswith("slurm.") for setting in settings):
            raise ConfigError("submit pipeline: --set slurm.* sets the --config file's slurm section, and --slurm-config "
                              f"{slurm_config} gives the resources: set them there, or leave --slurm-config out")
        for path in _pipeline_files(config_path, settings, workspace, dry_run):
            click.echo(submit_pipeline(path, SlurmConfig.from_file(slurm_config or path), workspace, device, dry_run).describe())
        return
    slurm = SlurmConfig.from_file(slurm_config or config_path)
    if shards is not None:
        slurm = slurm.model_copy(update={stage: getattr(slurm, stage).model_copy(update={"shards": shards})})
    config_type = STAGES[stage].config_type
    given = {"dataset": dataset, "split": split, "data": data, "checkpoint": checkpoints[-1] if checkpoints else None,
             "runs": list(checkpoints) or None}
    for one in expand_sweep(settings):
        config = config_type.load(config_path, {key: value for key, value in given.items() if key in config_type.model_fields}, one)
        click.echo(submit_stage(stage, config, slurm, workspace, device, dry_run).describe())


@main.command()
@click.argument("artifact_ids", nargs=-1)
@click.option("--stage", type=click.Choice(STAGE_NAMES), help="Only artifacts of this stage.")
@click.option("--no-slurm", is_flag=True, help="Do not ask SLURM for the state of submitted jobs.")
@click.pass_obj
@_user_errors
def status(workspace: Workspace, artifact_ids: tuple[str, ...], stage: str | None, no_slurm: bool) -> None:
    """Per artifact: which shards and logs are done, failed (with their error) or missing, and the jobs."""
    from deflow_pipeline.status import status_report

    store = workspace.store
    rows = store.select(artifact_ids, stage)
    for summary in rows:
        if summary.status == "unreadable":
            click.echo(f"{summary.stage} {summary.id}: unreadable manifest {summary.path}")
            continue
        click.echo(status_report(summary.path, query_slurm=not no_slurm))
    if not artifact_ids and stage is None:
        from deflow_pipeline.slurm import pipeline_status

        for line in pipeline_status(store.root, query_slurm=not no_slurm):
            click.echo(line)


@main.command()
@click.argument("artifact_ids", nargs=-1)
@click.option("--stage", type=click.Choice(STAGE_NAMES), help="Only artifacts of this stage.")
@click.pass_obj
@_user_errors
def verify(workspace: Workspace, artifact_ids: tuple[str, ...], stage: str | None) -> None:
    """Hash every file of the artifacts again and compare with the records (silent damage, edits in place).

    A done item with a damaged file is recorded failed, so the next run of its stage redoes it; a damaged
    stage file (index, report, submission) is written again by the stage's next run. Exits 1 if anything
    was damaged. Without ids: every artifact in the store.
    """
    from deflow_pipeline.contracts.logfile import hdf5_storage_problem

    store = workspace.store
    rows = store.select(artifact_ids, stage)
    damaged, hashed, started = 0, 0, time.perf_counter()
    for summary in rows:
        if summary.status == "unreadable":
            click.echo(f"{summary.stage} {summary.id}: DAMAGED manifest {summary.path / 'manifest.json'} "
                       f"(the stage's next run rebuilds it from the item records)")
            damaged += 1
            continue
        if summary.path.name != summary.id:  # a folder copied by hand (ID.bak): not an artifact of the store
            click.echo(f"{summary.stage} {summary.path.name}: NOT AN ARTIFACT: its manifest is artifact {summary.id}'s "
                       "(a copy of its folder?); move it out of the store")
            damaged += 1
            continue
        artifact = store.existing(summary.path)
        with artifact.lock():
            report = verify_artifact(artifact, content_problem=lambda path: hdf5_storage_problem(path) if path.suffix == ".h5" else None)
        hashed += report.bytes_hashed
        damaged += len(report.problems)
        click.echo(f"{summary.stage} {summary.id}: " + ("ok" if not report.problems else f"{len(report.problems)} damaged file(s)"))
        for problem in report.problems:
            click.echo(f"    {problem}")
    seconds = time.perf_counter() - started
    click.echo(f"{len(rows)} artifact(s), {hashed / 2**20:.1f} MiB hashed in {seconds:.1f} s"
               + (f" ({hashed / 2**20 / seconds:.0f} MiB/s)" if seconds > 0 else ""))
    if damaged:
        click.echo("damaged items are recorded failed: run their stages again to redo them")
        sys.exit(1)


@main.command()
@click.argument("train_ids", nargs=-1, required=True)
@click.option("--out", "figure", type=click.Path(dir_okay=False, path_type=Path), default=Path("curves.png"), show_default=True,
              help="The figure: loss, validation and (when it changes) learning rate against the step.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=Path), help="Also write every logged row as CSV here.")
@click.pass_obj
@_user_errors
def curves(workspace: Workspace, train_ids: tuple[str, ...], figure: Path, csv_path: Path | None) -> None:
    """Training runs side by side, from their metrics.jsonl: steps and best validation of each, and one figure
    (a fine-tune drawn on from its parent's step). TRAIN_IDS: train artifact ids, or their unique starts."""
    from deflow_pipeline.evaluation.curves import run_curves, write_curves

    runs = run_curves(list(train_ids), workspace.store)
    for run in runs:
        click.echo(run.summary())
    for path in write_curves(runs, figure, csv_path):
        click.echo(f"# written: {path}")


@main.command()
@click.argument("eval_ids", nargs=-1, required=True)
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=Path), help="Also write the table as CSV here.")
@click.pass_obj
@_user_errors
def compare(workspace: Workspace, eval_ids: tuple[str, ...], csv_path: Path | None) -> None:
    """Runs of several eval artifacts side by side (an ablation evaluated piece by piece): one Markdown table,
    a row per run and evaluation, from each metrics.json; nothing is evaluated again."""
    from deflow_pipeline.evaluation.compare import compare_evaluations, comparison_markdown, write_comparison

    frame = compare_evaluations(eval_ids, workspace.store)
    written = write_comparison(frame, csv_path) if csv_path is not None else None  # a bad path said before the table
    click.echo(comparison_markdown(frame))
    if written is not None:
        click.echo(f"# written: {written}")


@main.command()
@click.argument("eval_id")
@click.option("--pair", type=click.IntRange(min=0), help="The pair to show (its place in the data's index, from 0).")
@click.option("--max-pairs", default=10, show_default=True, type=click.IntRange(1, 1000),
              help="Without --pair: this many pairs spread over the split (about 6 MB each).")
@click.option("--open", "open_viewer", is_flag=True, help="Start the rerun viewer on it (needs a display).")
@click.pass_obj
@_user_errors
def view(workspace: Workspace, eval_id: str, pair: int | None, max_pairs: int, open_viewer: bool) -> None:
    """An evaluation's pairs in the rerun 3-D viewer: points, the labels and every run's flow (the 'viewer'
    extra). Writes <eval artifact>/view/*.rrd and prints how to open it."""
    from deflow_pipeline.evaluation.view import write_view
    from deflow_pipeline.settings.extras import Needs, require

    workspace.store.find("eval", eval_id)  # a wrong id is the answer before a missing package: it would be wrong anyway
    require("view", [Needs("the viewer", "viewer", "rerun")])
    path, count = write_view(workspace.store, eval_id, pair, max_pairs)
    click.echo(f"{count} pair(s): {path}\nopen it with: rerun {shlex.quote(str(path))}")
    if open_viewer:
        # The recording was written by rerun's SDK, which sends nothing; the viewer would send usage analytics
        # unless its user turned them off. Rerun leaves them off where CI is set: set for this viewer alone.
        subprocess.Popen(["rerun", str(path)], env={**os.environ, "CI": "1"})


def _outside_store(workspace: Workspace, path: Path, option: str) -> None:
    """A file a command writes by hand must not land inside the store, where only a stage writes (and verify would
    call a replaced checkpoint damaged)."""
    store = workspace.store.root.resolve()
    if path.resolve() == store or store in path.resolve().parents:
        raise ConfigError(f"{option} {path} is inside the store {store}, whose files only the stages write: choose a path outside it")


@main.command("import-checkpoint")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--output", "-o", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Where to write our checkpoint.")
@click.option("--points-frame", required=True, type=click.Choice(["ego", "up_lidar"]),
              help="Frame the weights were trained in: the authors' AV2 data is in the upper lidar's frame since mid-2024, the ego frame before.")
@click.pass_obj
@_user_errors
def import_checkpoint(workspace: Workspace, path: Path, output: Path, points_frame: str) -> None:
    """Convert the authors' DeFlow, FastFlow3D or DeltaFlow Lightning checkpoint (.ckpt) into this project's format."""
    from deflow_pipeline.model.checkpoints import import_authors_checkpoint, save_checkpoint

    if output.resolve() == path.resolve():
        raise ConfigError(f"--output {output} is the checkpoint being imported: write the conversion elsewhere")
    _outside_store(workspace, output, "--output")

    payload = import_authors_checkpoint(path, points_frame)  # type: ignore[arg-type]
    save_checkpoint(output, payload)
    config = payload["model_config"]
    from deflow_pipeline.model.config import parse_model_config

    model = parse_model_config(config)
    frames = f"{model.num_frames} frames, " if model.num_frames > 2 else ""
    click.echo(f"imported {path} -> {output}: {model.label}, {frames}decoder {config['decoder']}, voxel "
               f"{config['voxel_size_m']} m, range {config['point_cloud_range_m']}, points frame {points_frame}")


@main.command("export-osf")
@click.option("--data", required=True, help="The preprocessed split to export: DATASET/SPLIT or a preprocess artifact id.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path), help="Writes OUT/<split>/<log_id>.h5 and the index files.")
@click.option("--points-frame", type=click.Choice(["up_lidar", "ego"]), default="up_lidar", show_default=True,
              help="up_lidar: the upper lidar's frame with ego poses, as the authors' released data and weights since "
                   "mid-2024 (their pose quirk); ego: the ego frame, as their older releases and this project.")
@click.option("--mask-file", type=click.Path(dir_okay=False, path_type=Path),
              help="The official av2 mask archive, for eval_mask (default: av2's rule, on every split but train).")
@click.pass_obj
@_user_errors
def export_osf_command(workspace: Workspace, data: str, out: Path, points_frame: str, mask_file: Path | None) -> None:
    """Write a preprocessed split in the authors' (OpenSceneFlow) per-log HDF5 layout from the store alone: its whole
    sweeps, av2's flow labels, their index files (docs/hdf5-schema.md)."""
    from deflow_pipeline.osf import export_osf
    from deflow_pipeline.references import resolve_data

    _outside_store(workspace, out, "--out")

    result = export_osf(resolve_data(data, workspace), out, points_frame, mask_file)  # type: ignore[arg-type]
    click.echo(f"export-osf {result.split_dir}: {len(result.logs)} log(s), {result.sweeps} sweep(s), points frame {points_frame}")
    for log_id, problem in result.failed.items():
        click.echo(f"  failed {log_id}: {problem}", err=True)
    if result.failed:
        raise SystemExit(1)


@main.command()
@click.option("--stage", type=click.Choice(STAGE_NAMES), help="Only artifacts of this stage.")
@click.pass_obj
@_user_errors
def artifacts(workspace: Workspace, stage: str | None) -> None:
    """List the artifacts in the store."""
    store = workspace.store
    rows = [summary for summary in store.list() if stage is None or summary.stage == stage]
    if not rows:
        click.echo(f"no artifacts in {store.root}")
        return
    from deflow_pipeline.status import evaluation_details, training_progress

    header = ("STAGE", "ID", "NAME", "STATUS", "SIZE", "CREATED", "INPUT", "DETAILS")
    table = [header]
    for s in rows:
        # A training's own word: "resumable at step N" beats the manifest's "failed" of an earlier start.
        progress = training_progress(s.path) if s.stage == "train" else None
        status = (progress.state or s.status) if progress is not None else s.status
        size = s.size_bytes + (progress.last_bytes if progress is not None and not progress.done else 0)  # last.pt, unrecorded
        details = progress.summary() if progress is not None else evaluation_details(s.path) if s.stage == "eval" else "-"
        if details.startswith("INCOMPLETE"):
            status += " (incomplete inputs)"
        table.append((s.stage, s.id if s.path.name == s.id else f"{s.path.name} (a copy of {s.id}: not an artifact)", s.name or "-",
                      status, _human_bytes(size), s.created, s.description, details))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        click.echo("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
