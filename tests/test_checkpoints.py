"""Checkpoints: our format round trip, weights_only loading, and import of the authors' Lightning layout."""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import omegaconf  # the dev extra: to write checkpoints as the authors' trainer does
import pytest
import torch
from click.testing import CliRunner
from conftest import authors_layout, lightning_state

from deflow_pipeline.cli import main
from deflow_pipeline.errors import InputError
from deflow_pipeline.model.checkpoints import (
    authors_key_map,
    import_authors_checkpoint,
    load_model,
    make_checkpoint,
    save_checkpoint,
)
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.store import file_sha256


def documented_layout(decoder: str) -> dict[str, tuple[int, ...]]:
    """The authors' keys and shapes (``tests/fixtures/authors_state_dicts.json``, independent of our mapping)."""
    return authors_layout("deflow_gru" if decoder == "gru" else "deflow_linear")


def authors_checkpoint(path: Path, decoder: str, seed: int = 0, drop: str | None = None, reshape: str | None = None) -> dict[str, torch.Tensor]:
    state = lightning_state(documented_layout(decoder), seed)
    if drop:
        del state[f"model.{drop}"]
    if reshape:
        state[f"model.{reshape}"] = torch.zeros(5)
    cfg = {"voxel_size": [0.2, 0.2, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3],
           "model": {"target": {"decoder_option": decoder, "num_iters": 4}}}
    torch.save({"state_dict": state, "hyper_parameters": {"cfg": cfg}, "epoch": 14, "global_step": 1000}, path)
    return state


@pytest.mark.parametrize("decoder", ["gru", "linear"])
def test_import_maps_every_documented_tensor(tmp_path: Path, decoder: str) -> None:
    layout = documented_layout(decoder)
    assert len(layout) == (156 if decoder == "gru" else 150)
    source = authors_checkpoint(tmp_path / "theirs.ckpt", decoder)
    result = CliRunner().invoke(main, ["import-checkpoint", str(tmp_path / "theirs.ckpt"), "-o", str(tmp_path / "ours.pt"), "--points-frame", "up_lidar"])
    assert result.exit_code == 0, result.output
    model, payload = load_model(tmp_path / "ours.pt")
    assert payload["points_frame"] == "up_lidar" and payload["model_config"]["decoder"] == decoder
    ours = model.state_dict()
    mapping = authors_key_map(decoder)  # type: ignore[arg-type]
    assert set(mapping) == set(layout)
    for their_key, our_key in mapping.items():
        torch.testing.assert_close(ours[our_key].reshape(source[f"model.{their_key}"].shape), source[f"model.{their_key}"])


def test_gru_gate_convolutions_become_linear_layers_with_the_same_maths(tmp_path: Path) -> None:
    source = authors_checkpoint(tmp_path / "theirs.ckpt", "gru", seed=3)
    model, _ = load_model_from(import_authors_checkpoint(tmp_path / "theirs.ckpt", "ego"), tmp_path)
    h, x = torch.randn(10, 128), torch.randn(10, 64)
    conv_z = torch.nn.Conv1d(192, 128, 1)
    conv_z.weight.data, conv_z.bias.data = source["model.head.gru.convz.weight"], source["model.head.gru.convz.bias"]
    expected = conv_z(torch.cat([h, x], dim=1).t().unsqueeze(0))[0].t()
    torch.testing.assert_close(model.decoder.gru.update(torch.cat([h, x], dim=1)), expected, atol=1e-5, rtol=1e-5)


def load_model_from(payload: dict, folder: Path) -> tuple[SceneFlowModel, dict]:
    save_checkpoint(folder / "converted.pt", payload)
    return load_model(folder / "converted.pt")


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ({"drop": "backbone.decoder_step4.bias"}, "1 missing key(s), first model.backbone.decoder_step4.bias"),
        ({"reshape": "head.offset_encoder.weight"}, "model.head.offset_encoder.weight has shape (5,), expected (64, 3)"),
    ],
)
def test_import_refuses_mismatches(tmp_path: Path, damage: dict, message: str) -> None:
    authors_checkpoint(tmp_path / "bad.ckpt", "gru", **damage)
    with pytest.raises(InputError) as error:
        import_authors_checkpoint(tmp_path / "bad.ckpt", "ego")
    assert str(tmp_path / "bad.ckpt") in str(error.value) and message in str(error.value)
    torch.save({"state_dict": {"model.something.weight": torch.zeros(2)}}, tmp_path / "other.ckpt")
    with pytest.raises(InputError, match="unexpected key"):
        import_authors_checkpoint(tmp_path / "other.ckpt", "ego")
    (tmp_path / "text.ckpt").write_text("hello")
    result = CliRunner().invoke(main, ["import-checkpoint", str(tmp_path / "text.ckpt"), "-o", str(tmp_path / "x.pt"), "--points-frame", "ego"])
    assert result.exit_code == 2 and "not a readable checkpoint" in result.output and "Traceback" not in result.output


class NotATensor:
    pass


def test_checkpoints_load_with_weights_only(tmp_path: Path) -> None:
    model = SceneFlowModel(ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    save_checkpoint(tmp_path / "ok.pt", make_checkpoint(model))
    loaded, payload = load_model(tmp_path / "ok.pt")
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    assert payload["points_frame"] == "ego" and not loaded.training
    torch.save({**make_checkpoint(model), "extra": NotATensor()}, tmp_path / "pickled.pt")
    with pytest.raises(InputError, match="holds objects beyond tensors and plain data"):
        load_model(tmp_path / "pickled.pt")  # arbitrary pickled objects are refused


def test_a_checkpoint_saved_twice_is_the_same_bytes(tmp_path: Path) -> None:
    """torch.save names the records inside the archive after the file it writes, here a temporary: the bytes must
    not depend on which process wrote it (a resumed or redone run must give the same file)."""
    model = SceneFlowModel(ModelConfig(voxel_size_m=3.2, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)))
    save_checkpoint(tmp_path / "a" / "best.pt", make_checkpoint(model))
    save_checkpoint(tmp_path / "b" / "best.pt", make_checkpoint(model))
    assert file_sha256(tmp_path / "a" / "best.pt") == file_sha256(tmp_path / "b" / "best.pt")  # a hash: a diff of 27 MiB is no message


class _RunsCode:
    def __reduce__(self):  # unpickled, this would call os.getcwd: any callable could be here
        return (os.getcwd, ())


def test_a_checkpoint_holding_code_is_refused_without_advice_to_load_it_unsafely(tmp_path: Path) -> None:
    from deflow_pipeline.errors import InputError
    from deflow_pipeline.model.checkpoints import import_authors_checkpoint, read_checkpoint

    path = tmp_path / "their.pt"
    torch.save({"state_dict": {"model.x": torch.zeros(1)}, "hook": _RunsCode()}, path)
    for reader in (read_checkpoint, lambda p: import_authors_checkpoint(p, "ego")):
        with pytest.raises(InputError) as error:
            reader(path)
        assert "never unpickled here" in str(error.value) and "weights_only" not in str(error.value)


@dataclasses.dataclass
class TheirStructuredConfig:
    """A structured config: its pickle names this class, which is never imported by the reader."""

    lr: float = 1e-3


def lightning_file(path: Path, state: dict, cfg: object, hyper_parameters: object | None = None) -> None:
    """A checkpoint as the authors' trainer writes it: Lightning 2.0's top level (reference-state-dict-deltaflow.md
    §6), ``hyper_parameters['cfg']`` an omegaconf DictConfig, the callbacks' and optimizer's tensors beside it."""
    torch.save({
        "epoch": 14, "global_step": 1000, "pytorch-lightning_version": "2.0.1", "state_dict": state,
        "loops": {"fit_loop": {"state_dict": {}, "epoch_progress": {"total": {"ready": 15, "completed": 14}}}},
        "callbacks": {"ModelCheckpoint{'monitor': 'val/Dynamic/Mean', 'mode': 'min'}": {
            "monitor": "val/Dynamic/Mean", "best_model_score": torch.tensor(0.21), "best_model_path": "/their/ckpt/best.ckpt",
            "best_k_models": {"/their/ckpt/best.ckpt": torch.tensor(0.21)}}},
        "optimizer_states": [{"state": {0: {"step": torch.tensor(1000.0), "exp_avg": torch.zeros(3)}},
                              "param_groups": [{"lr": 2e-4, "betas": (0.9, 0.999), "params": [0]}]}],
        "lr_schedulers": [], "hparams_name": "kwargs",
        "hyper_parameters": hyper_parameters if hyper_parameters is not None else {"cfg": cfg, "eval": False},
    }, path)


def test_a_checkpoint_their_lightning_trainer_wrote_imports_with_its_omegaconf_config(tmp_path: Path) -> None:
    """Their trainer saves the Hydra config as an omegaconf DictConfig, with interpolations such as
    ``voxel_size: ${voxel_size}``: it is read as plain data (omegaconf is never run) and its settings used."""
    state = lightning_state(documented_layout("gru"), seed=5)
    cfg = omegaconf.OmegaConf.create({
        "voxel_size": [0.4, 0.4, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3], "lr": 2e-4, "output": "deflow-0",
        "model": {"name": "deflow", "target": {"_target_": "src.models.DeFlow", "voxel_size": "${voxel_size}",
                                               "point_cloud_range": "${point_cloud_range}", "num_iters": 2,
                                               "grid_feature_size": [256, 256], "decoder_option": "gru"}},
    })
    omegaconf.OmegaConf.set_struct(cfg, True)
    lightning_file(tmp_path / "theirs.ckpt", state, cfg)
    result = CliRunner().invoke(main, ["import-checkpoint", str(tmp_path / "theirs.ckpt"), "-o", str(tmp_path / "ours.pt"), "--points-frame", "up_lidar"])
    assert result.exit_code == 0, result.output
    model, payload = load_model(tmp_path / "ours.pt")
    assert payload["model_config"]["voxel_size_m"] == 0.4 and payload["model_config"]["gru_iterations"] == 2  # through ${...}
    for their_key, our_key in authors_key_map("gru").items():
        torch.testing.assert_close(model.state_dict()[our_key].reshape(state[f"model.{their_key}"].shape), state[f"model.{their_key}"])


def test_a_crafted_lightning_checkpoint_is_one_line_naming_what_is_wrong(tmp_path: Path) -> None:
    state = lightning_state(documented_layout("gru"))
    cases = {
        "not a tensor": ({**state, "model.head.decoder.0.bias": "text"}, {"voxel_size": [0.2, 0.2, 6]}),
        "voxel_size is 'abc', not 3 numbers": (state, {"voxel_size": "abc"}),
        "model.target.num_iters is 'four', not a whole number": (state, {"model": {"target": {"num_iters": "four"}}}),
        "point_cloud_range is [None, None, None, None, None, None], not 6 numbers": (state, {"point_cloud_range": [None] * 6}),
        "model.target.voxel_size is '${nowhere}', not 3 numbers": (state, omegaconf.OmegaConf.create({"model": {"target": {"voxel_size": "${nowhere}"}}})),
        "first: test_checkpoints.TheirStructuredConfig": (state, omegaconf.OmegaConf.structured(TheirStructuredConfig)),
        "nests deeper than 64 levels": (state, functools.reduce(lambda inner, _: {"a": inner}, range(100), {})),
    }
    for number, (message, (tensors, cfg)) in enumerate(cases.items()):
        path = tmp_path / f"crafted{number}.ckpt"
        lightning_file(path, tensors, cfg)
        result = CliRunner().invoke(main, ["import-checkpoint", str(path), "-o", str(tmp_path / "x.pt"), "--points-frame", "ego"])
        assert result.exit_code == 2 and message in result.output and str(path) in result.output, (message, result.output)
        assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
        assert not (tmp_path / "x.pt").exists()


def test_an_import_never_overwrites_its_input_nor_writes_into_the_store(tmp_path: Path) -> None:
    """Issue 45, item 5: `import-checkpoint X -o X` overwrote its input, and `-o <store>/train/<id>/checkpoints/best.pt`
    replaced a trained model; `export-osf --out` inside the store wrote there unreported."""
    authors_checkpoint(tmp_path / "theirs.ckpt", "gru")
    before = (tmp_path / "theirs.ckpt").read_bytes()
    store = tmp_path / "store"
    onto = CliRunner().invoke(main, ["--store", str(store), "import-checkpoint", str(tmp_path / "theirs.ckpt"), "-o",
                                     str(tmp_path / "." / "theirs.ckpt"), "--points-frame", "up_lidar"])
    assert onto.exit_code == 2 and "is the checkpoint being imported" in onto.output, onto.output
    inside = CliRunner().invoke(main, ["--store", str(store), "import-checkpoint", str(tmp_path / "theirs.ckpt"), "-o",
                                       str(store / "train" / "0123456789abcdef" / "checkpoints" / "best.pt"), "--points-frame", "up_lidar"])
    assert inside.exit_code == 2 and f"is inside the store {store}" in inside.output, inside.output
    exported = CliRunner().invoke(main, ["--store", str(store), "export-osf", "--data", "av2-sample/val", "--out", str(store / "osf")])
    assert exported.exit_code == 2 and "is inside the store" in exported.output, exported.output
    assert (tmp_path / "theirs.ckpt").read_bytes() == before and not store.exists()


def test_a_small_checkpoint_that_shares_or_interpolates_its_way_to_billions_is_refused_at_once(tmp_path: Path) -> None:
    """Issue 45, items 1 and 2: a few hundred bytes of lists shared through the pickle memo (x = [x, x], 40 times) and an
    omegaconf interpolation chain (a1: [${a0}, ${a0}] ... a27) hung import-checkpoint at gigabytes; each is one line."""
    state = lightning_state(documented_layout("gru"))
    shared: list[object] = [1]
    for _ in range(40):
        shared = [shared, shared]
    bomb = {"a0": [1.0, 2.0]} | {f"a{k}": [f"${{a{k - 1}}}", f"${{a{k - 1}}}"] for k in range(1, 28)}
    cases = {"pickle": ({"cfg": {"voxel_size": [0.2, 0.2, 6]}, "shared": shared}, None),
             "interpolation": (None, omegaconf.OmegaConf.create(bomb))}
    lightning_file(tmp_path / "plain.ckpt", state, {"voxel_size": [0.2, 0.2, 6]})
    for name, (hyper_parameters, cfg) in cases.items():
        path = tmp_path / f"{name}.ckpt"
        lightning_file(path, state, cfg, hyper_parameters)
        assert path.stat().st_size - (tmp_path / "plain.ckpt").stat().st_size < 50_000  # the bomb: tens of kB at most
        result = CliRunner().invoke(main, ["import-checkpoint", str(path), "-o", str(tmp_path / "x.pt"), "--points-frame", "ego"])
        assert result.exit_code == 2 and "expands to more than 100,000 values" in result.output and str(path) in result.output, (name, result.output)
        assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "x.pt").exists()


def test_a_config_that_is_no_mapping_and_integer_weights_are_refused_not_replaced_or_cast(tmp_path: Path) -> None:
    """Issue 45, item 16: a `cfg` that is a list was replaced by the defaults, and integer weights were cast to float."""
    state = lightning_state(documented_layout("gru"))
    integer = {key: (value.to(torch.int32) if key.endswith("head.decoder.0.weight") else value) for key, value in state.items()}
    for name, (tensors, hyper_parameters, said) in {
        "list": (state, {"cfg": [0.2, 0.2, 6]}, "hyper_parameters.cfg is [0.2, 0.2, 6], not a mapping of settings"),
        "integers": (integer, {"cfg": {"voxel_size": [0.2, 0.2, 6]}}, "holds int32 values, not floating-point weights"),
    }.items():
        path = tmp_path / f"{name}.ckpt"
        lightning_file(path, tensors, None, hyper_parameters)
        result = CliRunner().invoke(main, ["import-checkpoint", str(path), "-o", str(tmp_path / "x.pt"), "--points-frame", "ego"])
        assert result.exit_code == 2 and said in result.output and str(path) in result.output, (name, result.output)
        assert not (tmp_path / "x.pt").exists()
