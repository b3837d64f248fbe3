"""DeltaFlow in plain PyTorch: the authors' checkpoint keys and shapes, spconv's level shapes, the Δ input, and a
model whose output for a sample does not depend on the batch around it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import authors_layout, copy_store, lightning_state

from deflow_pipeline.model.config import DeltaFlowConfig
from deflow_pipeline.model.deltaflow import DeltaFlow, count_parameters
from deflow_pipeline.model.sparse import strided_shape

# What these tests start (dry runs that leave their scripts for the reader, torchrun's log folders) stays in each test's own folder.
pytestmark = pytest.mark.usefixtures("own_tmpdir")

SMALL = DeltaFlowConfig(name="deltaflow", voxel_size_m=0.25, point_cloud_range_m=(-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), num_frames=4)


def key_sheet(section: str) -> dict[str, tuple[int, ...]]:
    """Every key and shape of the authors' DeltaFlow state dict (``tests/fixtures/authors_state_dicts.json``): the
    default head's whole dict (``"point"``), or the GRU head's ``flowdecoder`` keys that replace its head's."""
    return authors_layout("deltaflow_point" if section == "point" else "deltaflow_gru_head")


def test_the_state_dict_is_the_authors_key_for_key_and_shape_for_shape() -> None:
    for decoder, entries, parameters in (("point", 316, 19_938_339), ("gru", 322, 19_939_923)):
        model = DeltaFlow(DeltaFlowConfig(name="deltaflow", decoder=decoder))
        ours = {name: tuple(value.shape) for name, value in model.state_dict().items()}
        sheet = key_sheet("point")
        if decoder == "gru":
            sheet = {k: v for k, v in sheet.items() if not k.startswith("flowdecoder")} | key_sheet("gru")
        assert len(ours) == entries and count_parameters(model) == parameters
        assert ours == sheet
    assert count_parameters(DeltaFlow().backbone) == 19_936_944


def test_the_levels_follow_spconvs_output_size_rule() -> None:
    shapes = [DeltaFlowConfig(name="deltaflow").grid_shape]
    for _ in range(4):
        shapes.append(strided_shape(shapes[-1]))
    assert shapes == [(512, 512, 40), (256, 256, 20), (128, 128, 10), (64, 64, 5), (32, 32, 2)]


def _frames(seed: int, count: int, num_frames: int) -> list[torch.Tensor]:
    """Points on a few planes and boxes, like a lidar's surfaces (a random cloud would fill every level)."""
    generator = torch.Generator().manual_seed(seed)
    frames = []
    for k in range(num_frames):
        ground = torch.rand(count, 3, generator=generator) * torch.tensor([16.0, 16.0, 0.0]) - torch.tensor([8.0, 8.0, 1.5])
        box = torch.rand(count // 4, 3, generator=generator) * torch.tensor([2.0, 1.0, 1.5]) + torch.tensor([0.3 * k, 2.0, -1.5])
        outside = torch.tensor([[30.0, 0.0, 0.0], [0.0, 0.0, 9.0]])
        frames.append(torch.cat([ground, box, outside]))
    return frames  # oldest first; the last is t1


def test_the_delta_input_is_the_decay_weighted_mean_of_differences_from_t1() -> None:
    torch.manual_seed(0)
    model = DeltaFlow(SMALL).eval()
    frames = _frames(1, 400, SMALL.num_frames)
    captured: dict[str, torch.Tensor] = {}
    model.backbone.register_forward_hook(lambda module, args, output: captured.update(features=args[0].features, coords=args[0].coords))
    history, pc0, pc1 = frames[:-2], frames[-2], frames[-1]
    zeros = [torch.zeros(len(f), dtype=torch.int64) for f in frames]
    out = model(pc0, zeros[-2], pc1, zeros[-1], 1, [(f, z) for f, z in zip(history, zeros)])
    # Independently: each frame's voxel features by key, then D(v) = Σ λ^i (F_t1(v) − F_i(v)) / (N − 1).
    with torch.no_grad():
        encoded = [model.encode(f) for f in frames]
    by_key = [dict(zip(e.voxel_keys.tolist(), e.voxel_features)) for e in encoded]
    t1, earlier = by_key[-1], by_key[-2::-1]  # i = 0: pc0, i = 1: the sweep before, ...
    union = sorted(set().union(*by_key))
    zero = torch.zeros(16)
    expected = torch.stack([sum(SMALL.decay_factor**i * (t1.get(v, zero) - frame.get(v, zero)) for i, frame in enumerate(earlier))
                            / (SMALL.num_frames - 1) for v in union])
    torch.testing.assert_close(captured["features"], expected, rtol=0, atol=1e-6)
    x, y, z = SMALL.grid_shape
    assert captured["coords"][:, 1:].tolist() == [[v // (y * z), v // z % y, v % z] for v in union]  # (x, y, z) order
    # pc0's two points off the grid get no flow; the others do.
    assert out.in_range.tolist() == [True] * (len(pc0) - 2) + [False, False]
    assert float(out.flow_residual_m.detach()[~out.in_range].abs().max()) == 0.0
    assert float(out.flow_residual_m.detach()[out.in_range].abs().max()) > 0


def test_a_samples_flow_does_not_depend_on_the_batch_around_it_and_history_is_counted() -> None:
    torch.manual_seed(0)
    model = DeltaFlow(SMALL).eval()
    a, b = _frames(2, 300, SMALL.num_frames), _frames(3, 250, SMALL.num_frames)

    def run(samples: list[list[torch.Tensor]]) -> torch.Tensor:
        def frame(k: int) -> tuple[torch.Tensor, torch.Tensor]:
            return (torch.cat([s[k] for s in samples]),
                    torch.cat([torch.full((len(s[k]),), n, dtype=torch.int64) for n, s in enumerate(samples)]))
        history = [frame(k) for k in range(SMALL.num_frames - 2)]
        (pc0, b0), (pc1, b1) = frame(SMALL.num_frames - 2), frame(SMALL.num_frames - 1)
        with torch.no_grad():
            return model(pc0, b0, pc1, b1, len(samples), history).flow_residual_m

    together = run([a, b])
    torch.testing.assert_close(together, torch.cat([run([a]), run([b])]), rtol=0, atol=1e-5)
    from deflow_pipeline.model.deflow import SceneFlowModel

    deflow = SceneFlowModel().eval()
    with pytest.raises(ValueError, match="DeFlow reads two frames; it was given 1 history frame"):
        deflow(a[2], torch.zeros(len(a[2]), dtype=torch.int64), a[3], torch.zeros(len(a[3]), dtype=torch.int64), 1,
               [(a[1], torch.zeros(len(a[1]), dtype=torch.int64))])
    with pytest.raises(ValueError, match="takes 2 history frame"):
        model(a[2], torch.zeros(len(a[2]), dtype=torch.int64), a[3], torch.zeros(len(a[3]), dtype=torch.int64), 1, [])


@pytest.mark.parametrize("decoder", ["point", "gru"])
def test_xavier_initialises_every_linear_as_the_authors_and_leaves_sparse_convs_and_gru_gates_as_built(decoder: str) -> None:
    """The authors' trainer applies xavier-uniform (zero bias) to every Linear and Conv2d of any model: for DeltaFlow the
    encoder's Linear 9→16 and the head's Linears; their GRU head's Conv1d gates and spconv's layers keep their own."""
    import math

    from deflow_pipeline.model.init import initialize_weights
    from deflow_pipeline.model.sparse import SparseConv3d, SparseInverseConv3d, SubMConv3d
    from deflow_pipeline.stages.train import TrainConfig, seeded_model

    config = SMALL.model_copy(update={"decoder": decoder})
    torch.manual_seed(3)
    built = DeltaFlow(config)
    model = seeded_model(TrainConfig(train_data="x/train", model=config, seed=3))  # the train stage's: xavier by default
    before = dict(built.named_parameters())
    linears = 0
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.Linear):
            bound = math.sqrt(6 / (module.in_features + module.out_features))  # xavier-uniform's
            assert module.weight.abs().max() <= bound and module.weight.abs().max() > 0.8 * bound, name
            assert module.bias is None or not module.bias.any(), name
            # PyTorch's own bound, U(±1/√fan_in), is narrower for these shapes: the weights were redrawn
            assert module.weight.abs().max() > 1 / math.sqrt(module.in_features), name
            linears += 1
        elif isinstance(module, (SubMConv3d, SparseConv3d, SparseInverseConv3d, torch.nn.Conv1d)):
            for key, value in module.named_parameters(prefix=name):
                assert torch.equal(value, before[key]), key  # as built: spconv's kaiming-uniform, PyTorch's Conv1d
            if not isinstance(module, torch.nn.Conv1d):
                fan_in = module.weight[0].numel()  # in × k³
                assert module.weight.abs().max() <= 1 / math.sqrt(fan_in) + 1e-7, name
    assert linears == 3  # the encoder's 9→16, the head's 32→32 and 32→3
    assert initialize_weights(built, "pytorch") is built


def test_the_head_gives_each_sample_of_a_batch_the_output_it_gives_that_sample_alone() -> None:
    """per_sample (the authors'): in training the head's BatchNorm sees one sample's points, as their head's loop over the
    batch; pooled: the micro-batch's. The backbone is held still here (its BatchNorm pools the batch in theirs too)."""

    class Still(torch.nn.Module):  # voxel features through unchanged: only the head's statistics can mix samples
        def forward(self, voxels):  # type: ignore[no-untyped-def]
            return voxels

    a, b = _frames(5, 300, 2), _frames(6, 250, 2)

    def flows(head_norm: str) -> tuple[torch.Tensor, torch.Tensor]:
        torch.manual_seed(0)
        model = DeltaFlow(SMALL.model_copy(update={"num_frames": 2, "head_norm": head_norm})).train()
        model.backbone = Still()  # type: ignore[assignment]

        def run(samples: list[list[torch.Tensor]]) -> torch.Tensor:
            def frame(k: int) -> tuple[torch.Tensor, torch.Tensor]:
                return (torch.cat([s[k] for s in samples]),
                        torch.cat([torch.full((len(s[k]),), n, dtype=torch.int64) for n, s in enumerate(samples)]))
            (pc0, b0), (pc1, b1) = frame(0), frame(1)
            return model(pc0, b0, pc1, b1, len(samples)).flow_residual_m.detach()

        return run([a, b]), torch.cat([run([a]), run([b])])

    together, alone = flows("per_sample")
    torch.testing.assert_close(together, alone, rtol=0, atol=1e-5)
    together, alone = flows("pooled")
    assert (together - alone).abs().max() > 1e-3  # the micro-batch's statistics: each sample's output moves


def their_deltaflow_checkpoint(path: Path, decoder: str = "point", drop: str | None = None, reshape: str | None = None,
                               num_frames: int = 5) -> dict[str, torch.Tensor]:
    """A Lightning checkpoint laid out as the authors' (key sheet §2, §6): every key of the sheet under ``model.``,
    the architecture in ``hyper_parameters['cfg']['model']['target']``."""
    sheet = key_sheet("point")
    if decoder == "gru":
        sheet = {k: v for k, v in sheet.items() if not k.startswith("flowdecoder")} | key_sheet("gru")
    state = lightning_state(sheet)
    if drop:
        del state[f"model.{drop}"]
    if reshape:
        state[f"model.{reshape}"] = torch.zeros(5)
    target = {"voxel_size": [0.15, 0.15, 0.15], "point_cloud_range": [-38.4, -38.4, -3, 38.4, 38.4, 3], "num_frames": num_frames,
              "decay_factor": 0.4, "planes": [16, 32, 64, 128, 256, 256, 128, 64, 32, 16], "num_layer": [2] * 9,
              "decoder_option": "default" if decoder == "point" else "deflow"}
    torch.save({"state_dict": state, "hyper_parameters": {"cfg": {"model": {"target": target}}}, "epoch": 19}, path)
    return state


@pytest.mark.parametrize("decoder", ["point", "gru"])
def test_their_deltaflow_checkpoint_imports_every_key(tmp_path: Path, decoder: str) -> None:
    from click.testing import CliRunner

    from deflow_pipeline.cli import main
    from deflow_pipeline.model.checkpoints import load_model

    source = their_deltaflow_checkpoint(tmp_path / "deltaflow-av2.ckpt", decoder, num_frames=5)
    result = CliRunner().invoke(main, ["import-checkpoint", str(tmp_path / "deltaflow-av2.ckpt"), "-o", str(tmp_path / "ours.pt"),
                                       "--points-frame", "up_lidar"])
    assert result.exit_code == 0, result.output
    model, payload = load_model(tmp_path / "ours.pt")
    assert isinstance(model, DeltaFlow) and payload["points_frame"] == "up_lidar"
    assert payload["model_config"] == DeltaFlowConfig(name="deltaflow", decoder=decoder).model_dump(mode="json")
    for key, value in model.state_dict().items():
        assert torch.equal(value, source[f"model.{key}"].to(value.dtype)), key


@pytest.mark.parametrize(("damage", "message"), [
    ({"drop": "backbone.up2.1.0.downsample.0.bias"}, "1 missing key(s), first model.backbone.up2.1.0.downsample.0.bias"),
    ({"reshape": "backbone.stage3.0.net.0.weight"}, "model.backbone.stage3.0.net.0.weight has shape (5,), expected (128, 2, 2, 2, 128)"),
])
def test_a_wrong_or_partial_deltaflow_checkpoint_is_refused_naming_the_key(tmp_path: Path, damage: dict, message: str) -> None:
    from deflow_pipeline.errors import InputError
    from deflow_pipeline.model.checkpoints import import_authors_checkpoint

    their_deltaflow_checkpoint(tmp_path / "bad.ckpt", **damage)
    with pytest.raises(InputError) as error:
        import_authors_checkpoint(tmp_path / "bad.ckpt", "ego")
    assert str(tmp_path / "bad.ckpt") in str(error.value) and message in str(error.value)


MINI = {"seed": 12, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 6, "num_structures": 6,
        "lidar": {"azimuth_steps": 240, "num_beams": 32}}  # fmt: skip
TRAIN = {"train_data": "mini/train", "val_data": "mini/val", "loss": "deltaflow",
         "model": {"name": "deltaflow", "num_frames": 5, "voxel_size_m": 1.0, "backbone": "minkunet-1layer",
                   "point_cloud_range_m": [-16.0, -16.0, -8.0, 16.0, 16.0, 8.0]},
         "learning_rate": 1e-3, "epochs": 1, "effective_batch_size": 2, "batch_size_per_device": 1, "log_every_steps": 1,
         "val_subset": "all", "augment": {"height_p": 0.5, "flip_p": 0.5}}


@pytest.fixture(scope="module")
def mini(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with a data manifest of the 'mini' synthetic dataset, generated and preprocessed into ``store``."""
    import yaml

    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.stages.synth import synth
    from deflow_pipeline.store import Store
    from deflow_pipeline.workspace import Workspace

    folder = tmp_path_factory.mktemp("deltaflow")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    workspace = Workspace.at(Store(folder / "store"), manifest)
    assert synth("mini", workspace).status == "complete"
    for split in ("train", "val"):
        assert preprocess(PreprocessConfig(dataset="mini", split=split), workspace).status == "complete"
    (folder / "pipeline.yaml").write_text(yaml.safe_dump({"train": {**TRAIN, "epochs": 2, "checkpoint_every_steps": 1}}))
    return folder


def _train_command(folder: Path, store: Path) -> list[str]:
    import sys

    return [sys.executable, "-m", "deflow_pipeline", "--store", str(store), "--data-manifest", str(folder / "data_manifest.yaml"),
            "train", "--config", str(folder / "pipeline.yaml"), "--workers", "0", "--device", "cpu"]


@pytest.mark.slow
def test_deltaflow_resumes_and_runs_on_two_processes_to_the_same_weights(mini: Path) -> None:
    """Killed after its first last.pt, it resumes to the weights of an uninterrupted run; two DDP processes of one
    window each equal one process accumulating two (the encoder's statistics are per frame and sample either way)."""
    import os
    import signal
    import subprocess
    import sys

    from deflow_pipeline.faults import FAULT_VARIABLE
    from deflow_pipeline.model.checkpoints import read_checkpoint

    def trained(name: str, env: dict[str, str] | None = None, ddp: bool = False) -> subprocess.CompletedProcess[str]:
        store = mini / name
        command = _train_command(mini, store)
        if ddp:
            command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "deflow_pipeline",
                       *command[3:]]
        return subprocess.run(command, capture_output=True, text=True, env={**os.environ, **(env or {})})

    threads = {"OMP_NUM_THREADS": str(torch.get_num_threads())}
    stores = {name: copy_store(mini, name) for name in ("one", "killed", "ddp")}
    assert trained("one", threads).returncode == 0
    killed = trained("killed", {**threads, FAULT_VARIABLE: "checkpoint-saved:1"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    resumed = trained("killed", threads)
    assert resumed.returncode == 0 and "resumed at step 1" in resumed.stdout, resumed.stderr[-2000:]
    ddp = trained("ddp", threads, ddp=True)
    assert ddp.returncode == 0, ddp.stderr[-3000:]

    def weights(name: str) -> dict[str, torch.Tensor]:
        (artifact,) = (stores[name] / "train").iterdir()
        return read_checkpoint(artifact / "checkpoints" / "last.pt")["state_dict"]

    reference = weights("one")
    for name, atol in (("killed", 0.0), ("ddp", 1e-6)):
        other = weights(name)
        for key, value in reference.items():
            if value.is_floating_point() and "running_" not in key:
                torch.testing.assert_close(other[key], value, rtol=0, atol=atol, msg=f"{name}: {key}")


@pytest.mark.slow
def test_deltaflow_trains_infers_and_evaluates_on_windows_and_predict_gives_what_infer_gives(mini: Path) -> None:
    import numpy as np

    import deflow_pipeline
    from deflow_pipeline.contracts.pairs import read_index, read_window
    from deflow_pipeline.contracts.predictions import open_predictions_file, read_prediction
    from deflow_pipeline.kernel import RunOptions
    from deflow_pipeline.model.checkpoints import read_checkpoint
    from deflow_pipeline.stages import evaluate
    from deflow_pipeline.stages.eval import EvalConfig
    from deflow_pipeline.stages.infer import InferConfig, infer
    from deflow_pipeline.stages.train import TrainConfig, train
    from deflow_pipeline.store import Store
    from deflow_pipeline.workspace import Workspace

    workspace = Workspace.at(Store(copy_store(mini, "stages")), mini / "data_manifest.yaml")
    cpu = RunOptions(device="cpu", workers=0)
    trained = train(TrainConfig.model_validate(TRAIN), workspace, cpu)
    assert trained.status == "complete", trained.failed
    best = trained.artifact_path / "checkpoints" / "best.pt"
    header = read_checkpoint(best)
    assert header["model_config"]["name"] == "deltaflow" and header["model_config"]["num_frames"] == 5
    predicted = infer(InferConfig(data="mini/val", checkpoint=str(best)), workspace, cpu)
    assert predicted.status == "complete", predicted.failed
    evaluated = evaluate(EvalConfig(data="mini/val", subset="all", bev_pairs=0, runs=[str(best)]), workspace, cpu)  # type: ignore[arg-type]
    assert evaluated.status == "complete" and [run.name for run in evaluated.details["summary"].runs] == ["ego-motion", "deltaflow@best.pt"]

    # Every val pair is predicted, the first ones too (their history repeats the log's first sweep); the one-call API
    # given the same frames (newest first, each in its own ego frame with its transform) gives the same flow.
    from deflow_pipeline.references import resolve_data

    data = resolve_data("mini/val", workspace).path
    index = read_index(data)
    assert evaluated.details["summary"].evaluated_pairs == len(index) == 5
    (path,) = sorted((data / "data").glob("*.h5"))
    for position in (0, 4):  # at the log's start (3 repeats) and with a whole window
        group = str(index["group"][position])
        window = read_window(path, group, 5, parts=())
        with open_predictions_file(predicted.artifact_path / "data" / path.name) as handle:
            expected = read_prediction(predicted.artifact_path / "data" / path.name, group, handle)
        history = [(frame.sweep.points_m.astype(np.float64), frame.ego1_SE3_ego) for frame in reversed(window.history)
                   if not frame.is_repeat]
        pair = window.pair
        flow = deflow_pipeline.predict(pair.pc0_ego0_m.astype(np.float64), pair.pc1_ego1_m, pair.ego1_SE3_ego0, history=history,
                                       checkpoint=best, workspace=workspace)
        assert len(history) == (0 if position == 0 else 3)
        np.testing.assert_allclose(flow.residual_flow_m, expected.flow_residual_m, atol=2e-5)
    from deflow_pipeline.errors import InputError

    with pytest.raises(InputError, match="at most 3 history frame"):
        deflow_pipeline.predict(pair.pc0_ego0_m, pair.pc1_ego1_m, pair.ego1_SE3_ego0, history=history * 2, checkpoint=best,
                                workspace=workspace)

    # Fine-tuning from best.pt: its step-0 validation is the eval of best.pt (windows batched one by one, as eval
    # does); `compare` tables the evaluation and `view` records its pairs with the DeltaFlow run's flow.
    from deflow_pipeline.contracts.metrics_log import read_metrics
    from deflow_pipeline.evaluation.compare import compare_evaluations
    from deflow_pipeline.evaluation.view import write_view
    from deflow_pipeline.settings.training import BUCKETED_METRIC

    tuned = train(TrainConfig.model_validate({**TRAIN, "init_from": str(best), "max_steps": 1, "val_batch_size": 1}), workspace, cpu)
    assert tuned.status == "complete", tuned.failed
    rows = [row for row in read_metrics(tuned.artifact_path) if row["kind"] == "val"]
    assert [row["step"] for row in rows] == [0, 1]
    scored = next(run for run in evaluated.details["summary"].runs if run.name != "ego-motion")
    for name, value in scored.official.items():  # metrics.jsonl holds an undefined value (NaN) as null
        logged = float("nan") if rows[0][name] is None else rows[0][name]
        assert logged == pytest.approx(value, rel=1e-6, abs=1e-9, nan_ok=True), name
    assert rows[0][BUCKETED_METRIC] == pytest.approx(scored.bucketed.mean_dynamic_normalized_epe, rel=1e-6)
    table = compare_evaluations([evaluated.artifact_id], workspace.store)
    assert list(table["run"]) == ["ego-motion", "deltaflow@best.pt"]
    assert table.iloc[1]["EPE 3-Way Average"] == pytest.approx(scored.official["EPE 3-Way Average"])
    recording, count = write_view(workspace.store, evaluated.artifact_id, pair=4)
    assert count == 1 and recording.stat().st_size > 10_000


def test_on_the_real_pair_every_level_holds_the_voxels_the_authors_model_holds(excerpt_val: Path) -> None:
    """The reference ran the authors' model (spconv, their voxelizer) on the excerpt pair with 2 frames at 0.3 m
    (256 × 256 × 20) and counted the active voxels per level: 12,754 → 4,439 → 1,499 → 297 → 128 (key sheet §4).
    The same counts here mean the same voxelization, the same Δ support and spconv's output-size rule."""
    from deflow_pipeline.batches import PairDataset, collate_pairs

    model = DeltaFlow(DeltaFlowConfig(name="deltaflow", num_frames=2, voxel_size_m=0.3)).eval()
    batch = collate_pairs([PairDataset(excerpt_val)[0]])
    counts: list[int] = []
    for name in ("conv_input", "stage1", "stage2", "stage3", "stage4"):
        getattr(model.backbone, name).register_forward_hook(lambda module, args, out: counts.append(len(out.coords)))
    with torch.no_grad():
        model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1)
    assert counts == [12_754, 4_439, 1_499, 297, 128]


def test_init_from_a_checkpoint_of_another_architecture_is_one_line(excerpt_store: Path, tmp_path: Path) -> None:
    """Round four: DeltaFlow fine-tuned from a DeFlow checkpoint (and the reverse) ended in KeyError tracebacks."""
    from click.testing import CliRunner

    from deflow_pipeline.cli import main
    from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
    from deflow_pipeline.model.deflow import SceneFlowModel

    save_checkpoint(tmp_path / "deflow.pt", make_checkpoint(SceneFlowModel()))
    save_checkpoint(tmp_path / "deltaflow.pt", make_checkpoint(DeltaFlow(SMALL)))
    pipelines = Path(__file__).resolve().parents[1] / "pipelines"
    for config, checkpoint, theirs, ours in (("demo.yaml", "deltaflow.pt", "deltaflow", "deflow"),
                                             ("deltaflow-demo.yaml", "deflow.pt", "deflow", "deltaflow")):
        result = CliRunner().invoke(main, ["--store", str(excerpt_store), "train", "--config", str(pipelines / config), "--init-from",
                                           str(tmp_path / checkpoint), "--set", "train_data=av2-sample/val", "--set", "val_data=null", "--dry-run"])
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
        assert f"the checkpoint is a {theirs} model and this config trains a {ours}" in result.output, result.output
