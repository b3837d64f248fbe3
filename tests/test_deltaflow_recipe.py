"""DeltaFlow's training as the authors train it: their clipping rule, which loss each recipe uses, which windows an
epoch draws, and the recipes themselves (initialisation and the head's BatchNorm: tests/test_deltaflow.py; the
schedule and augmentation: tests/test_recipe.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from deflow_pipeline.errors import ConfigError
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.specs import TrainConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import train
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
DELTAFLOW = {"name": "deltaflow", "num_frames": 5, "voxel_size_m": 1.0, "backbone": "minkunet-1layer",
             "point_cloud_range_m": [-16.0, -16.0, -8.0, 16.0, 16.0, 8.0], "head_norm": "pooled"}


def _config(**settings: object) -> TrainConfig:
    return TrainConfig(**{"train_data": "mini/train", "model": DELTAFLOW, **settings})  # type: ignore[arg-type]


def test_the_authors_clip_follows_the_windows_per_device() -> None:
    """Their 5.0 bounds the gradient of each GPU's window sum: 5.0 / windows per device on the mean loss."""
    leaderboard = _config(grad_clip_sum_norm=5.0, batch_size_per_device=2, effective_batch_size=20)
    their_demo = _config(grad_clip_sum_norm=5.0, batch_size_per_device=4, effective_batch_size=4)
    assert leaderboard.clip_norm_of_mean == 2.5 and their_demo.clip_norm_of_mean == 1.25
    assert _config(grad_clip_norm=0.5).clip_norm_of_mean == 0.5 and _config().clip_norm_of_mean == 0.3125
    with pytest.raises(ValueError, match="grad_clip_sum_norm .* or grad_clip_norm"):
        _config(grad_clip_sum_norm=5.0, grad_clip_norm=0.3125)
    # A config without the rule keeps its id; with it, the bound in use is the rule's (the unread default is not hashed).
    assert "grad_clip_sum_norm" not in _config().identity()
    assert "grad_clip_norm" not in leaderboard.identity() and leaderboard.identity()["grad_clip_sum_norm"] == 5.0


def test_the_recipes_are_the_authors_and_offer_both_losses() -> None:
    """pipelines/deltaflow.yaml: the leaderboard run (DeFlow's loss, as their command; xavier, per-sample head, the clip
    rule, their augmentation and schedule). The demo: DeltaFlow's own loss (their DeltaFlow demo's); either loss is a
    --set away from each."""
    leaderboard = TrainConfig.load(REPO / "pipelines" / "deltaflow.yaml")
    assert leaderboard.loss == "deflow" and leaderboard.weight_init == "xavier_uniform"
    assert leaderboard.model.head_norm == "per_sample" and leaderboard.clip_norm_of_mean == 2.5  # type: ignore[union-attr]
    assert leaderboard.schedule.kind == "warmup_cosine" and leaderboard.schedule.warmup_epochs == 2 and leaderboard.learning_rate == 2e-4
    augment = leaderboard.augment
    assert (augment.height_p, augment.height_range_m, augment.flip_p, augment.jitter_sigma_m, augment.jitter_clip_m) == (
        0.8, (-0.5, 2.0), 0.2, 0.01, 0.05)
    demo = TrainConfig.load(REPO / "pipelines" / "deltaflow-demo.yaml")
    assert demo.loss == "deltaflow" and demo.clip_norm_of_mean == 5.0 / demo.batch_size_per_device
    for path, other in (("deltaflow.yaml", "deltaflow"), ("deltaflow-demo.yaml", "deflow")):
        assert TrainConfig.load(REPO / "pipelines" / path, settings=[f"loss={other}"]).loss == other
        assert f"loss={other}" in (REPO / "pipelines" / path).read_text()  # the file says how to take the other


def test_padded_windows_need_history_to_pad() -> None:
    with pytest.raises(ValueError, match="padded pads the history of windows of more than 2 frames"):
        _config(model={**DELTAFLOW, "num_frames": 2}, train_windows="padded")
    assert "train_windows" not in _config().identity() and _config(train_windows="padded").identity()["train_windows"] == "padded"


@pytest.fixture(scope="module")
def mini(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """2 train logs of 6 sweeps: 10 pairs, 2 whole 5-frame windows a log."""
    folder = tmp_path_factory.mktemp("windows")
    manifest = folder / "data_manifest.yaml"
    generator = {"seed": 12, "logs": {"train": 2}, "sweeps_per_log": 6, "num_structures": 6, "lidar": {"azimuth_steps": 240, "num_beams": 32}}
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": generator}}}))
    workspace = Workspace.at(Store(folder / "store"), manifest)
    assert synth("mini", workspace).status == "complete"
    assert preprocess(PreprocessConfig(dataset="mini", split="train"), workspace).status == "complete"
    return workspace


def test_an_epoch_draws_whole_windows_or_every_pair_with_its_history_padded(mini: Workspace) -> None:
    """whole (the authors' rule): the 4 windows whose history is in the log; padded: all 10 pairs, as evaluation reads
    them (at a log's start the history repeats its first sweep)."""
    settings = {"epochs": 1, "effective_batch_size": 2, "batch_size_per_device": 1, "learning_rate": 1e-3, "weight_init": "pytorch"}
    whole = train(_config(**settings), mini, RunOptions(device="cpu", workers=0))
    padded = train(_config(**settings, train_windows="padded"), mini, RunOptions(device="cpu", workers=0))
    assert whole.status == padded.status == "complete"
    assert whole.details["steps"] == 4 // 2 and padded.details["steps"] == 10 // 2
    assert whole.artifact_id != padded.artifact_id


def test_setting_both_clips_in_a_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "both.yaml"
    path.write_text(yaml.safe_dump({"train": {"train_data": "mini/train", "model": DELTAFLOW, "grad_clip_sum_norm": 5.0,
                                              "grad_clip_norm": 1.0}}))
    with pytest.raises(ConfigError, match=f"{path}.*grad_clip_sum_norm"):
        TrainConfig.load(path)
