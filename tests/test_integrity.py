"""Nothing silently wrong: verified files, checked inputs and settings, results never lost, clear failures.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback. Grouped by theme: verification, non-finite numbers, incomplete and changed
inputs, results kept, one-line errors, full and read-only stores, concurrency and resources, file formats.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.feather
import pytest
import torch
import yaml
from click.testing import CliRunner
from conftest import REPO, DatasetFactory, h5_content, wait_until

from deflow_pipeline.cli import main
from deflow_pipeline.config import read_yaml_mapping
from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.errors import ConfigError, InputError, PipelineError
from deflow_pipeline.faults import FAULT_VARIABLE
from deflow_pipeline.inference.api import predict
from deflow_pipeline.inference.predictor import resolve_predictor
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.references import resolve_data, train_artifact_id
from deflow_pipeline.specs import EvalConfig, InferConfig, PreprocessConfig, TrainConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import _worker_count, train
from deflow_pipeline.store import ItemStatus, Store, file_sha256
from deflow_pipeline.synth.tiled import materialize
from deflow_pipeline.workspace import Workspace

CONFIG = PreprocessConfig(dataset="synthetic", split="val")
CPU = RunOptions(device="cpu")
MINI = {"seed": 5, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 4, "num_structures": 4,
        "lidar": {"azimuth_steps": 180, "num_beams": 16}}  # fmt: skip
TINY_TRAIN = {"train_data": "mini/train", "val_data": "mini/val", "epochs": 1, "effective_batch_size": 2,
              "batch_size_per_device": 1, "checkpoint_every_steps": 1, "log_every_steps": 1,
              "model": {"voxel_size_m": 3.2, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0],
                        "gru_iterations": 1}}  # fmt: skip


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deflow_pipeline", *map(str, args)], capture_output=True, text=True, cwd=REPO)


def keep_time(path: Path, change: object) -> None:
    """Apply ``change`` to a file and give it back its modification time: damage the cheap check cannot see."""
    stat = path.stat()
    change(path)  # type: ignore[operator]
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))


def rewrite_flow_in_place(path: Path) -> None:
    with h5py.File(path, "r+") as handle:  # same size: HDF5 rewrites the chunk where it is
        group = handle[sorted(handle.keys(), key=int)[0]]
        group["flow"][...] = group["flow"][()] + 1.0


@pytest.fixture
def pairs(make_dataset: DatasetFactory, tmp_path: Path) -> tuple[Workspace, Path]:
    """Two AV2-format logs preprocessed: the workspace and the artifact."""
    workspace = Workspace.at(Store(tmp_path / "store"), make_dataset({"log-a": 3, "log-b": 3}))
    run = preprocess(CONFIG, workspace)
    assert run.status == "complete"
    return workspace, run.artifact_path


@pytest.fixture(scope="module")
def mini(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic dataset, generated and preprocessed, and a pipeline file that trains a tiny model on it."""
    folder = tmp_path_factory.mktemp("mini")
    (folder / "data_manifest.yaml").write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    workspace = Workspace.at(Store(folder / "store"), folder / "data_manifest.yaml")
    assert synth("mini", workspace).status == "complete"
    for split in ("train", "val"):
        assert preprocess(PreprocessConfig(dataset="mini", split=split), workspace).status == "complete"
    (folder / "pipeline.yaml").write_text(yaml.safe_dump({"train": TINY_TRAIN}))
    return folder


def mini_workspace(mini: Path, name: str, allow_incomplete: bool = False) -> Workspace:
    """A store of its own that shares the mini data (by symlinks) but nothing trained."""
    store = mini / name
    if not store.exists():
        (store / "preprocess").mkdir(parents=True)
        for path in (mini / "store" / "preprocess").iterdir():
            (store / "preprocess" / path.name).symlink_to(path)
        (store / "synth").symlink_to(mini / "store" / "synth")
    return Workspace.at(Store(store), mini / "data_manifest.yaml", allow_incomplete)


# -- recorded hashes are checked ------------------------------------------------------------------------


def test_a_pairs_file_changed_in_place_is_refused_downstream_and_redone(pairs: tuple[Workspace, Path]) -> None:
    workspace, artifact = pairs
    victim = artifact / "data" / "log-a.h5"
    before = h5_content(victim)
    rewrite_flow_in_place(victim)
    with pytest.raises(InputError, match=rf"log-a.h5: content changed since it was written.*verify {artifact.name}"):
        resolve_data(artifact.name, workspace)  # what train, infer and eval read
    again = preprocess(CONFIG, workspace)
    assert again.processed == ("log-a",) and again.skipped == ("log-b",) and again.status == "complete"
    assert h5_content(victim) == before


def test_verify_finds_damage_the_cheap_check_cannot_see(pairs: tuple[Workspace, Path]) -> None:
    workspace, artifact = pairs
    keep_time(artifact / "data" / "log-b.h5", rewrite_flow_in_place)  # bit rot: same size, same time
    assert preprocess(CONFIG, workspace).processed == ()  # trusted by size and time
    store = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    found = CliRunner().invoke(main, [*store, "verify"])
    assert found.exit_code == 1, found.output
    assert "1 damaged file(s)" in found.output and "log-b.h5: content changed" in found.output and "MiB/s" in found.output
    redone = preprocess(CONFIG, workspace)
    assert redone.processed == ("log-b",) and redone.status == "complete"
    assert CliRunner().invoke(main, [*store, "verify", artifact.name]).exit_code == 0
    # a folder copied by hand inside the store: reported, and the rest is still checked
    copy = artifact.with_name(artifact.name + ".bak")
    shutil.copytree(artifact, copy)
    try:
        checked = CliRunner().invoke(main, [*store, "verify"])
        assert checked.exit_code == 1 and f"{artifact.name}.bak: NOT AN ARTIFACT" in checked.output, checked.output
        assert f"preprocess {artifact.name}: ok" in checked.output
        listing = CliRunner().invoke(main, [*store, "artifacts"])
        assert f"{artifact.name}.bak (a copy of {artifact.name}: not an artifact)" in listing.output
    finally:
        shutil.rmtree(copy)


def test_a_symbolic_link_in_an_artifact_is_never_followed_out_of_it(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    """Round three: a symlinked data file was trusted and `verify` said ok; a symlinked submission/ folder was
    deleted and rewritten by `infer --force` (a file of the folder it pointed to was lost)."""
    workspace, artifact = pairs
    store = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.move(artifact / "data" / "log-a.h5", elsewhere / "log-a.h5")  # the same bytes, outside the artifact
    (artifact / "data" / "log-a.h5").symlink_to(elsewhere / "log-a.h5")
    found = CliRunner().invoke(main, [*store, "verify", artifact.name])
    assert found.exit_code == 1 and "log-a.h5: a symbolic link (to " in found.output and "never followed out of it" in found.output
    with pytest.raises(PipelineError, match="a symbolic link"):
        resolve_data(artifact.name, workspace)  # what train, infer and eval read
    refused = CliRunner().invoke(main, [*store, "preprocess", "--dataset", "synthetic", "--split", "val", "--force"])
    assert refused.exit_code == 2 and "a symbolic link" in refused.output and "nothing was written" in refused.output
    assert (elsewhere / "log-a.h5").is_file() and (artifact / "data" / "log-a.h5").is_symlink()
    (artifact / "data" / "log-a.h5").unlink()
    assert preprocess(CONFIG, workspace).processed == ("log-a",)

    first = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    assert first.status == "complete" and (first.artifact_path / "submission" / "log-a").is_dir()
    shutil.move(first.artifact_path / "submission", elsewhere / "submission")
    (elsewhere / "submission" / "log-a" / "precious.txt").write_text("not the pipeline's")
    (first.artifact_path / "submission").symlink_to(elsewhere / "submission")
    with pytest.raises(PipelineError, match="submission: a symbolic link"):
        infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, RunOptions(device="cpu", force=True))
    assert (elsewhere / "submission" / "log-a" / "precious.txt").read_text() == "not the pipeline's"


def _store_points_outside(h5_path: Path, kind: str, outside: Path) -> None:
    """Replace the first group's points by the same numbers read from another file, as ``kind`` does."""
    import hdf5plugin  # noqa: F401  (the pairs' codec)

    with h5py.File(h5_path, "r+") as handle:
        group = handle[sorted(handle.keys(), key=int)[0]]
        points = group["lidar"][()]
        del group["lidar"]
        if kind == "external storage":
            outside.write_bytes(points.tobytes())
            group.create_dataset("lidar", shape=points.shape, dtype=points.dtype, external=[(str(outside), 0, points.nbytes)])
            return
        if kind == "soft link":  # to another sweep's points in the same file
            group["lidar"] = h5py.SoftLink(f"/{sorted(handle.keys(), key=int)[1]}/lidar")
            return
        with h5py.File(outside, "w") as other:
            other.create_dataset("lidar", data=points)
        if kind == "external link":
            group["lidar"] = h5py.ExternalLink(str(outside), "/lidar")
        else:
            layout = h5py.VirtualLayout(shape=points.shape, dtype=points.dtype)
            layout[:] = h5py.VirtualSource(str(outside), "lidar", shape=points.shape)
            group.create_virtual_dataset("lidar", layout)


@pytest.mark.parametrize("kind", ["external link", "virtual dataset", "external storage", "soft link"])
def test_a_store_file_that_reads_data_from_another_file_is_refused(pairs: tuple[Workspace, Path], tmp_path: Path, kind: str) -> None:
    """Round three: a pairs file given an external link or a virtual dataset, its record re-signed, made infer and
    eval read a file outside the store (their numbers changed under the same id) and `verify` said ok."""
    workspace, artifact = pairs
    _store_points_outside(artifact / "data" / "log-a.h5", kind, tmp_path / "outside.bin")
    stored = workspace.store.existing(artifact)
    record = stored.read_item("log-a")
    assert record is not None
    stored.write_item("log-a", ItemStatus.DONE, files=[artifact / entry.path for entry in record.files], details=record.details)
    with stored.lock():
        assert stored.update_manifest(["log-a", "log-b"]).status == "complete"  # re-signed: the hashes vouch for it
    said = {"external link": "is an external link to", "virtual dataset": "is a virtual dataset over",
            "external storage": "keeps its data in the external file", "soft link": "is a soft link to"}[kind]
    with pytest.raises(InputError, match=rf"log-a.h5: /\d+/lidar {said} .*never a link out of the file"):
        next(iter_pairs(artifact / "data" / "log-a.h5"))
    run = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    assert list(run.failed) == ["log-a"] and "never a link out of the file" in run.failed["log-a"], run.failed
    store = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    found = CliRunner().invoke(main, [*store, "verify", artifact.name])
    assert found.exit_code == 1 and "1 damaged file(s)" in found.output and "log-a.h5: /" in found.output and said in found.output, found.output


@pytest.mark.slow
def test_a_damaged_checkpoint_is_refused_and_retrained(mini: Path) -> None:
    workspace = mini_workspace(mini, "damaged-checkpoint")
    config = TrainConfig.model_validate(TINY_TRAIN)
    first = train(config, workspace, CPU)
    best = first.artifact_path / "checkpoints" / "best.pt"
    data = bytearray(best.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte inside a tensor
    best.write_bytes(bytes(data))
    with pytest.raises(InputError, match="best.pt: content changed since it was written"):
        resolve_predictor(first.artifact_id, workspace)
    again = train(config, workspace, CPU)
    assert again.processed == ("model",) and again.status == "complete"  # redone from the start, not trusted
    assert resolve_predictor(first.artifact_id, workspace).model is not None


# -- non-finite numbers ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("key", "value"), [("weight_decay", float("inf")), ("learning_rate", float("nan")), ("epochs", True),
                                            ("max_steps", False)])
def test_settings_are_finite_numbers_not_booleans(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"key '{key}'"):
        TrainConfig.build({**TINY_TRAIN, key: value}, "test")
    with pytest.raises(ValueError, match="finite|boolean"):
        ModelConfig.model_validate({"voxel_size_m": float("inf")})


@pytest.mark.parametrize(("section", "key", "value"), [("augment", "flip_p", True), ("augment", "jitter_sigma_m", float("nan")),
                                                       ("schedule", "warmup_epochs", True), ("seflow", "chamfer", True)])
def test_nested_settings_take_no_boolean_nor_non_finite_number_either(section: str, key: str, value: object) -> None:
    """Round three: booleans passed in nested sections (augment.flip_p=true was 1.0) though the docs promised none."""
    with pytest.raises(ConfigError, match=rf"key '{section}.{key}': .*(boolean|finite)"):
        TrainConfig.build({**TINY_TRAIN, section: {key: value}}, "test")


def test_unclear_answers_of_round_three_now_say_what_is_wrong() -> None:
    """`--set augment=off` spoke of "number or text" (augment is a section); a warm-up longer than the run was taken
    silently; a split 'ünï' was refused saying "letters" are allowed (only ASCII ones are); a run named with '|' or
    a line break broke the report's and compare's tables."""
    from deflow_pipeline.datasets import _DatasetEntry
    from deflow_pipeline.evaluation.report import markdown_table

    with pytest.raises(ConfigError, match="key 'augment': is a section of settings .*, not a boolean"):
        TrainConfig.build({**TINY_TRAIN, "augment": False}, "test")
    with pytest.raises(ConfigError, match="schedule.warmup_epochs 3 is not shorter than the run's epochs 3"):
        TrainConfig.build({**TINY_TRAIN, "epochs": 3, "schedule": {"kind": "warmup_cosine", "warmup_epochs": 3}}, "test")
    TrainConfig.build({**TINY_TRAIN, "epochs": 4, "schedule": {"kind": "warmup_cosine", "warmup_epochs": 3}}, "test")
    with pytest.raises(ValueError, match="'ünï': ASCII letters"):
        _DatasetEntry.model_validate({"kind": "av2-sensor", "root": "x", "splits": ["ünï"]})
    table = markdown_table(["run", "EPE"], [["theirs|v2\nfinal", "0.1"]])
    assert table.splitlines()[2] == "| theirs\\|v2 final | 0.1 |" and len(table.splitlines()) == 3


def test_a_yaml_alias_bomb_is_refused_and_no_error_prints_a_whole_bad_value(tmp_path: Path) -> None:
    """Round three: a 900-byte YAML alias bomb gave a 254 MB one-line error (1.1 GB, 30 s; one level more: nothing
    after 120 s)."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]  # 10^10 values
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join([*lines, "train: {epochs: *a9}"]) + "\n")
    assert bomb.stat().st_size < 900
    for document in (bomb, tmp_path / "cycle.yaml"):
        (tmp_path / "cycle.yaml").write_text("train: &loop {epochs: 3, more: *loop}\n")
        result = CliRunner().invoke(main, ["train", "--config", str(document), "--dry-run"])
        assert result.exit_code == 2 and str(document) in result.output and len(result.output) < 400, result.output[:500]
    assert "expand it to more than 100,000 values" in CliRunner().invoke(main, ["train", "--config", str(bomb), "--dry-run"]).output
    (tmp_path / "shared.yaml").write_text("base: &b {epochs: 3}\ntrain: *b\n")  # an alias of a few values is fine
    assert read_yaml_mapping(tmp_path / "shared.yaml")["train"] == {"epochs": 3}
    # A long bad value is named, not printed whole; a thousand bad keys are twenty lines.
    with pytest.raises(ConfigError) as error:
        TrainConfig.build({**TINY_TRAIN, "learning_rate": "9" * 100_000}, "test")
    assert len(str(error.value)) < 400 and "999..." in str(error.value)
    with pytest.raises(ConfigError) as error:
        TrainConfig.build({**TINY_TRAIN, **{f"unknown_{k}": k for k in range(1000)}}, "test")
    assert len(str(error.value).splitlines()) == 21 and str(error.value).endswith("… and 980 more problem(s)")


def test_a_generators_logs_per_split_are_numbers_not_booleans() -> None:
    """Round three: `logs: {val: true}` passed as 1, and `logs: {val: 1000000000}` made synth hang without output."""
    from deflow_pipeline.synth.config import SynthConfig

    with pytest.raises(ValueError, match="entry 'val' must be a number or text, not a boolean"):
        SynthConfig.model_validate({"logs": {"val": True}})
    with pytest.raises(ValueError, match="split 'val': 1,000,000,000 logs; at most 10,000 are generated per split"):
        SynthConfig.model_validate({"logs": {"val": 1_000_000_000}})
    assert SynthConfig.model_validate({"logs": {"val": 2}}).logs == {"val": 2}


def test_a_checkpoint_is_never_written_with_non_finite_weights(tmp_path: Path) -> None:
    model = SceneFlowModel(ModelConfig(voxel_size_m=3.2, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    with pytest.raises(PipelineError, match="not written: 1 of .* weight tensors hold NaN/inf"):
        save_checkpoint(tmp_path / "nan.pt", make_checkpoint(model))
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_non_finite_steps_are_skipped_and_a_diverged_run_fails(mini: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import deflow_pipeline.training.loop as stage  # the supervised objective calls its batch_loss

    real = stage.batch_loss
    calls = {"n": 0}

    def sometimes_nan(*args: object) -> torch.Tensor:
        calls["n"] += 1
        loss = real(*args)  # type: ignore[arg-type]
        return loss * float("nan") if calls["n"] in (3, 4) else loss  # step 2 (2 micro-batches a step) is NaN

    monkeypatch.setattr(stage, "batch_loss", sometimes_nan)
    config = TrainConfig.model_validate({**TINY_TRAIN, "max_steps": 3})
    run = train(config, mini_workspace(mini, "nan-steps"), CPU)
    assert run.status == "complete" and run.details["skipped_steps"] == 1
    lines = (run.artifact_path / "metrics.jsonl").read_text().splitlines()
    assert "NaN" not in "".join(lines) and any('"loss": null' in line for line in lines)  # strict JSON

    monkeypatch.setattr(stage, "batch_loss", lambda *args: real(*args) * float("nan"))
    best = file_sha256(run.artifact_path / "checkpoints" / "best.pt")
    forced = train(config, mini_workspace(mini, "nan-steps"), RunOptions(device="cpu", force=True))  # diverges: the model stays
    assert forced.status == "complete" and "training diverged" in forced.failed["model"]
    assert "the previous result is kept" in forced.failed["model"]
    assert file_sha256(run.artifact_path / "checkpoints" / "best.pt") == best
    diverged = train(TrainConfig.model_validate({**TINY_TRAIN, "epochs": 3, "max_steps": 6}), mini_workspace(mini, "nan-all"), CPU)
    assert diverged.status == "failed" and "training diverged: 5 steps in a row" in diverged.failed["model"]
    for checkpoint in (diverged.artifact_path / "checkpoints").glob("*.pt"):  # skipped steps never touched the weights
        assert all(torch.isfinite(v).all() for v in torch.load(checkpoint, weights_only=True)["state_dict"].values())


def test_infer_refuses_non_finite_predictions_naming_the_pair(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    workspace, artifact = pairs
    model = SceneFlowModel(ModelConfig(voxel_size_m=3.2, point_cloud_range_m=(-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(float("nan"))
    torch.save(make_checkpoint(model), tmp_path / "broken.pt")  # written around save_checkpoint's refusal
    run = infer(InferConfig(data=artifact.name, checkpoint=str(tmp_path / "broken.pt")), workspace, CPU)
    assert run.status == "failed" and "submission" not in {p.name for p in run.artifact_path.iterdir() if p.suffix == ".zip"}
    assert "NaN/inf flow (or beyond float16's 65504 m) for" in run.failed["log-a"] and "of pair log-a/" in run.failed["log-a"]
    # predict() refuses them too, instead of returning NaN flow
    points = np.random.default_rng(0).uniform(-20, 20, (500, 3))
    with pytest.raises(PipelineError, match=r"NaN/inf flow for \d+ of 500 points: the checkpoint's weights are not finite"):
        predict(points, points, checkpoint=tmp_path / "broken.pt")


def test_predict_takes_a_torch_device_and_says_what_is_wrong_with_a_motion() -> None:
    points = np.random.default_rng(2).uniform(-20, 20, (100, 3))
    assert predict(points, points, checkpoint="ego-motion", device=torch.device("cpu")).flow_m.shape == (100, 3)
    far = np.eye(4)
    far[0, 3] = 1e9
    with pytest.raises(InputError, match=r"moves the ego vehicle by 1e\+09 m between two sweeps"):
        predict(points, points, far, checkpoint="ego-motion")
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    with pytest.raises(InputError, match=r"not orthonormal .* up to 0.21.*determinant 1.331"):
        predict(points, points, scaled, checkpoint="ego-motion")
    nan = np.eye(4)
    nan[1, 2] = np.nan
    with pytest.raises(InputError, match=r"has NaN or inf entries at \[\[1, 2\]\]"):
        predict(points, points, nan, checkpoint="ego-motion")


def test_an_eval_is_complete_only_with_its_report(pairs: tuple[Workspace, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    import deflow_pipeline.stages.eval as stage

    workspace, artifact = pairs

    def broken_report(*args: object) -> list[Path]:
        raise RuntimeError("a figure could not be drawn")

    monkeypatch.setattr(stage, "write_report", broken_report)
    with pytest.raises(RuntimeError, match="could not be drawn"):
        evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)
    (eval_dir,) = (workspace.store.root / "eval").iterdir()
    assert json.loads((eval_dir / "manifest.json").read_text())["status"] == "incomplete"
    monkeypatch.undo()
    run = evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)
    assert run.status == "complete" and (run.artifact_path / "report.md").is_file() and run.processed == ()


# -- incomplete and changed inputs ----------------------------------------------------------------------


def test_a_failed_input_is_refused_unless_allowed(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    (manifest.parent / "sensor" / "val" / "log-b" / "annotations.feather").unlink()
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    data = preprocess(CONFIG, workspace)
    assert data.status == "failed"
    with pytest.raises(ConfigError, match=r"the preprocess artifact is failed \(1 done, 1 failed\); first failure: .*"
                                          r"annotations.feather: missing\. Complete it with `deflow-pipeline preprocess"):
        resolve_data(data.artifact_id, workspace)
    allowed = Workspace.at(workspace.store, manifest, allow_incomplete=True)
    assert resolve_data(data.artifact_id, allowed).manifest.status == "failed"
    run = evaluate(EvalConfig(data=data.artifact_id, subset="all", bev_pairs=0), allowed, CPU)
    assert run.status == "complete" and run.details["summary"].incomplete_inputs == (f"preprocess {data.artifact_id}: failed",)
    assert "Warning: incomplete inputs" in (run.artifact_path / "report.md").read_text()


@pytest.mark.slow
def test_an_unfinished_training_is_not_evaluated_as_final(mini: Path) -> None:
    workspace = mini_workspace(mini, "unfinished")
    run = train(TrainConfig.model_validate(TINY_TRAIN), workspace, CPU)
    (run.artifact_path / "items" / "model.json").unlink()  # as if killed after its checkpoints, before its record
    artifact = workspace.store.existing(run.artifact_path)
    with artifact.lock():
        artifact.update_manifest(["model"])
    with pytest.raises(ConfigError, match=r"the train artifact is incomplete \(1 missing\)"):
        evaluate(EvalConfig(data="mini/val", runs=[run.artifact_id], subset="all", bev_pairs=0), workspace, CPU)
    allowed = mini_workspace(mini, "unfinished", allow_incomplete=True)
    report = evaluate(EvalConfig(data="mini/val", runs=[run.artifact_id], subset="all", bev_pairs=0), allowed, CPU)
    assert any(entry.startswith(f"train {run.artifact_id}: incomplete") for entry in report.details["summary"].incomplete_inputs)


def test_new_data_gives_downstream_artifacts_new_ids(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"log-a": 3, "log-b": 3})
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    first = preprocess(CONFIG, workspace)
    config = TrainConfig.model_validate({**TINY_TRAIN, "train_data": first.artifact_id, "val_data": None})
    before = train_artifact_id(config, workspace)
    shutil.copytree(manifest.parent / "sensor" / "val" / "log-b", manifest.parent / "sensor" / "val" / "log-c", symlinks=True)
    second = preprocess(CONFIG, workspace)
    assert second.artifact_id == first.artifact_id and second.processed == ("log-c",)  # the same split, one more log
    assert train_artifact_id(config, workspace) != before  # a model of 4 pairs is not the model of 6


def test_raw_files_changed_in_place_are_said_not_reused_silently(pairs: tuple[Workspace, Path]) -> None:
    """Round three: AV2 raw files changed in place were reused without a word ("0 processed, 1 already done").
    The dataset's root stays out of ids (data may move), so each log records its input files' size, time and hash."""
    workspace, artifact = pairs
    sweep = sorted((workspace.data_manifest.parent / "sensor/val/log-a/sensors/lidar").glob("*.feather"))[1]
    materialize(sweep)  # a file of its own (the test logs share the excerpt's sweeps)
    untouched = preprocess(CONFIG, workspace)
    assert untouched.processed == () and not any("WARNING" in note for note in untouched.notes)
    copied = sweep.read_bytes()
    sweep.write_bytes(copied)  # the same bytes, a new time (a copy without its times; a regenerated log)
    assert not any("WARNING" in note for note in preprocess(CONFIG, workspace).notes)
    record = {entry["path"]: entry for entry in json.loads((artifact / "raw" / "log-a.json").read_text())}
    assert record[f"sensors/lidar/{sweep.name}"]["mtime_ns"] == sweep.stat().st_mtime_ns  # hashed once, not every run
    table = pa.feather.read_table(sweep)
    pa.feather.write_feather(table.set_column(0, "x", pa.array(np.asarray(table["x"]) + np.float16(1.0))), sweep)  # changed in place
    run = preprocess(CONFIG, workspace)
    assert run.processed == () and run.details["changed_raw_logs"] == ["log-a"]
    (note,) = [note for note in run.notes if "WARNING" in note]
    assert "the raw files of 1 done log(s) changed since they were preprocessed, first log-a:" in note and sweep.name in note
    assert "--force" in note
    redone = preprocess(CONFIG, workspace, RunOptions(force=True))
    assert redone.details["changed_raw_logs"] == [] and not any("WARNING" in note for note in redone.notes)
    sweep.write_bytes(copied)
    sweep.unlink()  # raw data deleted once preprocessed (or not mounted here): nothing to compare, no warning
    assert preprocess(CONFIG, workspace).details["changed_raw_logs"] == []


# -- results are never lost -----------------------------------------------------------------------------


@pytest.mark.slow
def test_force_keeps_the_old_model_until_the_new_one_is_complete(mini: Path) -> None:
    workspace = mini_workspace(mini, "forced")
    config = TrainConfig.model_validate({**TINY_TRAIN, "epochs": 3})
    run = train(config, workspace, CPU)
    best = run.artifact_path / "checkpoints" / "best.pt"
    old = file_sha256(best)
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(workspace.store.root), "--data-manifest",
               str(workspace.data_manifest), "train", "--config", str(mini / "pipeline.yaml"), "--device", "cpu", "--force"]
    (mini / "pipeline.yaml").write_text(yaml.safe_dump({"train": {**TINY_TRAIN, "epochs": 3}}))
    # Killed (SIGKILL) right after the new run's first last.pt, which it keeps beside the old model (.fresh/).
    killed = subprocess.run(command, capture_output=True, text=True, cwd=REPO, env={**os.environ, FAULT_VARIABLE: "checkpoint-saved:1"})
    assert killed.returncode == -signal.SIGKILL and list((run.artifact_path / ".fresh").rglob("last.pt")), killed.stderr[-2000:]
    (mini / "pipeline.yaml").write_text(yaml.safe_dump({"train": TINY_TRAIN}))
    assert file_sha256(best) == old and json.loads((run.artifact_path / "manifest.json").read_text())["status"] == "complete"
    assert train(config, workspace, CPU).processed == ()  # still done: nothing was lost
    assert not (run.artifact_path / ".fresh").exists()  # and the killed run's checkpoints are gone

    best.unlink()  # deleted by hand
    again = train(config, workspace, CPU)
    assert again.processed == ("model",) and best.is_file()


def test_a_failing_forced_run_keeps_what_the_complete_artifact_had(pairs: tuple[Workspace, Path]) -> None:
    """--force replaces an item only with a new result: an item whose new run fails keeps its previous one, so a
    complete artifact stays complete and what downstream read from it stays readable (preprocess and infer)."""
    workspace, artifact = pairs
    kept_pairs, index = (artifact / "data" / "log-b.h5").read_bytes(), (artifact / "index.parquet").read_bytes()
    first_infer = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    kept_flow = (first_infer.artifact_path / "data" / "log-b.h5").read_bytes()
    sweep = sorted((workspace.data_manifest.parent / "sensor/val/log-b/sensors/lidar").glob("*.feather"))[1]
    good_sweep = sweep.read_bytes()
    materialize(sweep).write_bytes(good_sweep[:500])
    forced = preprocess(CONFIG, workspace, RunOptions(force=True))
    assert forced.processed == ("log-a",) and list(forced.failed) == ["log-b"]
    assert "the previous result is kept" in forced.failed["log-b"] and str(sweep) in forced.failed["log-b"]
    assert forced.status == "complete" and forced.artifact_id == artifact.name
    assert (artifact / "data" / "log-b.h5").read_bytes() == kept_pairs and (artifact / "index.parquet").read_bytes() == index
    assert infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU).processed == ()  # still readable
    sweep.write_bytes(good_sweep)

    # A forced infer over pairs damaged in a way the cheap check cannot see (same size and time): log-b fails,
    # its predictions stay, and the infer artifact stays complete.
    keep_time(artifact / "data" / "log-b.h5", lambda path: path.write_bytes(b"\0" * 8 + path.read_bytes()[8:]))
    forced_infer = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace,
                         RunOptions(device="cpu", force=True))
    assert forced_infer.processed == ("log-a",) and list(forced_infer.failed) == ["log-b"], forced_infer.failed
    assert forced_infer.status == "complete" and "the previous result is kept" in forced_infer.failed["log-b"]
    assert (first_infer.artifact_path / "data" / "log-b.h5").read_bytes() == kept_flow


def test_a_done_record_that_lists_no_file_is_not_trusted(pairs: tuple[Workspace, Path]) -> None:
    """A record edited to say done with no file, its pairs file deleted: not done for the stage, damaged for
    status and verify, incomplete for a consumer, and redone by the next run."""
    workspace, artifact = pairs
    store = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    record_path = artifact / "items" / "log-b.json"
    record = json.loads(record_path.read_text())
    record_path.write_text(json.dumps({**record, "files": []}))
    (artifact / "data" / "log-b.h5").unlink()
    status = CliRunner().invoke(main, [*store, "status", "--no-slurm"])
    assert "damaged" in status.output and "log-b.h5: missing" in status.output, status.output
    assert "damaged" in CliRunner().invoke(main, [*store, "artifacts"]).output
    with pytest.raises(InputError, match="log-b.h5: missing"):
        infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    verified = CliRunner().invoke(main, [*store, "verify", artifact.name])
    assert verified.exit_code == 1 and "log-b: recorded done but lists no file" in verified.output, verified.output
    again = preprocess(CONFIG, workspace)
    assert again.processed == ("log-b",) and again.status == "complete" and (artifact / "data" / "log-b.h5").is_file()


# -- one line that names the file, never a traceback ----------------------------------------------------


def test_damaged_files_are_one_line_errors(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    workspace, artifact = pairs
    store = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    victim = artifact / "data" / "log-a.h5"

    def flip_inside_a_chunk(path: Path) -> None:
        with h5py.File(path, "r") as handle:
            offset = handle[sorted(handle.keys(), key=int)[0]]["lidar"].id.get_chunk_info(0).byte_offset
        data = bytearray(path.read_bytes())
        for k in range(64):
            data[offset + 16 + k] ^= 0xFF
        path.write_bytes(bytes(data))

    keep_time(victim, flip_inside_a_chunk)
    with pytest.raises(InputError, match=r"log-a.h5: pair \d+ cannot be read .* the file is damaged"):
        list(iter_pairs(victim))
    result = CliRunner().invoke(main, [*store, "eval", "--data", artifact.name, "--subset", "all", "--device", "cpu"])
    assert result.exit_code == 2 and "log-a.h5: pair" in result.output and "Traceback" not in result.output

    (artifact / "index.parquet").write_bytes(b"garbage")
    result = CliRunner().invoke(main, [*store, "infer", "--data", artifact.name, "--checkpoint", "ego-motion"])
    assert result.exit_code == 2 and "index.parquet" in result.output and "Traceback" not in result.output

    (artifact / "manifest.json").write_text("{garbage")
    result = CliRunner().invoke(main, [*store, "infer", "--data", artifact.name, "--checkpoint", "ego-motion"])
    assert result.exit_code == 2 and "manifest.json: unreadable manifest" in result.output
    assert "`deflow-pipeline preprocess` with the settings that made it rebuilds it" in result.output, result.output
    result = CliRunner().invoke(main, [*store, "infer", "--data", "synthetic/val", "--checkpoint", "ego-motion"])
    assert "run `deflow-pipeline preprocess --dataset synthetic --split val`, which rebuilds it" in result.output, result.output
    assert "unreadable" in CliRunner().invoke(main, [*store, "artifacts"]).output
    rebuilt = CliRunner().invoke(main, [*store, "preprocess", "--dataset", "synthetic", "--split", "val", "--force"])
    assert rebuilt.exit_code == 0, rebuilt.output  # the manifest is a summary: rebuilt from the item records
    assert json.loads((artifact / "manifest.json").read_text())["status"] == "complete"

    for record in ("{}", "[]"):  # an item record that is not one: the item is redone
        (artifact / "items" / "log-b.json").write_text(record)
        assert preprocess(CONFIG, workspace).processed == ("log-b",)

    for text in ("null", "[1, 2]", '{"id": "x"}'):  # store manifests that are not manifests
        (artifact / "manifest.json").write_text(text)
        for command in ("artifacts", "status"):
            shown = CliRunner().invoke(main, [*store, command, "--no-slurm"] if command == "status" else [*store, command])
            assert shown.exit_code == 0 and "unreadable" in shown.output and "Traceback" not in shown.output


def test_pipelines_that_start_from_themselves_and_too_long_stores_are_one_line(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    """Round three: a pipeline whose init_from names itself (or two that name each other) gave a 3,000-line
    RecursionError; a 4,039-character store path `OSError: File name too long`."""
    workspace, _ = pairs
    base = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest)]
    train = {**TINY_TRAIN, "train_data": "synthetic/val", "val_data": "synthetic/val"}
    (tmp_path / "self.yaml").write_text(yaml.safe_dump({"train": {**train, "init_from": str(tmp_path / "self.yaml")}}))
    (tmp_path / "a.yaml").write_text(yaml.safe_dump({"train": {**train, "init_from": f"{tmp_path / 'b.yaml'}:last"}}))
    (tmp_path / "b.yaml").write_text(yaml.safe_dump({"train": {**train, "init_from": str(tmp_path / "a.yaml")}}))
    for name, chain in (("self.yaml", "self.yaml → self.yaml"), ("a.yaml", "b.yaml → a.yaml → b.yaml")):
        result = CliRunner().invoke(main, [*base, "train", "--config", str(tmp_path / name), "--dry-run"])
        assert result.exit_code == 2 and "starts from itself through init_from" in result.output, result.output[-500:]
        assert chain in result.output and len(result.output.splitlines()) == 1
    for store in (tmp_path / ("x" * 300), Path("/".join([str(tmp_path), *["d" * 250] * 16]))):
        result = CliRunner().invoke(main, ["--store", str(store), "artifacts"])
        assert result.exit_code == 2 and len(result.output.splitlines()) == 1 and "Traceback" not in result.output, result.output[-300:]
        assert "a file system takes names of at most 255" in result.output or "past the 4,096 a path may have" in result.output


def test_bad_checkpoints_configs_and_arguments_are_one_line_errors(tmp_path: Path) -> None:
    model = SceneFlowModel(ModelConfig(voxel_size_m=3.2, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    payload = make_checkpoint(model)
    payload["state_dict"] = {"unknown.weight": torch.zeros(2)}
    torch.save(payload, tmp_path / "keys.pt")
    torch.save({k: v for k, v in make_checkpoint(model).items() if k != "model_config"}, tmp_path / "config.pt")
    points = np.random.default_rng(0).uniform(-20, 20, (500, 3))
    with pytest.raises(InputError, match="keys.pt: its weights do not fit its model_config"):
        predict(points, points, checkpoint=tmp_path / "keys.pt")
    with pytest.raises(InputError, match="config.pt: checkpoint lacks model_config"):
        predict(points, points, checkpoint=tmp_path / "config.pt")
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00train:")
    with pytest.raises(ConfigError, match="binary.yaml: not a text file"):
        TrainConfig.load(tmp_path / "binary.yaml")
    with pytest.raises(ConfigError, match="device 'tpu'"):
        predict(points, points, checkpoint="ego-motion", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            predict(points, points, checkpoint="ego-motion", device="cuda")
    with pytest.raises(InputError, match="ego1_SE3_ego0: expected a .4, 4. matrix of numbers"):
        predict(points, points, "eye", checkpoint="ego-motion")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="pc0: has coordinates beyond"):
        predict(points * 1e300, points, checkpoint="ego-motion")


@pytest.mark.parametrize("name", ["scaled", "sheared", "reflected", "bottom row"])
def test_predict_refuses_a_motion_that_is_not_rigid(name: str) -> None:
    motion = np.eye(4)
    if name == "scaled":
        motion[:3, :3] *= 1.1
    elif name == "sheared":
        motion[0, 1] = 0.3
    elif name == "reflected":
        motion[2, 2] = -1.0
    else:
        motion[3] = 7.0
    points = np.random.default_rng(1).uniform(-20, 20, (100, 3))
    with pytest.raises(InputError, match="ego1_SE3_ego0: (is not a rigid motion|last row must be)"):
        predict(points, points, motion, checkpoint="ego-motion")


@pytest.mark.slow
def test_a_corrupt_last_checkpoint_says_how_to_start_over(mini: Path) -> None:
    workspace = mini_workspace(mini, "corrupt-last")
    config = TrainConfig.model_validate(TINY_TRAIN)
    artifact = workspace.store.root / "train" / train_artifact_id(config, workspace)
    (artifact / "checkpoints").mkdir(parents=True)
    (artifact / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")
    run = train(config, workspace, CPU)
    assert run.status == "failed" and "last.pt" in run.failed["model"] and "--force" in run.failed["model"]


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


# -- file formats: strict JSON, canonical bytes ---------------------------------------------------------


@pytest.mark.slow
def test_outputs_are_strict_json_and_canonical(pairs: tuple[Workspace, Path], tmp_path: Path, make_dataset: DatasetFactory) -> None:
    workspace, artifact = pairs
    run = evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)

    def no_constants(name: str) -> None:
        raise AssertionError(f"metrics.json holds {name}")

    json.loads((run.artifact_path / "metrics.json").read_text(), parse_constant=no_constants)
    (run.artifact_path / "report.md").unlink()
    (run.artifact_path / ".metrics.csv.tmp-deadbeef").write_text("left by a killed run")
    again = evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)
    assert (again.artifact_path / "report.md").is_file() and not list(again.artifact_path.glob(".*.tmp-*"))

    # One artifact id, one content: named by DATASET/SPLIT or by id, in another store, at another time.
    elsewhere = Workspace.at(Store(tmp_path / "elsewhere"), workspace.data_manifest)
    preprocess(CONFIG, elsewhere)
    time.sleep(2.1)  # zip times have a 2-second resolution
    by_name = infer(InferConfig(data="synthetic/val", checkpoint="ego-motion"), elsewhere, CPU)
    by_id = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    assert by_name.artifact_id == by_id.artifact_id
    for name in ("submission.zip", "masks.zip"):
        assert (by_name.artifact_path / name).read_bytes() == (by_id.artifact_path / name).read_bytes(), name
    with h5py.File(by_name.artifact_path / "data" / "log-a.h5") as a, h5py.File(by_id.artifact_path / "data" / "log-a.h5") as b:
        assert a.attrs["config"] == b.attrs["config"]
    with zipfile.ZipFile(by_id.artifact_path / "submission.zip") as archive:
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}


def test_an_empty_official_mask_archive_is_refused(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    workspace, artifact = pairs
    with zipfile.ZipFile(tmp_path / "empty.zip", "w"):
        pass
    with pytest.raises(InputError, match="empty.zip: holds no masks"):
        infer(InferConfig(data=artifact.name, checkpoint="ego-motion", mask_file=str(tmp_path / "empty.zip")), workspace, CPU)


def test_a_hand_edited_manifest_is_not_trusted_by_a_consumer(pairs: tuple[Workspace, Path]) -> None:
    workspace, artifact = pairs
    manifest_path = artifact / "manifest.json"
    original = manifest_path.read_text()
    edited = json.loads(original)
    item = next(iter(edited["items"]))
    edited["items"][item]["details"]["num_pairs"] += 6  # valid JSON, a valid manifest: a lie about the content
    try:
        manifest_path.write_text(json.dumps(edited, indent=2, sort_keys=True))
        with pytest.raises(InputError, match=r"manifest.json: does not match the artifact's item records"):
            infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    finally:
        manifest_path.write_text(original)


def test_an_input_is_compared_with_its_records_once_per_command(pairs: tuple[Workspace, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """An eval names its data from several places; the comparison reads every record (0.5 ms a log): once is enough,
    until the manifest or the records change."""
    from deflow_pipeline.store import Artifact

    workspace, artifact = pairs
    reads = {"n": 0}
    real = Artifact.item_records

    def counted(self: Artifact) -> dict[str, object]:
        reads["n"] += 1
        return real(self)

    monkeypatch.setattr(Artifact, "item_records", counted)
    for _ in range(3):
        resolve_data(artifact.name, workspace)
    assert reads["n"] == 1
    manifest_path = artifact / "manifest.json"
    edited = json.loads(manifest_path.read_text())
    edited["items"]["log-a"]["details"]["num_pairs"] += 6
    manifest_path.write_text(json.dumps(edited, indent=2, sort_keys=True))
    with pytest.raises(InputError, match="does not match the artifact's item records"):
        resolve_data(artifact.name, workspace)


def test_a_submission_zip_bomb_is_refused_before_it_is_inflated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Round three: a 1.5 MB archive took 3.8 GB of memory in `eval --submission` (a good one 0.68 GB), a 6 MB one
    ended in MemoryError. A member may declare no more than a frame of its points can take; members are counted."""
    import tracemalloc

    import pandas as pd

    from deflow_pipeline import submission
    from deflow_pipeline.submission import SubmissionArchive

    rows = 1000
    frame = pd.DataFrame({**{c: np.zeros(rows, np.float16) for c in ("flow_tx_m", "flow_ty_m", "flow_tz_m")}, "is_dynamic": np.zeros(rows, bool)})
    good = io.BytesIO()
    frame.to_feather(good)
    assert len(good.getvalue()) <= submission.frame_file_bound_bytes(rows)  # what av2's format takes fits the bound
    path = tmp_path / "bomb.zip"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("log-a/1.feather", good.getvalue())
        archive.writestr("log-a/2.feather", good.getvalue() + b"\0" * (64 << 20))  # 64 MiB of zeros: 64 KiB zipped
    assert path.stat().st_size < 200 << 10
    opened = SubmissionArchive(path)
    assert opened.read("log-a", 1, rows).flow_m.shape == (rows, 3)
    tracemalloc.start()
    with pytest.raises(InputError, match=r"bomb.zip: log-a/2.feather declares 67,1\d\d,\d\d\d bytes uncompressed; a frame of 1,000 evaluated points takes at most"):
        opened.read("log-a", 2, rows)
    assert tracemalloc.get_traced_memory()[1] < 8 << 20  # nothing inflated
    tracemalloc.stop()
    monkeypatch.setattr(submission, "MAX_SUBMISSION_MEMBERS", 1)
    with pytest.raises(InputError, match="bomb.zip: holds 2 members; a submission has one per evaluated frame"):
        SubmissionArchive(path)
