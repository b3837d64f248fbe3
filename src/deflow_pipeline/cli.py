"""The ``deflow-pipeline`` command: a thin click layer over the stage functions."""

from __future__ import annotations

import functools
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from deflow_pipeline import __version__
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.store import Store


def _human_bytes(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{size} B"


def _user_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Print a PipelineError as one clean message (no traceback) and exit 2."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except PipelineError as error:
            click.echo(f"error: {error}", err=True)
            sys.exit(2)

    return wrapper


def _show_progress(choice: bool | None) -> bool:
    """--progress/--no-progress, else a bar only when stderr is a terminal."""
    return sys.stderr.isatty() if choice is None else choice


def _finish(summary: str, failed: dict[str, str], incomplete: bool = False) -> None:
    """Print a stage's summary; exit 1 if any item failed (the others' results are kept) or, for a
    finalizer, if the artifact is not complete."""
    click.echo(summary)
    if failed or incomplete:
        sys.exit(1)


def _prediction_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The run options infer and eval share: device, batch, shard, force, finalize, progress."""
    options = [
        click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda (for the forward passes)."),
        click.option("--batch-size", default=1, show_default=True, type=click.IntRange(min=1), help="Pairs per forward pass."),
        click.option("--shard", "shard_text", default="0/1", show_default=True, help="Do shard I/N of the logs (0-based I)."),
        click.option("--force", is_flag=True, help="Redo logs that are already done."),
        click.option("--finalize", is_flag=True,
                     help="Process no log: merge what the shards wrote (a cluster array's last job); exit 1 unless complete."),
        click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal]."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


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
    ctx.obj = {"store": Store(store_root), "data_manifest": data_manifest}


@main.command()
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'preprocess' section).")
@click.option("--dataset", help="Dataset name from the data manifest (overrides the config).")
@click.option("--split", help="Split to preprocess, e.g. train, val, test (overrides the config).")
@click.option("--shard", "shard_text", default="0/1", show_default=True, help="Process shard I/N of the split's logs (0-based I).")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel worker processes.")
@click.option("--force", is_flag=True, help="Redo logs that are already done.")
@click.option("--finalize", is_flag=True, help="Process no log: merge what the shards wrote (a cluster array's last job); exit 1 unless complete.")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal].")
@click.pass_obj
@_user_errors
def preprocess(
    obj: dict[str, Any],
    config_path: Path | None,
    dataset: str | None,
    split: str | None,
    shard_text: str,
    jobs: int,
    force: bool,
    finalize: bool,
    progress: bool | None,
) -> None:
    """Raw AV2 logs -> ground-removed, ego-compensated HDF5 frame pairs with flow labels.

    Exits 1 if any log failed (the others are kept; re-run to redo only the failed ones).
    """
    from deflow_pipeline.stages.preprocess import PreprocessConfig, describe
    from deflow_pipeline.stages.preprocess import preprocess as run_preprocess

    config = PreprocessConfig.load(config_path, {"dataset": dataset, "split": split})
    result = run_preprocess(
        config,
        store=obj["store"],
        data_manifest=obj["data_manifest"],
        shard=Shard.parse(shard_text),
        jobs=jobs,
        force=force,
        progress=_show_progress(progress),
        finalize_only=finalize,
    )
    _finish(describe(result), result.failed, finalize and result.status != "complete")


@main.command()
@click.option("--dataset", required=True, help="A synthetic dataset declared in the data manifest, e.g. demo.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1), help="Parallel worker processes.")
@click.option("--force", is_flag=True, help="Regenerate logs that are already done.")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal].")
@click.pass_obj
@_user_errors
def synth(obj: dict[str, Any], dataset: str, jobs: int, force: bool, progress: bool | None) -> None:
    """Generate a synthetic dataset as true AV2 sensor logs (ray-cast lidar, poses, cuboids, map).

    The settings come from the dataset's 'generator' entry in the data manifest; the logs go to
    <store>/synth/<id>/sensor/<split>/<log_id>/, where preprocess finds them.
    """
    from deflow_pipeline.stages.synth import describe
    from deflow_pipeline.stages.synth import synth as run_synth

    result = run_synth(
        dataset,
        store=obj["store"],
        data_manifest=obj["data_manifest"],
        jobs=jobs,
        force=force,
        progress=_show_progress(progress),
    )
    _finish(describe(result), result.failed)


@main.command()
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'train' section).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda (under torchrun: one GPU per process).")
@click.option("--workers", type=click.IntRange(min=0), help="DataLoader worker processes [default: 0 on CPU, 4 on GPU].")
@click.option("--max-steps", type=click.IntRange(min=1), help="Override the config's max_steps (changes the artifact id).")
@click.option("--force", is_flag=True, help="Start over instead of resuming.")
@click.option("--compile", "compile_model", is_flag=True, help="torch.compile the model (CUDA).")
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard logs (needs the tensorboard package).")
@click.option("--stage-data", type=click.Path(file_okay=False, path_type=Path),
              help="Copy the preprocess artifacts to this node-local folder first and read them there (e.g. $TMPDIR).")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal].")
@click.pass_obj
@_user_errors
def train(
    obj: dict[str, Any], config_path: Path, device: str, workers: int | None, max_steps: int | None, force: bool,
    compile_model: bool, tensorboard: bool, stage_data: Path | None, progress: bool | None,
) -> None:
    """Train DeFlow or FastFlow3D from preprocess artifacts; re-running resumes from the last checkpoint.

    Several devices: torchrun --nproc_per_node N -m deflow_pipeline train --config ..., or srun -n N
    (each SLURM task becomes a rank).
    Exits 75 when stopped by SIGTERM/SIGUSR1 after saving a checkpoint.
    """
    from deflow_pipeline.stages.train import EXIT_INTERRUPTED, RunOptions, TrainConfig
    from deflow_pipeline.stages.train import train as run_train

    config = TrainConfig.load(config_path, {"max_steps": max_steps})
    options = RunOptions(
        device=device, num_workers=workers, force=force, compile=compile_model, tensorboard=tensorboard, announce=True,
        progress=_show_progress(progress), stage_data=stage_data,
    )
    result = run_train(config, store=obj["store"], data_manifest=obj["data_manifest"], options=options)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    best = f", best {config.best_metric} {result.best_metric:.4f}" if result.best_metric is not None else ""
    click.echo(f"train artifact {result.artifact_id}: {result.status} at step {result.step}/{result.total_steps}{best}")
    click.echo(f"  path: {result.artifact_path} (checkpoints/last.pt, checkpoints/best.pt, metrics.jsonl)")
    if result.status == "interrupted":
        sys.exit(EXIT_INTERRUPTED)


@main.command()
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'infer' section).")
@click.option("--data", help="Preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", help="ego-motion, a train artifact id (ID, ID:best, ID:last) or a checkpoint file (overrides the config).")
@click.option("--mask-file", type=click.Path(dir_okay=False), help="The official av2 mask archive, for a test-split submission.")
@_prediction_options
@click.pass_obj
@_user_errors
def infer(
    obj: dict[str, Any], config_path: Path | None, data: str | None, checkpoint: str | None, mask_file: str | None,
    device: str, batch_size: int, shard_text: str, force: bool, finalize: bool, progress: bool | None,
) -> None:
    """Predicted flow for every pair of a preprocess artifact, and the AV2 challenge submission.zip.

    Writes <store>/infer/<id>/: data/<log>.h5 (residual flow of the kept points, full flow of every raw
    point of t0), submission/ and submission.zip (checked by av2's own validator).
    """
    from deflow_pipeline.stages.infer import InferConfig, InferOptions, describe
    from deflow_pipeline.stages.infer import infer as run_infer

    config = InferConfig.load(config_path, {"data": data, "checkpoint": checkpoint, "mask_file": mask_file})
    options = InferOptions(device=device, batch_size=batch_size, shard=Shard.parse(shard_text), force=force,
                           progress=_show_progress(progress), finalize_only=finalize)
    result = run_infer(config, store=obj["store"], data_manifest=obj["data_manifest"], options=options)
    _finish(describe(result), result.failed, finalize and result.status != "complete")


@main.command("eval")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), help="Pipeline YAML file (its 'eval' section).")
@click.option("--data", help="Labelled preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", "checkpoints", multiple=True,
              help="A run to evaluate (repeatable): train artifact id, ID:last, or checkpoint file. Replaces the config's runs; "
                   "the ego-motion baseline is always added.")
@click.option("--subset", type=click.Choice(["official", "all"]), help="official: av2's every-5th-pair subset (overrides the config).")
@_prediction_options
@click.pass_obj
@_user_errors
def eval_command(
    obj: dict[str, Any], config_path: Path | None, data: str | None, checkpoints: tuple[str, ...], subset: str | None,
    device: str, batch_size: int, shard_text: str, force: bool, finalize: bool, progress: bool | None,
) -> None:
    """Official AV2 metrics of runs beside the ego-motion baseline, and a report with figures.

    Predicts what is not predicted yet (infer artifacts are reused), then writes <store>/eval/<id>/:
    metrics.json, metrics.csv, report.md and figures/.
    """
    from deflow_pipeline.stages.eval import EvalConfig, EvalOptions, describe, evaluate

    overrides: dict[str, Any] = {"data": data, "subset": subset, "runs": list(checkpoints) or None}
    config = EvalConfig.load(config_path, overrides)
    options = EvalOptions(device=device, batch_size=batch_size, shard=Shard.parse(shard_text), force=force,
                          progress=_show_progress(progress), finalize_only=finalize)
    result = evaluate(config, store=obj["store"], data_manifest=obj["data_manifest"], options=options)
    _finish(describe(result), result.failed, finalize and result.status != "complete")


@main.command()
@click.argument("stage", type=click.Choice(["preprocess", "train", "infer", "eval"]))
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline YAML file: the stage's section, and the 'slurm' section for resources.")
@click.option("--dataset", help="preprocess: dataset (overrides the config).")
@click.option("--split", help="preprocess: split (overrides the config).")
@click.option("--data", help="infer, eval: preprocess artifact id or DATASET/SPLIT (overrides the config).")
@click.option("--checkpoint", "checkpoints", multiple=True, help="infer: the predictor; eval: runs (repeatable).")
@click.option("--slurm-config", type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline file whose 'slurm' section gives the resources [default: --config].")
@click.option("--shards", type=click.IntRange(min=1), help="Array tasks over the logs (overrides slurm.<stage>.shards; "
              "an artifact keeps the count it was first submitted with).")
@click.option("--device", default="auto", show_default=True, help="train: auto, cpu or cuda.")
@click.option("--dry-run", is_flag=True, help="Write the sbatch scripts, submit nothing.")
@click.pass_obj
@_user_errors
def submit(
    obj: dict[str, Any], stage: str, config_path: Path, dataset: str | None, split: str | None, data: str | None,
    checkpoints: tuple[str, ...], slurm_config: Path | None, shards: int | None, device: str, dry_run: bool,
) -> None:
    """Run a stage on SLURM: an array over log shards and a finalizer (preprocess, infer, eval), or one
    training job that requeues itself when preempted.

    Judged by the artifact's manifest: submitting the same batch again submits only the shards with logs
    missing or failed. `deflow-pipeline status` shows the result per shard.
    """
    from deflow_pipeline.slurm import SlurmConfig, submit_array, submit_train

    slurm = SlurmConfig.load(slurm_config or config_path)
    if shards is not None:
        slurm = slurm.model_copy(update={stage: getattr(slurm, stage).model_copy(update={"shards": shards})})
    store, manifest = obj["store"], obj["data_manifest"]
    if stage == "train":
        from deflow_pipeline.stages.train import TrainConfig

        submission = submit_train(TrainConfig.load(config_path), slurm, store, manifest, device, dry_run)
    else:
        config: Any
        if stage == "preprocess":
            from deflow_pipeline.stages.preprocess import PreprocessConfig

            config = PreprocessConfig.load(config_path, {"dataset": dataset, "split": split})
        elif stage == "infer":
            from deflow_pipeline.stages.infer import InferConfig

            config = InferConfig.load(config_path, {"data": data, "checkpoint": checkpoints[-1] if checkpoints else None})
        else:
            from deflow_pipeline.stages.eval import EvalConfig

            config = EvalConfig.load(config_path, {"data": data, "runs": list(checkpoints) or None})
        submission = submit_array(stage, config, slurm, store, manifest, dry_run)  # type: ignore[arg-type]
    click.echo(submission.describe())


@main.command()
@click.argument("artifact_ids", nargs=-1)
@click.option("--stage", help="Only artifacts of this stage.")
@click.option("--no-slurm", is_flag=True, help="Do not ask SLURM for the state of submitted jobs.")
@click.pass_obj
@_user_errors
def status(obj: dict[str, Any], artifact_ids: tuple[str, ...], stage: str | None, no_slurm: bool) -> None:
    """Per artifact: which shards and logs are done, failed (with their error) or missing, and the jobs."""
    from deflow_pipeline.slurm import status_report

    store: Store = obj["store"]
    rows = [s for s in store.list() if (stage is None or s.stage == stage) and (not artifact_ids or s.id in artifact_ids)]
    if artifact_ids and not rows:
        raise PipelineError(f"no artifact {', '.join(artifact_ids)} in store {store.root}")
    for summary in rows:
        if summary.status == "unreadable":
            click.echo(f"{summary.stage} {summary.id}: unreadable manifest {summary.path}")
            continue
        click.echo(status_report(summary.path, query_slurm=not no_slurm))


@main.command("import-checkpoint")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--output", "-o", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Where to write our checkpoint.")
@click.option("--points-frame", required=True, type=click.Choice(["ego", "up_lidar"]),
              help="Frame the weights were trained in: the authors' AV2 data is in the upper lidar's frame since mid-2024, the ego frame before.")
@_user_errors
def import_checkpoint(path: Path, output: Path, points_frame: str) -> None:
    """Convert the authors' DeFlow/FastFlow3D Lightning checkpoint (.ckpt) into this project's format."""
    from deflow_pipeline.model.checkpoints import import_authors_checkpoint, save_checkpoint

    payload = import_authors_checkpoint(path, points_frame)  # type: ignore[arg-type]
    save_checkpoint(output, payload)
    config = payload["model_config"]
    click.echo(f"imported {path} -> {output}: decoder {config['decoder']}, voxel {config['voxel_size_m']} m, "
               f"range {config['point_cloud_range_m']}, points frame {points_frame}")


@main.command()
@click.option("--stage", help="Only artifacts of this stage.")
@click.pass_obj
@_user_errors
def artifacts(obj: dict[str, Any], stage: str | None) -> None:
    """List the artifacts in the store."""
    store: Store = obj["store"]
    rows = [summary for summary in store.list() if stage is None or summary.stage == stage]
    if not rows:
        click.echo(f"no artifacts in {store.root}")
        return
    header = ("STAGE", "ID", "STATUS", "SIZE", "CREATED", "INPUT")
    table = [header] + [
        (s.stage, s.id, s.status, _human_bytes(s.size_bytes), s.created, s.description) for s in rows
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        click.echo("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
