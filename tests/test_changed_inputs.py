"""Incomplete and changed inputs are refused or said, and results are never lost: a failing or forced run keeps what the complete artifact had.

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

import numpy as np
import pyarrow as pa
import pyarrow.feather
import pytest
import yaml
from click.testing import CliRunner
from conftest import (
    CONFIG,
    CPU,
    REPO,
    TINY_TRAIN,
    DatasetFactory,
    keep_time,
    mini_workspace,
)
from tiled import materialize  # bench/tiled.py (pytest puts bench/ on the path)

from deflow_pipeline.cli import main
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.faults import FAULT_VARIABLE
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.references import resolve_data, train_artifact_id
from deflow_pipeline.specs import EvalConfig, InferConfig, TrainConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.stages.train import train
from deflow_pipeline.store import Store, file_sha256
from deflow_pipeline.workspace import Workspace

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
    # The listing and a comparison say so too (issue 44): the numbers are not those of the finished inputs.
    base = ["--store", str(workspace.store.root), "--data-manifest", str(manifest)]
    listing = CliRunner().invoke(main, [*base, "artifacts", "--stage", "eval"])
    assert "complete (incomplete inputs)" in listing.output and f"INCOMPLETE inputs (preprocess {data.artifact_id}: failed)" in listing.output
    compared = CliRunner().invoke(main, [*base, "compare", run.artifact_id])
    assert "⚠ incomplete inputs" in compared.output and f"`{run.artifact_id}` read incomplete inputs" in compared.output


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
