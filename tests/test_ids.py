"""Artifact ids: one resolution per stage (``references.RESOLVE``), pinned to the values they had, and found without
torch: a checkpoint's header is read as torch reads it, without its tensors and without running code."""

from __future__ import annotations

import io
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import pytest
import torch
from conftest import REPO

from deflow_pipeline.contracts.checkpoint_header import read_checkpoint_header
from deflow_pipeline.errors import InputError
from deflow_pipeline.model.checkpoints import make_checkpoint, read_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.references import RESOLVE, describe_predictor
from deflow_pipeline.specs import EvalConfig, InferConfig, PreprocessConfig, SynthRequest, TrainConfig
from deflow_pipeline.stages import STAGES, artifact_spec, get_stage
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

PINNED = json.loads((REPO / "tests" / "pinned_ids.json").read_text())


def _excerpt_configs() -> dict[str, tuple[str, object]]:
    demo = TrainConfig.load(REPO / "pipelines" / "demo.yaml")
    return {
        "synth demo": ("synth", SynthRequest(dataset="demo")),
        "preprocess av2-sample/val": ("preprocess", PreprocessConfig(dataset="av2-sample", split="val")),
        "preprocess av2-sample/test": ("preprocess", PreprocessConfig(dataset="av2-sample", split="test")),
        "train pipelines/demo.yaml on av2-sample/val": ("train", TrainConfig.model_validate(
            {**demo.to_dict(), "train_data": "av2-sample/val", "val_data": "av2-sample/val"})),
        "infer ego-motion av2-sample/val": ("infer", InferConfig(data="av2-sample/val", checkpoint="ego-motion")),
        "eval ego-motion av2-sample/val": ("eval", EvalConfig(data="av2-sample/val", runs=[], subset="all")),
    }


def test_the_excerpts_artifact_ids_are_pinned(excerpt_store: Path) -> None:
    workspace = Workspace.at(Store(excerpt_store), REPO / "data_manifest.yaml")
    made = {name: artifact_spec(stage, config, workspace).artifact_id for name, (stage, config) in _excerpt_configs().items()}
    assert made == PINNED["excerpt"], "an id moved: if that is meant, say why in docs/decisions.md and update tests/pinned_ids.json"


def test_every_stage_has_one_resolution_the_registry_and_the_stages_ask() -> None:
    assert {name: entry.resolve for name, entry in STAGES.items()} == RESOLVE
    # No stage implementation resolves a reference or computes an id of its own: each opens what its request holds.
    for name in STAGES:
        assert get_stage(name).resolve is RESOLVE[name], name  # the stage's resolution is the registry's function
        source = (REPO / "src" / "deflow_pipeline" / "stages" / f"{name}.py").read_text()
        for call in ("resolve_data(", "describe_predictor(", "resolve_checkpoint(", "_spec(config"):
            assert call not in source, (name, call)


def test_an_evaluation_resolves_its_references_once(excerpt_store: Path, checkpoint: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """One resolution per command: the checkpoint an eval names (and infers with first) is hashed once, the data's
    records read once, with no cache to make repetition cheap."""
    from deflow_pipeline import references
    from deflow_pipeline.kernel import RunOptions
    from deflow_pipeline.stages import evaluate

    hashed: list[Path] = []
    checked: list[Path] = []
    original_hash, original_check = references.file_sha256, references.checked_input
    monkeypatch.setattr(references, "file_sha256", lambda path: hashed.append(Path(path)) or original_hash(path))
    monkeypatch.setattr(references, "checked_input", lambda path, *args: checked.append(Path(path)) or original_check(path, *args))
    shutil.copytree(excerpt_store, tmp_path / "store")  # the shared store stays as it is
    workspace = Workspace.at(Store(tmp_path / "store"), REPO / "data_manifest.yaml")
    run = evaluate(EvalConfig(data="av2-sample/val", runs=[str(checkpoint)], subset="all", bev_pairs=0), workspace,
                   RunOptions(device="cpu"))
    assert run.status == "complete", run.failed
    assert hashed.count(checkpoint) == 1 and len(checked) == 1, (hashed, checked)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One of our checkpoints as training writes it: weights, and the training state (optimizer, RNG states)."""
    torch.manual_seed(0)
    model = SceneFlowModel(ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    optimizer = torch.optim.Adam(model.parameters())
    path = tmp_path_factory.mktemp("checkpoint") / "last.pt"
    save_checkpoint(path, make_checkpoint(model, source={"kind": "train", "artifact_id": "0" * 16}, training={
        "optimizer": optimizer.state_dict(), "step": 3, "torch_rng": torch.get_rng_state()}))
    return path


def test_a_checkpoints_header_is_what_torch_reads_and_the_predictor_identity_is_the_loaded_ones(checkpoint: Path) -> None:
    header, payload = read_checkpoint_header(checkpoint), read_checkpoint(checkpoint)
    assert header.model_config == payload["model_config"] and header.points_frame == payload["points_frame"] == "ego"
    assert header.source == payload["source"]
    from deflow_pipeline.inference.predictor import resolve_predictor

    assert describe_predictor(str(checkpoint)).identity == resolve_predictor(str(checkpoint)).identity


def test_a_header_that_would_run_code_or_is_no_checkpoint_is_one_line(checkpoint: Path, tmp_path: Path) -> None:
    with zipfile.ZipFile(checkpoint) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    (pickled,) = [name for name in members if name.endswith("/data.pkl")]

    class Runs:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("ran",))

    crafted = tmp_path / "crafted.pt"
    with zipfile.ZipFile(crafted, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, pickle.dumps({"format": "deflow-pipeline-checkpoint", "x": Runs()}) if name == pickled else data)
    with pytest.raises(InputError, match="crafted.pt: not a checkpoint this project reads: it holds objects beyond"):
        read_checkpoint_header(crafted)
    (tmp_path / "text.pt").write_text("not a zip")
    with pytest.raises(InputError, match="text.pt: not a readable checkpoint"):
        read_checkpoint_header(tmp_path / "text.pt")
    buffer = io.BytesIO()
    torch.save({"state_dict": {}}, buffer)
    (tmp_path / "theirs.pt").write_bytes(buffer.getvalue())
    with pytest.raises(InputError, match="theirs.pt: not a deflow-pipeline checkpoint"):
        read_checkpoint_header(tmp_path / "theirs.pt")


def test_an_evaluations_id_is_the_same_whatever_order_its_runs_are_named_in(excerpt_store: Path, checkpoint: Path,
                                                                              tmp_path: Path) -> None:
    """Named in another order, the same runs are the same evaluation: no second id, no work redone."""
    torch.manual_seed(1)
    other = tmp_path / "other.pt"
    model = SceneFlowModel(ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    save_checkpoint(other, make_checkpoint(model, source={"kind": "train", "artifact_id": "1" * 16}))
    workspace = Workspace.at(Store(excerpt_store), REPO / "data_manifest.yaml")

    def eval_id(*runs: Path) -> str:
        return artifact_spec("eval", EvalConfig(data="av2-sample/val", runs=[str(run) for run in runs], subset="all"),
                             workspace).artifact_id

    assert eval_id(checkpoint, other) == eval_id(other, checkpoint)
    assert len({eval_id(checkpoint, other), eval_id(checkpoint), eval_id(other)}) == 3  # the runs themselves still count
