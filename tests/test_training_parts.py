"""The training loop's parts on their own: the checkpointer round-trips a run's state, and refuses a damaged
last.pt by name."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from deflow_pipeline.devices import Distributed
from deflow_pipeline.errors import InputError
from deflow_pipeline.model.checkpoints import read_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState

SMALL = ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0), gru_iterations=2)


def _model_and_optimizer(seed: int) -> tuple[SceneFlowModel, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    model = SceneFlowModel(SMALL)
    return model, torch.optim.Adam(model.parameters(), lr=1e-3)


def test_last_pt_round_trips_the_weights_the_optimizer_the_rng_and_the_state(tmp_path: Path) -> None:
    model, optimizer = _model_and_optimizer(0)
    model(torch.rand(50, 3) * 10, torch.zeros(50, dtype=torch.long), torch.rand(40, 3) * 10, torch.zeros(40, dtype=torch.long),
          1).flow_residual_m.sum().backward()
    optimizer.step()  # an optimizer with state to save
    checkpointer = Checkpointer(tmp_path, "0123456789abcdef", Distributed(), steps_per_epoch=4)
    fresh = checkpointer.resume(*_model_and_optimizer(1))
    assert fresh == TrainState() and fresh.resumed_from is None  # nothing to resume yet
    state = TrainState(step=6, best_value=0.25, validation_pending=True, skipped_steps=1)
    checkpointer.save_last(model, optimizer, state)
    expected_draw = torch.rand(3)  # what the RNG gives after the save

    other, other_optimizer = _model_and_optimizer(1)
    resumed = checkpointer.resume(other, other_optimizer)
    assert (resumed.step, resumed.best_value, resumed.validation_pending, resumed.resumed_from) == (6, 0.25, True, 6)
    assert resumed.skipped_steps == 0  # counted per process, not saved
    assert torch.equal(torch.rand(3), expected_draw)  # the RNG continues where the saved run's did
    for key, value in model.state_dict().items():
        assert torch.equal(other.state_dict()[key], value), key
    assert other_optimizer.state_dict()["state"].keys() == optimizer.state_dict()["state"].keys()
    assert read_checkpoint(tmp_path / "last.pt")["training"]["epoch"] == 1  # 6 steps of 4 per epoch

    checkpointer.save_best(model, 6, **{"EPE 3-Way Average": 0.25})
    assert read_checkpoint(tmp_path / "best.pt")["source"] == {"kind": "train", "artifact_id": "0123456789abcdef", "step": 6,
                                                              "EPE 3-Way Average": 0.25}


def test_a_damaged_last_pt_is_refused_by_name_with_the_way_out(tmp_path: Path) -> None:
    (tmp_path / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match=r"last\.pt.*--force"):
        Checkpointer(tmp_path, "0123456789abcdef", Distributed(), steps_per_epoch=4).resume(*_model_and_optimizer(0))


def test_a_last_pt_whose_weights_a_flipped_bit_made_non_finite_is_damaged_not_diverged(tmp_path: Path) -> None:
    model, optimizer = _model_and_optimizer(0)
    checkpointer = Checkpointer(tmp_path, "0123456789abcdef", Distributed(), steps_per_epoch=4)
    checkpointer.save_last(model, optimizer, TrainState(step=2))
    payload = torch.load(tmp_path / "last.pt", weights_only=True)
    name = next(key for key, value in payload["state_dict"].items() if value.is_floating_point())
    payload["state_dict"][name].view(-1)[0] = float("nan")  # what an exponent bit flipped to all ones gives
    torch.save(payload, tmp_path / "last.pt")
    with pytest.raises(InputError, match=rf"last\.pt: cannot resume from it \(the file is damaged: non-finite values in 1 weight\(s\), "
                                         rf"first {name}\); run train again with --force"):
        checkpointer.resume(*_model_and_optimizer(1))


def test_a_validation_prints_its_figures_where_it_is_computed() -> None:
    """Validation metrics were only in metrics.jsonl; the training's log now says them, and what became of best.pt."""
    from deflow_pipeline.training.validator import validation_line

    metrics = {"EPE 3-Way Average": 0.18583, "EPE/Foreground/Dynamic": 0.47521, "Dynamic IoU": 0.5831,
               "Bucketed Mean Dynamic Normalized EPE": float("nan")}
    line = validation_line(40, metrics, "EPE 3-Way Average", improved=True)
    assert line == "[validate] step 40: EPE 3-way 0.1858, FD 0.4752, Dynamic IoU 0.5831; best.pt saved (best EPE 3-Way Average)"
    assert validation_line(50, {}, "Dynamic IoU", improved=False) == "[validate] step 50: no metric defined; best.pt kept"
