"""The authors' training recipe: initialisation, clipping scale, invalid points, schedules, augmentation,
and fine-tuning from a checkpoint (the overfit check: tests/test_training_outcomes.py)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch
import yaml

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.metrics.selection import best_validation, improves
from deflow_pipeline.model.decoders import ConvGRU
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.model.init import initialize_weights
from deflow_pipeline.model.losses import loss_targets
from deflow_pipeline.references import resolve_data, train_artifact_id
from deflow_pipeline.settings.training import BUCKETED_METRIC, ScheduleConfig
from deflow_pipeline.stages import artifact_spec, evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store
from deflow_pipeline.training.augment import AugmentConfig, augment_batch
from deflow_pipeline.training.schedule import learning_rate_at
from deflow_pipeline.workspace import Workspace

CPU = RunOptions(device="cpu", workers=0)
SMALL_MODEL = {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2}
GENERATORS = {
    # 8 train pairs, 4 val pairs
    "mini": {"seed": 11, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 5, "num_structures": 6,
             "lidar": {"azimuth_steps": 240, "num_beams": 32}},
    # a world where nothing moves (parked cars only): the 2024 metric is undefined on it
    "still": {"seed": 5, "logs": {"val": 1}, "sweeps_per_log": 3, "num_structures": 6, "num_moving_agents": 0,
              "num_parked_vehicles": 6, "lidar": {"azimuth_steps": 240, "num_beams": 32}},
}  # fmt: skip


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    folder = tmp_path_factory.mktemp("recipe")
    manifest = folder / "data_manifest.yaml"
    datasets = {name: {"kind": "synthetic", "generator": generator} for name, generator in GENERATORS.items()}
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": datasets}))
    workspace = Workspace.at(Store(folder / "store"), manifest)
    for name, generator in GENERATORS.items():
        assert synth(name, workspace).status == "complete"
        for split in generator["logs"]:
            assert preprocess(PreprocessConfig(dataset=name, split=split), workspace).status == "complete"
    return workspace


def _config(**settings: object) -> TrainConfig:
    base = {"train_data": "mini/train", "val_data": "mini/val", "model": SMALL_MODEL, "learning_rate": 1e-3, "epochs": 1,
            "effective_batch_size": 2, "batch_size_per_device": 1, "log_every_steps": 1, "val_subset": "all"}
    return TrainConfig(**{**base, **settings})  # type: ignore[arg-type]


def test_the_authors_initialisation_spares_only_the_gru_gates() -> None:
    torch.manual_seed(0)
    model = initialize_weights(SceneFlowModel(ModelConfig(**SMALL_MODEL)), "xavier_uniform")  # type: ignore[arg-type]
    gates = {id(m) for m in model.modules() if isinstance(m, ConvGRU) for m in m.children()}
    checked = 0
    for module in model.modules():
        if not isinstance(module, (torch.nn.Conv2d, torch.nn.Linear)):
            continue
        fan_in, fan_out = torch.nn.init._calculate_fan_in_and_fan_out(module.weight)
        xavier_bound = math.sqrt(6.0 / (fan_in + fan_out))
        if id(module) in gates:  # PyTorch's default: kaiming-uniform(a=√5), bound 1/√fan_in, and a non-zero bias
            assert module.weight.abs().max() <= 1 / math.sqrt(fan_in) + 1e-7 and module.bias.abs().max() > 0
        else:
            assert module.weight.abs().max() <= xavier_bound + 1e-7
            assert module.weight.abs().max() > 0.9 * xavier_bound  # drawn over the whole xavier range
            assert module.bias is None or torch.count_nonzero(module.bias) == 0
            checked += 1
    assert checked > 30 and len(gates) == 3
    untouched = SceneFlowModel(ModelConfig(**SMALL_MODEL))  # type: ignore[arg-type]
    assert initialize_weights(untouched, "pytorch") is untouched


def test_schedules_follow_the_epoch_and_a_constant_rate_is_the_default() -> None:
    assert all(learning_rate_at(step, 10, 20, 2e-4, ScheduleConfig()) == 2e-4 for step in range(200))
    # The authors' WarmupCosLR at their DeltaFlow recipe: 2 warm-up epochs of 20, a floor of a tenth.
    cosine = ScheduleConfig(kind="warmup_cosine", warmup_epochs=2, min_ratio=0.1)
    rates = [learning_rate_at(epoch * 10, 10, 20, 1.0, cosine) for epoch in range(20)]
    assert rates[:3] == [0.5, 1.0, 1.0]  # lr·(e+1)/2, then the cosine's start (ours were 0.5, 0.75 before)
    assert rates[11] == pytest.approx(0.55) and rates[19] == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 17 / 18)))
    assert all(a >= b for a, b in zip(rates[2:], rates[3:]))  # then it only decays
    within = [learning_rate_at(step, 10, 20, 1.0, cosine) for step in range(30, 40)]
    assert within == [rates[3]] * 10  # per epoch, as theirs
    step = ScheduleConfig(kind="step", step_epochs=3, gamma=0.5)
    assert [learning_rate_at(e * 10, 10, 9, 1.0, step) for e in range(9)] == [1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25]


def test_schedule_augmentation_and_init_enter_the_train_id_only_when_used(workspace: Workspace, tmp_path: Path) -> None:
    plain = artifact_spec("train", _config(), workspace).artifact_id
    assert artifact_spec("train", _config(schedule={"kind": "constant", "gamma": 0.5}), workspace).artifact_id == plain
    assert artifact_spec("train", _config(augment={"height_range_m": [0.0, 2.0]}), workspace).artifact_id == plain  # all p 0
    assert artifact_spec("train", _config(schedule={"kind": "step"}), workspace).artifact_id != plain
    assert artifact_spec("train", _config(augment={"flip_p": 0.2}), workspace).artifact_id != plain
    # init_from: by content. The same checkpoint at another path gives the same id; other weights another.
    first, second = tmp_path / "a.pt", tmp_path / "b.pt"
    from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(first, make_checkpoint(SceneFlowModel(ModelConfig(**SMALL_MODEL))))  # type: ignore[arg-type]
    shutil.copy(first, tmp_path / "copy.pt")
    torch.manual_seed(1)
    save_checkpoint(second, make_checkpoint(SceneFlowModel(ModelConfig(**SMALL_MODEL))))  # type: ignore[arg-type]
    tuned = artifact_spec("train", _config(init_from=str(first)), workspace).artifact_id
    assert tuned != plain
    assert artifact_spec("train", _config(init_from=str(tmp_path / "copy.pt")), workspace).artifact_id == tuned
    assert train_artifact_id(_config(init_from=str(first)), workspace) == tuned  # what `--checkpoint FILE.yaml` resolves
    assert artifact_spec("train", _config(init_from=str(second)), workspace).artifact_id not in (plain, tuned)
    with pytest.raises(ConfigError, match=r"model.gru_iterations 4 \(checkpoint: 2\)"):
        artifact_spec("train", _config(init_from=str(first), model={**SMALL_MODEL, "gru_iterations": 4}), workspace)
    with pytest.raises(ConfigError, match="the ego-motion baseline has no weights"):
        artifact_spec("train", _config(init_from="ego-motion"), workspace)


@pytest.mark.slow
def test_invalid_points_enter_the_loss_with_the_ego_motion_as_the_authors_do(workspace: Workspace) -> None:
    # mini/val: 4 pairs, 5 points of a mover that leaves the scene (no track at t1), 36 m away
    wide = {**SMALL_MODEL, "point_cloud_range_m": [-38.4, -38.4, -3.0, 38.4, 38.4, 3.0]}
    settings = {"train_data": "mini/val", "val_data": None, "model": wide, "effective_batch_size": 4, "batch_size_per_device": 4,
                "max_steps": 1, "loss": "fastflow3d"}
    dataset = PairDataset(workspace.store.root / "preprocess" / resolve_data(_config(**settings).train_data, workspace).id)
    batch = collate_pairs([dataset[k] for k in range(len(dataset))])
    assert batch.labels is not None
    invalid = ~batch.labels.is_valid
    assert invalid.sum() > 0 and batch.pc0[invalid].abs().max() < 38.4  # inside the model's grid
    in_range = torch.ones_like(invalid)
    in_range[:5] = False
    target, use = loss_targets(in_range, batch.labels.flow_residual_m, batch.labels.is_valid, "zero_residual")
    assert torch.equal(use, in_range) and torch.count_nonzero(target[invalid]) == 0
    torch.testing.assert_close(target[~invalid], batch.labels.flow_residual_m[~invalid], rtol=0, atol=0)
    target, use = loss_targets(in_range, batch.labels.flow_residual_m, batch.labels.is_valid, "exclude")
    assert torch.equal(use, in_range & batch.labels.is_valid) and target is batch.labels.flow_residual_m
    # Through the trainer: the first step's loss (same weights, same pairs) moves with the setting. CPU training is
    # deterministic here, so were the setting ignored the two losses would be equal to the last bit.
    losses = {}
    for setting in ("zero_residual", "exclude"):
        run = train(_config(**settings, invalid_points=setting), workspace, CPU)
        losses[setting] = next(row["loss"] for row in read_metrics(run.artifact_path) if row["kind"] == "train")
    assert losses["zero_residual"] != losses["exclude"], losses


def test_augmentation_keeps_each_label_on_its_point_and_is_reproducible(workspace: Workspace) -> None:
    dataset = PairDataset(workspace.store.root / "preprocess" / resolve_data(_config().train_data, workspace).id)
    batch = collate_pairs([dataset[0], dataset[1]])
    assert batch.labels is not None
    assert augment_batch(batch, AugmentConfig(), 0, 0, 0) is batch  # off: the very same batch
    config = AugmentConfig(height_p=1.0, flip_p=0.5)
    seen_flips = set()
    for step in range(8):
        moved = augment_batch(batch, config, 0, step, 0)
        again = augment_batch(batch, config, 0, step, 0)
        assert torch.equal(moved.pc0, again.pc0) and torch.equal(moved.labels.flow_residual_m, again.labels.flow_residual_m)  # type: ignore[union-attr]
        for b in range(batch.batch_size):
            mine0, mine1 = batch.pc0_batch == b, batch.pc1_batch == b
            sign = torch.sign(moved.labels.flow_residual_m[mine0][:, :2] * batch.labels.flow_residual_m[mine0][:, :2]).mode(dim=0).values  # type: ignore[index]
            seen_flips.add(tuple(sign.tolist()))
            # pc0 + flow (where each point goes) moves exactly as pc0 and pc1 do: the label stays on its point
            target, target_moved = batch.pc0[mine0] + batch.labels.flow_residual_m[mine0], moved.pc0[mine0] + moved.labels.flow_residual_m[mine0]  # type: ignore[index]
            z_shift = moved.pc1[mine1][0, 2] - batch.pc1[mine1][0, 2]
            expected = target * torch.tensor([sign[0], sign[1], 1.0]) + torch.tensor([0.0, 0.0, float(z_shift)])
            torch.testing.assert_close(target_moved, expected, atol=1e-5, rtol=0)
            assert -0.5 - 1e-6 <= float(z_shift) <= 2.0 + 1e-6 and float(z_shift) != 0
    assert len(seen_flips) >= 3  # both axes are flipped, separately
    jittered = augment_batch(batch, AugmentConfig(jitter_sigma_m=0.01), 0, 0, 0)
    noise = (jittered.pc0 - batch.pc0).numpy()
    assert 0.008 < noise.std() < 0.012 and torch.equal(jittered.labels.flow_residual_m, batch.labels.flow_residual_m)  # type: ignore[arg-type]
    # The authors clip each component at ±0.05 m: at σ = clip a third of the draws are cut to the bound (1e-5: float32's
    # spacing at the tens of metres the points lie at, where the noise is read back as a difference).
    clipped = (augment_batch(batch, AugmentConfig(jitter_sigma_m=0.05), 0, 0, 0).pc0 - batch.pc0).abs()
    assert float(clipped.max()) <= 0.05 + 1e-5 and 0.25 < float((clipped > 0.05 - 1e-5).float().mean()) < 0.4
    # Their height range is [-0.5, 2.0] m: the shifts drawn over many pairs span it, up more often than down.
    shifts = [float(augment_batch(batch, AugmentConfig(height_p=1.0), 0, step, 0).pc1[0, 2] - batch.pc1[0, 2]) for step in range(64)]
    assert -0.5 - 1e-6 <= min(shifts) < 0 < 1.5 < max(shifts) <= 2.0 + 1e-6 and sum(s > 0 for s in shifts) > 40
    with pytest.raises(ValueError, match="low < high"):
        AugmentConfig(height_range_m=(1.0, -1.0))


@pytest.mark.slow
def test_fine_tuning_starts_from_the_checkpoint_and_its_step_0_validation_equals_eval(workspace: Workspace) -> None:
    base = train(_config(), workspace, CPU)
    assert base.status == "complete"
    checkpoint = base.artifact_path / "checkpoints" / "last.pt"
    tuned = train(_config(init_from=str(checkpoint), max_steps=1, val_batch_size=1), workspace, CPU)
    assert tuned.status == "complete" and tuned.artifact_id != base.artifact_id
    rows = [row for row in read_metrics(tuned.artifact_path) if row["kind"] == "val"]
    assert [row["step"] for row in rows] == [0, 1]
    result = evaluate(EvalConfig(data="mini/val", subset="all", runs=[str(checkpoint)], bev_pairs=0), workspace, CPU)
    assert result.status == "complete"
    evaluated = next(run for run in result.details["summary"].runs if run.name != "ego-motion")
    # The same weights and points; validation runs its model in batches of val_batch_size (1 here) as eval does,
    # so the figures agree to float rounding of the summed errors.
    for name, value in evaluated.official.items():
        assert rows[0][name] == pytest.approx(value, rel=1e-6, abs=1e-9, nan_ok=True), name
    assert rows[0][BUCKETED_METRIC] == pytest.approx(evaluated.bucketed.mean_dynamic_normalized_epe, rel=1e-6)

    # `curves` draws the fine-tune on from its parent's step (it once started at 0 over its parent's steps), and
    # tells the two runs apart by their ids; a constant learning rate gets no panel of its own.
    import matplotlib.image

    from deflow_pipeline.evaluation.curves import curves_table, run_curves, write_curves
    from deflow_pipeline.evaluation.figures import CurveLayout
    from deflow_pipeline.model.checkpoints import read_checkpoint

    parent_step = read_checkpoint(checkpoint)["training"]["step"]
    runs = run_curves([base.artifact_id[:6], tuned.artifact_id[:6]], workspace.store)
    assert [run.curve.start_step for run in runs] == [0, parent_step]
    assert runs[0].curve.name != runs[1].curve.name
    table = curves_table(runs)
    tuned_rows = table[table["train_artifact"] == tuned.artifact_id]
    assert list(tuned_rows[tuned_rows["kind"] == "val"]["step"]) == [parent_step, parent_step + 1]
    assert f"fine-tuned from step {parent_step}" in runs[1].summary()
    figure, csv = write_curves(runs, workspace.store.root / "curves.png", workspace.store.root / "curves.csv")
    height, width = matplotlib.image.imread(figure).shape[:2]
    titles = CurveLayout.of([run.curve for run in runs]).titles()  # the rate is constant here: no panel of its own
    assert [title.split(";")[0] for title in titles] == ["Training loss", "Validation (av2 metrics)", f"best.pt chosen by {BUCKETED_METRIC}"]
    assert "throughout" in titles[1] and 2.5 * height < width < 3.9 * height and len(pd.read_csv(csv)) == len(table)


def test_train_init_from_on_the_command_line_is_the_config_key(workspace: Workspace, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from deflow_pipeline.cli import main
    from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint

    checkpoint = tmp_path / "start.pt"
    save_checkpoint(checkpoint, make_checkpoint(SceneFlowModel(ModelConfig(**SMALL_MODEL))))  # type: ignore[arg-type]
    pipeline = tmp_path / "pipeline.yaml"
    pipeline.write_text(yaml.safe_dump({"train": _config().to_dict()}))
    prefix = ["--store", str(workspace.store.root), "--data-manifest", str(workspace.data_manifest), "train", "--config", str(pipeline)]
    result = CliRunner().invoke(main, [*prefix, "--init-from", str(checkpoint), "--dry-run"])
    assert result.exit_code == 0, result.output
    expected = artifact_spec("train", _config(init_from=str(checkpoint)), workspace).artifact_id
    assert f"init_from: {checkpoint}" in result.output and f"train artifact {expected}" in result.output
    missing = CliRunner().invoke(main, [*prefix, "--init-from", str(tmp_path / "none.pt"), "--dry-run"])
    assert missing.exit_code == 2 and "none.pt" in missing.output and "Traceback" not in missing.output


@pytest.mark.slow  # trains
def test_best_pt_exists_when_the_best_metric_is_undefined_on_the_validation_split(workspace: Workspace) -> None:
    run = train(_config(val_data="still/val", max_steps=2, val_every_steps=1), workspace, CPU)
    assert run.status == "complete"
    rows = [row for row in read_metrics(run.artifact_path) if row["kind"] == "val"]
    assert len(rows) == 2 and all(row[BUCKETED_METRIC] is None or math.isnan(row[BUCKETED_METRIC]) for row in rows)
    # the split is scored, only nothing in it moves (so av2's EPE 3-way, a mean with the dynamic EPE, is undefined too)
    assert math.isfinite(rows[-1]["EPE/Background/Static"]) and rows[-1]["EPE/Foreground/Dynamic"] is None
    best = torch.load(run.artifact_path / "checkpoints" / "best.pt", weights_only=True)
    assert best["source"]["step"] == 2 and best["source"][BUCKETED_METRIC] is None and run.details["best_value"] is None
    # the reports mark best.pt by the rule training kept it by
    assert best_validation(read_metrics(run.artifact_path), BUCKETED_METRIC)["step"] == 2  # type: ignore[index]


def test_best_pt_rule_an_undefined_value_stands_in_until_a_defined_one_and_never_replaces_it() -> None:
    values = [math.nan, 0.9, None, 0.7, 0.8, math.nan]
    entries = [{"kind": "val", "step": step, BUCKETED_METRIC: v, "Dynamic IoU": v} for step, v in enumerate(values)]
    entries.insert(2, {"kind": "train", "step": 1, BUCKETED_METRIC: 0.1})  # not a validation: never the best
    assert best_validation(entries, BUCKETED_METRIC)["step"] == 3  # type: ignore[index]
    assert best_validation(entries, "Dynamic IoU")["step"] == 1  # higher is better  # type: ignore[index]
    assert best_validation([], BUCKETED_METRIC) is None
    assert improves(math.nan, None, BUCKETED_METRIC) and not improves(math.nan, 0.5, BUCKETED_METRIC)
    assert not improves(0.5, 0.5, BUCKETED_METRIC)  # a tie keeps the first best, as training keeps it
