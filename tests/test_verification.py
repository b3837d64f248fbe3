"""Recorded hashes are checked: a file changed in place, damaged where the cheap check cannot see, linked out of its artifact or reading data from another file is refused downstream and redone.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback (the helpers and fixtures they share are in conftest.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner
from conftest import (
    CONFIG,
    CPU,
    TINY_TRAIN,
    h5_content,
    keep_time,
    mini_workspace,
    rewrite_flow_in_place,
)

from deflow_pipeline.cli import main
from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.inference.predictor import resolve_predictor
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.references import resolve_data
from deflow_pipeline.specs import InferConfig, TrainConfig
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.stages.train import train
from deflow_pipeline.store import ItemStatus
from deflow_pipeline.workspace import Workspace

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
    again = CliRunner().invoke(main, [*store, "verify"])  # round four: still damaged until the stage redoes it
    assert again.exit_code == 1 and "log-b.h5: content changed" in again.output and "found by an earlier verify" in again.output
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
    again = CliRunner().invoke(main, [*store, "verify", artifact.name])  # round four: the verdict is the files', not its record's
    assert again.exit_code == 1 and "log-a.h5: a symbolic link (to " in again.output
    (artifact / "extra").symlink_to(elsewhere)  # a link no record names is damage too
    unrecorded = CliRunner().invoke(main, [*store, "verify", artifact.name])
    assert unrecorded.exit_code == 1 and "extra: a symbolic link (to " in unrecorded.output
    assert unrecorded.output.count("log-a.h5: a symbolic link") == 1
    (artifact / "extra").unlink()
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
