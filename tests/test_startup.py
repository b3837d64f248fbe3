"""The command line starts without torch, av2, h5py or pandas for everything that runs no stage: help, status,
listings and every dry run: an artifact id needs no model (a checkpoint's header is read without torch)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from deflow_pipeline.references import train_artifact_id
from deflow_pipeline.stages import artifact_spec
from deflow_pipeline.stages.train import TrainConfig
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

HEAVY = ("torch", "av2", "h5py", "pandas", "scipy", "kornia", "matplotlib")
#: Run one command in a fresh interpreter; print its exit code, output and the heavy modules it loaded.
PROBE = """
import json, sys
from click.testing import CliRunner
from deflow_pipeline.cli import main
result = CliRunner().invoke(main, sys.argv[1:])
print(json.dumps({"code": result.exit_code, "output": result.output,
                  "loaded": sorted(name for name in %r if name in sys.modules)}))
""" % (HEAVY,)


def _probe(*args: str) -> dict[str, object]:
    done = subprocess.run([sys.executable, "-c", PROBE, *args], cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def store(excerpt_store: Path) -> Path:
    return excerpt_store


def test_importing_the_settings_and_the_command_line_loads_no_heavy_library() -> None:
    code = ("import sys, deflow_pipeline.cli, deflow_pipeline.specs, deflow_pipeline.model.config, deflow_pipeline.settings.training, "
            "deflow_pipeline.settings.formats, deflow_pipeline.settings.pseudolabels, deflow_pipeline.stages; "
            f"print(sorted(n for n in {HEAVY!r} if n in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_help_status_listings_and_dry_runs_start_without_heavy_libraries(store: Path, tmp_path: Path) -> None:
    workspace = Workspace.at(Store(store), REPO / "data_manifest.yaml")
    config = TrainConfig(train_data="av2-sample/val", epochs=1, model={"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0]})
    expected = train_artifact_id(config, workspace)
    assert artifact_spec("train", config, workspace).artifact_id == expected  # the stage and its declaration agree
    pipeline = tmp_path / "train.yaml"
    pipeline.write_text(json.dumps({"train": config.to_dict()}))
    commands = {
        "help": ["--help"],
        "train help": ["train", "--help"],
        "status": ["--store", str(store), "status"],
        "artifacts": ["--store", str(store), "artifacts"],
        "preprocess dry run": ["--store", str(store), "preprocess", "--dataset", "av2-sample", "--split", "val", "--dry-run"],
        "train dry run": ["--store", str(store), "train", "--config", str(pipeline), "--dry-run"],
    }
    for name, args in commands.items():
        result = _probe(*args)
        assert result["code"] == 0, (name, result["output"])
        assert result["loaded"] == [], (name, result["loaded"])
    assert expected in _probe(*commands["train dry run"])["output"]
    assert "preprocess" in _probe(*commands["artifacts"])["output"]


def test_dry_runs_that_name_a_checkpoint_start_without_heavy_libraries(store: Path, tmp_path: Path) -> None:
    import torch

    from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
    from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
    from deflow_pipeline.specs import EvalConfig, InferConfig

    model = {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0]}
    torch.manual_seed(0)
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, make_checkpoint(SceneFlowModel(ModelConfig.model_validate(model))))
    workspace = Workspace.at(Store(store), REPO / "data_manifest.yaml")
    fine_tune = TrainConfig(train_data="av2-sample/val", epochs=1, model=model, init_from=str(checkpoint))
    (tmp_path / "tune.yaml").write_text(json.dumps({"train": fine_tune.to_dict()}))
    expected = {
        "infer": (["infer", "--data", "av2-sample/val", "--checkpoint", str(checkpoint)],
                  artifact_spec("infer", InferConfig(data="av2-sample/val", checkpoint=str(checkpoint)), workspace)),
        "eval": (["eval", "--data", "av2-sample/val", "--checkpoint", str(checkpoint)],
                 artifact_spec("eval", EvalConfig(data="av2-sample/val", runs=[str(checkpoint)]), workspace)),
        "fine-tuning train": (["train", "--config", str(tmp_path / "tune.yaml")], artifact_spec("train", fine_tune, workspace)),
    }
    for name, (args, spec) in expected.items():
        result = _probe("--store", str(store), *args, "--dry-run")
        assert result["code"] == 0, (name, result["output"])
        assert result["loaded"] == [], (name, result["loaded"])
        assert spec.artifact_id in str(result["output"]), (name, result["output"])
