"""One line that names the file, never a traceback: damaged files, bad checkpoints, configs and arguments.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback (the helpers and fixtures they share are in conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml
from click.testing import CliRunner
from conftest import (
    CONFIG,
    CPU,
    TINY_TRAIN,
    keep_time,
    mini_workspace,
)

from deflow_pipeline.cli import main
from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.inference.api import predict
from deflow_pipeline.model.checkpoints import make_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.references import train_artifact_id
from deflow_pipeline.specs import TrainConfig
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.stages.train import train
from deflow_pipeline.workspace import Workspace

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
