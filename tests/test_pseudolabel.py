"""The pseudolabel stage (SeFlow's DUFOMap labels and HDBSCAN clusters) and self-supervised training with them."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import DatasetFactory, h5_content

from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.contracts.pseudolabels import open_pseudolabels_file
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.labelling.dufomap_labels import ClusterSettings, DufomapSettings, cluster_ids
from deflow_pipeline.settings.extras import installed
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.pseudolabel import PseudolabelConfig, pseudolabel
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

# Found, not imported: the stage's own first import is what quiets the native library's log files.
pytestmark = pytest.mark.skipif(not installed("dufomap"), reason="the pseudolabel stage's 'seflow' extra (`make test` installs it)")

GENERATOR = {"seed": 4, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 10, "num_moving_agents": 16,
             "lidar": {"azimuth_steps": 300, "num_beams": 32}}  # fmt: skip
MODEL = {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """Synthetic logs of 10 sweeps whose train split is unlabelled (as a user's own lidar logs)."""
    folder = tmp_path_factory.mktemp("pseudolabel")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"self": {
        "kind": "synthetic", "generator": GENERATOR, "unlabelled_splits": ["train"]}}}))
    ws = Workspace.at(Store(folder / "store"), manifest)
    synth("self", ws)
    for split in ("train", "val"):
        assert preprocess(PreprocessConfig(dataset="self", split=split), ws).status == "complete"
    return ws


def _pair_labels(result_path: Path) -> dict[str, dict[str, np.ndarray]]:
    found = {}
    for path in sorted((result_path / "data").glob("*.h5")):
        with open_pseudolabels_file(path) as handle:
            for name in handle:
                found[f"{path.stem}/{name}"] = {key: handle[name][key][()] for key in handle[name]}
    return found


def test_dufomap_labels_match_the_synthetic_truth_deterministically_and_resume(workspace: Workspace, tmp_path: Path) -> None:
    result = pseudolabel(PseudolabelConfig(data="self/val"), workspace)
    assert result.status == "complete", result.failed
    labels = _pair_labels(result.artifact_path)
    data = preprocess(PreprocessConfig(dataset="self", split="val"), workspace).artifact_path
    hits = wrong = missed = 0
    for path in sorted((data / "data").glob("*.h5")):
        for pair in iter_pairs(path):
            mine = labels[f"{path.stem}/{pair.group_name}"]
            assert len(mine["pc0_dynamic"]) == len(pair.pc0_ego1_m) and len(mine["pc1_cluster"]) == len(pair.pc1_ego1_m)
            assert set(np.unique(mine["pc0_cluster"][mine["pc0_dynamic"] == 0])) <= {0}  # clusters only of dynamic points
            assert pair.labels is not None
            truth = (np.linalg.norm(pair.labels.flow_residual_m, axis=1) >= 0.05) & pair.labels.is_valid
            dynamic = mine["pc0_dynamic"] > 0
            hits, wrong, missed = hits + int((dynamic & truth).sum()), wrong + int((dynamic & ~truth).sum()), missed + int((~dynamic & truth).sum())
    precision, recall = hits / (hits + wrong), hits / (hits + missed)
    assert precision > 0.8 and recall > 0.3, (precision, recall)
    # The same input gives the same files; a lost log is redone alone.
    (tmp_path / "store").mkdir()
    for stage in ("synth", "preprocess"):
        (tmp_path / "store" / stage).symlink_to(workspace.store.root / stage)
    again = pseudolabel(PseudolabelConfig(data="self/val", dufomap_threads=2), Workspace.at(Store(tmp_path / "store"), workspace.data_manifest))
    assert again.artifact_id == result.artifact_id  # threads do not change what is made
    for path in sorted((result.artifact_path / "data").glob("*.h5")):
        assert h5_content(path) == h5_content(again.artifact_path / "data" / path.name)
    victim = next((again.artifact_path / "data").glob("*.h5"))
    victim.unlink()
    redo = pseudolabel(PseudolabelConfig(data="self/val"), Workspace.at(Store(tmp_path / "store"), workspace.data_manifest))
    assert redo.processed == (victim.stem,) and h5_content(victim) == h5_content(result.artifact_path / "data" / victim.name)


@pytest.mark.slow
def test_a_self_supervised_run_trains_on_an_unlabelled_split_and_is_scored_like_any_run(workspace: Workspace) -> None:
    config = TrainConfig.model_validate({"train_data": "self/train", "val_data": "self/val", "model": MODEL, "loss": "seflow",
                                         "learning_rate": 1e-3, "epochs": 1, "effective_batch_size": 2,
                                         "batch_size_per_device": 2, "log_every_steps": 1, "checkpoint_every_steps": 4})
    with pytest.raises(ConfigError, match="loss seflow needs the pseudo-labels of self/train, which do not exist: run "
                                          "`deflow-pipeline pseudolabel --data self/train` first"):
        train(config, workspace, RunOptions(device="cpu", workers=0))
    supervised = train(config.model_copy(update={"loss": "deflow"}), workspace, RunOptions(device="cpu", workers=0))
    assert supervised.status == "failed" and "train data has no flow labels" in supervised.failed["model"]  # this split has none
    labels = pseudolabel(PseudolabelConfig(data="self/train"), workspace)
    assert labels.status == "complete"
    run = train(config, workspace, RunOptions(device="cpu", workers=0))
    assert run.status == "complete", run.failed
    entries = read_metrics(run.artifact_path)
    losses = [e["loss"] for e in entries if e["kind"] == "train"]
    assert len(losses) == 9 and all(math.isfinite(value) and value > 0 for value in losses)
    assert [e for e in entries if e["kind"] == "val"]  # validated on the labelled split, with av2's metrics
    manifest = json.loads((run.artifact_path / "manifest.json").read_text())
    assert manifest["inputs"]["pseudolabels"] == labels.artifact_id
    report = evaluate(EvalConfig(data="self/val", runs=[run.artifact_id], subset="all", bev_pairs=0), workspace, RunOptions(device="cpu"))
    assert report.status == "complete" and len(report.details["summary"].runs) == 2
    # Other losses' ids do not carry the SeFlow keys.
    assert "seflow" not in config.model_copy(update={"loss": "deflow"}).identity()


@pytest.mark.slow
def test_bad_logs_fail_alone_with_their_reason(make_dataset: DatasetFactory, tmp_path: Path) -> None:
    manifest = make_dataset({"short": 3, "long": 6, "uncalibrated": 6})
    ws = Workspace.at(Store(tmp_path / "store"), manifest)
    shutil.rmtree(tmp_path / "data" / "sensor" / "val" / "uncalibrated" / "calibration")  # the store keeps no mounting then
    preprocess(PreprocessConfig(dataset="synthetic", split="val"), ws)
    result = pseudolabel(PseudolabelConfig(data="synthetic/val"), ws)
    assert result.status == "failed" and result.processed == ("long",)
    assert "has 3 sweep(s); a DUFOMap map needs at least min_sweeps = 5" in result.failed["short"]
    assert "uncalibrated.h5: holds no lidar mounting" in result.failed["uncalibrated"]
    # A SeFlow run on these incomplete labels, allowed: it trains on the log that has them, and records why.
    allowed = dataclasses.replace(ws, allow_incomplete=True)
    config = TrainConfig.model_validate({"train_data": "synthetic/val", "model": MODEL, "loss": "seflow", "epochs": 1,
                                         "effective_batch_size": 1, "batch_size_per_device": 1, "log_every_steps": 1})
    run = train(config, allowed, RunOptions(device="cpu", workers=0))
    assert run.status == "complete", run.failed
    assert run.manifest.items["model"].details["steps"] == 5  # the long log's 5 pairs, not the 12 of all three logs
    assert run.manifest.items["model"].details["incomplete_inputs"] == [f"pseudolabel {result.artifact_id}: failed"]
    # Nothing integrated (a range no point has): no dynamic point, no cluster, and a complete artifact.
    empty = pseudolabel(PseudolabelConfig(data="synthetic/val", dufomap=DufomapSettings(min_range_m=0.0, max_range_m=0.5),
                                          min_sweeps=2), ws)
    assert empty.processed and "long" in empty.processed
    for values in _pair_labels(empty.artifact_path).values():
        assert not values["pc0_dynamic"].any() and not values["pc1_cluster"].any()


def test_clusters_of_few_points_and_of_two_blobs() -> None:
    settings = ClusterSettings()
    assert cluster_ids(np.array([[1.0, 2.0, 3.0]]), settings).tolist() == [0]  # one point: no cluster, no error
    assert not cluster_ids(np.random.default_rng(0).normal(size=(19, 3)), settings).any()
    rng = np.random.default_rng(1)
    blobs = np.concatenate([rng.normal(0, 0.3, (40, 3)), rng.normal(10, 0.3, (40, 3))])
    ids = cluster_ids(blobs, settings)
    assert set(ids[:40]) == {ids[0]} and set(ids[40:]) == {ids[40]} and ids[0] != ids[40] and min(ids) >= 1


def test_the_stage_runs_as_a_slurm_array_over_log_shards(workspace: Workspace, own_tmpdir: Path) -> None:  # a dry run's scripts
    from deflow_pipeline.slurm import SlurmConfig, submit

    resources = SlurmConfig.model_validate({"pseudolabel": {"time": "01:00:00"}})
    planned = submit("pseudolabel", PseudolabelConfig(data="self/train", min_sweeps=3), resources, workspace, dry_run=True)  # not made yet
    assert planned.dry_run and not planned.distributed
    script = "\n".join(path.read_text() for path in planned.scripts)
    assert "pseudolabel" in script and "--shard" in script and "--jobs" in script
