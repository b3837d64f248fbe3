"""Non-finite numbers and unsound settings: refused in configs, never written into a checkpoint, skipped or failing in training, refused in predictions; an eval is complete only with its report.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback (the helpers and fixtures they share are in conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import (
    CPU,
    TINY_TRAIN,
    mini_workspace,
)

from deflow_pipeline.cli import main
from deflow_pipeline.config import read_yaml_mapping
from deflow_pipeline.errors import ConfigError, InputError, PipelineError
from deflow_pipeline.inference.api import predict
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.specs import EvalConfig, InferConfig, TrainConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.train import train
from deflow_pipeline.store import file_sha256
from deflow_pipeline.workspace import Workspace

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


def test_predict_names_a_history_of_the_wrong_form_and_complex_numbers() -> None:
    """Issue 45, item 14: 3-tuples, a generator, a dict, a bare pair as `history` failed deep inside; complex arrays were
    cast to their real part; a history frame's motion was judged by one sweep's bound and named `ego1_SE3_ego0`."""
    from deflow_pipeline.inference.api import _rigid_transform

    points = np.random.default_rng(3).uniform(-20, 20, (50, 3))
    for history, said in (([(points, np.eye(4), 1)], "history[0] is a 3-tuple"), ((p for p in [(points, np.eye(4))]), "got a generator"),
                          ({"a": (points, np.eye(4))}, "got a dict"), ((points, np.eye(4)), "history[0] is a ndarray")):
        with pytest.raises(InputError, match="a list of \\(points \\(M, 3\\), ego1_SE3_egok \\(4, 4\\)\\) pairs") as caught:
            predict(points, points, history=history, checkpoint="ego-motion")  # type: ignore[arg-type]
        assert said in str(caught.value) and str(caught.value).startswith("history: ")
    with pytest.raises(InputError, match="pc0: expected an \\(N, 3\\) array"):
        predict(points.astype(np.complex128), points, checkpoint="ego-motion")
    with pytest.raises(InputError, match="ego1_SE3_ego0: holds complex numbers"):
        predict(points, points, np.eye(4, dtype=np.complex128), checkpoint="ego-motion")
    three_sweeps = np.eye(4)
    three_sweeps[0, 3] = 120.0  # 40 m a sweep: too far for one sweep, not for three
    with pytest.raises(InputError, match="ego1_SE3_ego0: moves the ego vehicle by 120 m between two sweeps"):
        _rigid_transform(three_sweeps)
    assert _rigid_transform(three_sweeps, "history[1]", 3)[0, 3] == 120.0
    with pytest.raises(InputError, match="history\\[1\\]: has NaN"):
        _rigid_transform(np.full((4, 4), np.nan), "history[1]", 3)
