"""The artifact store: ids, atomic writes, item records, manifest status and listing."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import wait_until

from deflow_pipeline.store import ArtifactSpec, Store, atomic_path, verify_artifact
from deflow_pipeline.workspace import Workspace


def spec(**config: object) -> ArtifactSpec:
    return ArtifactSpec(stage="demo", config={"a": 1, **config}, inputs={"dataset": {"name": "d"}}, schema_version=1)


def test_ids_are_content_hashes() -> None:
    assert spec().artifact_id == spec().artifact_id
    assert spec(a=2).artifact_id != spec().artifact_id
    assert ArtifactSpec("demo", {"a": 1}, {"dataset": {"name": "d"}}, 2).artifact_id != spec().artifact_id
    assert ArtifactSpec("demo", {"a": 1}, {"dataset": {"name": "e"}}, 1).artifact_id != spec().artifact_id
    assert spec(b=[1, 2], c={"x": 1}).artifact_id == ArtifactSpec(
        "demo", {"c": {"x": 1}, "b": [1, 2], "a": 1}, {"dataset": {"name": "d"}}, 1
    ).artifact_id


def test_atomic_path_leaves_nothing_on_failure(tmp_path: Path) -> None:
    final = tmp_path / "out.bin"
    final.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(final) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert final.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with atomic_path(final) as tmp:
        tmp.write_bytes(b"new")
    assert final.read_bytes() == b"new" and len(list(tmp_path.iterdir())) == 1


def test_items_and_manifest_status(tmp_path: Path) -> None:
    store = Store(tmp_path)
    artifact = store.open(spec())
    expected = ["a", "b", "c"]
    with artifact.lock():
        assert artifact.update_manifest(expected).status == "incomplete"
    data = artifact.path / "a.bin"
    data.write_bytes(b"12345")
    artifact.write_item("a", "done", files=[data], details={"n": 1})
    (artifact.path / "b.bin").write_bytes(b"b")
    artifact.write_item("b", "done", files=[artifact.path / "b.bin"])
    assert artifact.item_is_done("a") and not artifact.item_is_done("c")
    with artifact.lock():
        manifest = artifact.update_manifest(expected)
    assert manifest.status == "incomplete" and manifest.items["c"].to_json() == {"status": "missing"}
    assert [entry.to_json() for entry in manifest.files][0] == {"path": "a.bin", "size_bytes": 5, "sha256": hashlib.sha256(b"12345").hexdigest(),
                                                               "mtime_ns": data.stat().st_mtime_ns}
    assert [entry.path for entry in manifest.files] == ["a.bin", "b.bin"]
    artifact.write_item("c", "failed", error="log c: sensors/lidar/1.feather: truncated")
    with artifact.lock():
        manifest = artifact.update_manifest(expected)
    assert manifest.status == "failed" and "truncated" in (manifest.items["c"].error or "")
    artifact.write_item("c", "done", files=[artifact.path / "b.bin"])
    data.write_bytes(b"1234")  # the file no longer matches its record: the item is redone
    assert not artifact.item_is_done("a")
    with artifact.lock():
        manifest = artifact.update_manifest(expected)
    assert manifest.status == "incomplete" and manifest.items["a"].status == "missing"
    on_disk = json.loads(artifact.manifest_path.read_text())
    assert on_disk["id"] == artifact.id and on_disk["config"] == {"a": 1} and on_disk["code_version"]["package"]

    (summary,) = store.list()
    assert (summary.stage, summary.id, summary.status, summary.description) == ("demo", artifact.id, "incomplete", "d")


def test_unsafe_item_names_stay_inside_the_artifact(tmp_path: Path) -> None:
    artifact = Store(tmp_path).open(spec())
    artifact.write_item("../../evil", "failed", error="x")
    assert artifact.item_record_path("../../evil").parent == artifact.path / "items"
    assert artifact.item_records()["../../evil"].error == "x"
    assert not list(tmp_path.glob("evil*"))


def test_store_root_from_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEFLOW_STORE", str(tmp_path / "env-store"))
    assert Store().root == tmp_path / "env-store"
    assert Store(tmp_path / "explicit").root == tmp_path / "explicit"
    monkeypatch.delenv("DEFLOW_STORE")
    assert Store().root == Path("artifacts")


def test_staging_copies_a_complete_artifact_once_and_redoes_a_damaged_copy(tmp_path: Path) -> None:
    from conftest import REPO_MANIFEST

    from deflow_pipeline.batches import PairDataset
    from deflow_pipeline.errors import PipelineError
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.store import stage_artifact

    source = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(tmp_path / "store"), REPO_MANIFEST)).artifact_path
    local = tmp_path / "node-local"
    copy = stage_artifact(source, local)
    assert copy == local / "deflow-staged" / "preprocess" / source.name
    assert len(PairDataset(copy)) == len(PairDataset(source)) == 1
    for name in ("index.parquet", *(f"data/{p.name}" for p in (source / "data").iterdir())):
        assert (copy / name).read_bytes() == (source / name).read_bytes()
    first = (copy / "index.parquet").stat().st_mtime_ns
    assert stage_artifact(source, local) == copy and (copy / "index.parquet").stat().st_mtime_ns == first  # reused

    victim = next((copy / "data").iterdir())
    victim.write_bytes(victim.read_bytes()[:10])  # a half-copied file
    stage_artifact(source, local)
    assert victim.read_bytes() == (source / "data" / victim.name).read_bytes()

    manifest = json.loads((source / "manifest.json").read_text())
    (source / "manifest.json").write_text(json.dumps({**manifest, "status": "incomplete"}))
    with pytest.raises(PipelineError, match="only a complete artifact can be staged"):
        stage_artifact(source, tmp_path / "elsewhere")


def test_staging_into_a_store_leaves_its_artifacts_and_lost_records_are_not_called_done(tmp_path: Path) -> None:
    """Round three: `train --stage-data` pointed at another store replaced that store's preprocess artifact by a copy
    without its items/ records (its next run redid everything), and `verify` and `status` still said ok and
    complete."""
    from click.testing import CliRunner
    from conftest import REPO_MANIFEST

    from deflow_pipeline.cli import main
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.status import status_report
    from deflow_pipeline.store import stage_artifact

    config = PreprocessConfig(dataset="av2-sample", split="val")
    source = preprocess(config, Workspace.at(Store(tmp_path / "store"), REPO_MANIFEST)).artifact_path
    other = Workspace.at(Store(tmp_path / "other"), REPO_MANIFEST)
    theirs = preprocess(config, other).artifact_path
    records = sorted(path.name for path in (theirs / "items").iterdir())
    stage_artifact(source, tmp_path / "other")  # the other store's root: its artifact stays as it is
    assert sorted(path.name for path in (theirs / "items").iterdir()) == records
    assert preprocess(config, other).processed == ()

    shutil.rmtree(theirs / "items")  # what the staging did before: the records gone, the summary still "complete"
    assert status_report(theirs, query_slurm=False).startswith(f"preprocess {theirs.name}: damaged")
    assert {summary.id: summary.status for summary in other.store.list()}[theirs.name] == "damaged"
    found = CliRunner().invoke(main, ["--store", str(tmp_path / "other"), "--data-manifest", str(REPO_MANIFEST), "verify"])
    assert found.exit_code == 1 and "missing, though manifest.json calls" in found.output, found.output
    assert status_report(theirs, query_slurm=False).startswith(f"preprocess {theirs.name}: incomplete")
    assert preprocess(config, other).processed != ()  # redone, and complete again
    assert status_report(theirs, query_slurm=False).startswith(f"preprocess {theirs.name}: complete")


def test_slurm_tasks_become_ranks_only_inside_a_multi_task_step() -> None:
    from deflow_pipeline.devices import slurm_ranks_to_env

    step = {"SLURM_STEP_ID": "0", "SLURM_NTASKS": "4", "SLURM_PROCID": "3", "SLURM_LOCALID": "1", "SLURM_JOB_ID": "1234"}
    env = dict(step)
    assert slurm_ranks_to_env(env)
    assert (env["RANK"], env["WORLD_SIZE"], env["LOCAL_RANK"], env["MASTER_PORT"]) == ("3", "4", "1", str(29500 + 234))
    torchrun = {**step, "RANK": "0"}
    assert not slurm_ranks_to_env(torchrun) and torchrun["RANK"] == "0"  # a launcher's ranks win
    batch_script = {k: v for k, v in step.items() if k != "SLURM_STEP_ID"}
    assert not slurm_ranks_to_env(batch_script) and "RANK" not in batch_script
    assert not slurm_ranks_to_env({**step, "SLURM_NTASKS": "1"})


def test_no_time_enters_the_content_digest_that_downstream_ids_hash(tmp_path: Path) -> None:
    """A re-run item (the same labels, other timings) must give the same digest: else every SeFlow model id
    would change when a pseudo-label log is redone (pseudolabel records ``dufomap_s`` and ``cluster_s``)."""
    digests = []
    for attempt, details in enumerate([
        {"num_pairs": 3, "pc0_points": 900, "dufomap_s": 1.25, "cluster_s": 0.5, "seconds": 2.0},
        {"num_pairs": 3, "pc0_points": 900, "dufomap_s": 7.5, "cluster_s": 0.1, "seconds": 9.0},
        {"num_pairs": 4, "pc0_points": 900, "dufomap_s": 1.25, "cluster_s": 0.5, "seconds": 2.0},  # other content
    ]):
        artifact = Store(tmp_path / str(attempt)).open(spec())
        (artifact.path / "log.h5").write_bytes(b"labels")
        artifact.write_item("log", "done", files=[artifact.path / "log.h5"], details=details)
        with artifact.lock():
            digests.append(artifact.update_manifest(["log"]).content_digest())
    assert digests[0] == digests[1] != digests[2]


def test_a_record_copied_over_another_items_record_is_not_taken_as_done(tmp_path: Path) -> None:
    artifact = Store(tmp_path).open(spec())
    for item in ("a", "b"):
        data = artifact.path / f"{item}.bin"
        data.write_bytes(item.encode())
        artifact.write_item(item, "done", files=[data])
    (artifact.path / "items" / "b.json").write_text((artifact.path / "items" / "a.json").read_text())  # names item a
    assert artifact.item_is_done("a") and not artifact.item_is_done("b")  # b is redone, not stuck "missing" forever
    with artifact.lock():
        manifest = artifact.update_manifest(["a", "b"])
    assert manifest.items["a"].status == "done" and manifest.items["b"].status == "missing"


def test_a_done_record_must_list_the_files_of_its_item(tmp_path: Path) -> None:
    artifact = Store(tmp_path).open(spec())
    artifact.write_item("a", "done", details={"num_pairs": 3})  # every stage's item writes a file: this says none
    assert not artifact.item_is_done("a")
    with artifact.lock():
        assert artifact.update_manifest(["a"]).items["a"].status == "missing"
        report = verify_artifact(artifact, ["a"])
    assert report.problems == ("a: recorded done but lists no file",)


def test_a_worker_tells_a_live_run_from_a_killed_one_a_reaped_one_and_a_zombie() -> None:
    import subprocess
    import sys

    from deflow_pipeline.store import process_alive

    assert process_alive(os.getpid())
    reaped = subprocess.Popen([sys.executable, "-c", "pass"])
    reaped.wait()
    assert not process_alive(reaped.pid)
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])  # exits, not waited for: a zombie
    wait_until(lambda: not process_alive(zombie.pid), "an exited, unreaped process counted dead")  # not alive for its workers
    zombie.wait()


def test_statuses_are_one_word_list_each_and_a_record_holds_only_an_outcome() -> None:
    from deflow_pipeline.store import ArtifactStatus, ItemStatus
    from deflow_pipeline.store.records import ItemRecord

    assert [str(status) for status in ItemStatus] == ["done", "failed", "missing"]
    assert [str(status) for status in ArtifactStatus] == ["complete", "incomplete", "failed"]
    record = ItemRecord.from_json({"item": "a", "status": "done", "files": [], "details": {}})
    assert record.status is ItemStatus.DONE and json.loads(json.dumps(record.to_json()))["status"] == "done"
    for word in ("missing", "finished"):  # missing is the manifest's word for no record, never a record's
        with pytest.raises(ValueError):
            ItemRecord.from_json({"item": "a", "status": word})
