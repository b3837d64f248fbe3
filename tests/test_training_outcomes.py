"""Bounds on what training reaches, each held to every CPU setting bench/cpu_matrix.py emulates (docs/cpu-matrix.md):
a model that can fit one pair (the overfit check).

A trained model's numbers move with the processor's float32 kernels and the thread count, so a bound here is the
spread the matrix measured with a stated margin, and CI runs this file under every setting of the matrix."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import Outcomes

from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store
from deflow_pipeline.training.checkpointer import Checkpointer
from deflow_pipeline.workspace import Workspace

CPU = RunOptions(device="cpu", workers=0)
SMALL_MODEL = {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2}
#: One pair with movers to fit.
ONE_PAIR = {"seed": 3, "logs": {"train": 1}, "sweeps_per_log": 2, "num_structures": 6, "num_moving_agents": 10,
            "lidar": {"azimuth_steps": 240, "num_beams": 32}}  # fmt: skip
#: The overfit check's bound on EPE FD over the baseline's: the largest ratio the CPU matrix measured times 1.25,
#: rounded up to 0.05 (docs/cpu-matrix.md lists what each setting measured).
OVERFIT_BOUND = 0.6


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    folder = tmp_path_factory.mktemp("outcomes")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"one": {"kind": "synthetic", "generator": ONE_PAIR}}}))
    workspace = Workspace.at(Store(folder / "store"), manifest)
    assert synth("one", workspace).status == "complete"
    assert preprocess(PreprocessConfig(dataset="one", split="train"), workspace).status == "complete"
    return workspace


@pytest.mark.slow
@pytest.mark.training_outcome
def test_a_few_dozen_steps_overfit_one_pair(workspace: Workspace, monkeypatch: pytest.MonkeyPatch, outcome: Outcomes) -> None:
    """A broken loss, optimiser step or label alignment fails here: 40 steps on one pair must fit it.

    The bound on EPE FD over the ego-motion baseline's is OVERFIT_BOUND: docs/cpu-matrix.md lists what each CPU
    setting measured and docs/robustness.md how the margin was chosen. An untrained or mis-aligned model stays near 1×.
    """
    config = TrainConfig(train_data="one/train", val_data="one/train", model=SMALL_MODEL, learning_rate=4e-4,  # type: ignore[arg-type]
                         epochs=40, effective_batch_size=1, batch_size_per_device=1, val_every_epochs=40, val_subset="all",
                         checkpoint_every_steps=15)
    saved_at: list[int] = []
    save_last = Checkpointer.save_last
    monkeypatch.setattr(Checkpointer, "save_last", lambda self, model, optimizer, state: (saved_at.append(state.step),
                                                                                         save_last(self, model, optimizer, state)))
    run = train(config, workspace, CPU)
    assert run.status == "complete"
    # last.pt every 15 steps and at the end (after the validation), not after each of the 40 one-pair epochs.
    assert saved_at == [15, 30, 40]
    result = evaluate(EvalConfig(data="one/train", subset="all", runs=[f"{run.artifact_id}:last"], bev_pairs=0), workspace, CPU)
    runs = {entry.name == "ego-motion": entry.official for entry in result.details["summary"].runs}
    baseline, fitted = runs[True]["EPE/Foreground/Dynamic"], runs[False]["EPE/Foreground/Dynamic"]
    assert baseline > 0.2  # the pair has movers to fit
    assert np.isfinite(runs[False]["EPE 3-Way Average"])
    outcome.below("EPE FD / the baseline's after 40 steps", fitted / baseline, OVERFIT_BOUND)
