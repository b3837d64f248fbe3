"""Validation during training spread over ranks: equal to one process, and never waiting past a short timeout."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import yaml

from deflow_pipeline.batches import PairDataset
from deflow_pipeline.contracts.pairs import ALL_PARTS
from deflow_pipeline.devices import Distributed
from deflow_pipeline.model.deflow import ModelConfig, ModelOutput, SceneFlowModel
from deflow_pipeline.settings.training import BUCKETED_METRIC
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.training.validation import ValidationShare, validate, validation_pairs
from deflow_pipeline.workspace import Workspace

# What these tests start (dry runs that leave their scripts for the reader, torchrun's log folders) stays in each test's own folder.
pytestmark = pytest.mark.usefixtures("own_tmpdir")

GENERATOR = {"seed": 5, "logs": {"val": 2}, "sweeps_per_log": 5, "num_structures": 6,
             "lidar": {"azimuth_steps": 240, "num_beams": 32}}  # fmt: skip
MODEL = {"voxel_size_m": 1.6, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0], "gru_iterations": 2}

# Run by torchrun in each of 2 processes: validate a seeded model on the val pairs, rank 0 writes the metrics.
SCRIPT = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import torch
    from deflow_pipeline.batches import PairDataset
    from deflow_pipeline.contracts.pairs import ALL_PARTS
    from deflow_pipeline.devices import Distributed
    from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
    from deflow_pipeline.training.validation import validate

    data, out, mode, timeout_s, batch_size, delay_s = sys.argv[1], Path(sys.argv[2]), sys.argv[3], float(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6])
    ctx = Distributed()
    ctx.start(torch.device("cpu"), timeout_s)
    torch.manual_seed(0)
    model = SceneFlowModel(ModelConfig(**json.loads(sys.argv[7])))

    class Slow(torch.nn.Module):  # a validation that takes delay_s per batch
        def __init__(self, inner):
            super().__init__()
            self.inner = inner
        def forward(self, *args):
            time.sleep(delay_s)
            return self.inner(*args)

    if mode == "busy-rank-0":  # the old way: rank 0 validates alone while the others wait in a barrier
        if ctx.rank == 0:
            time.sleep(delay_s * 8)
        ctx.barrier()
    dataset = PairDataset(Path(data), ALL_PARTS)
    metrics = validate(Slow(model), dataset, list(range(len(dataset))), torch.device("cpu"), ctx, batch_size)
    if ctx.rank == 0:
        out.write_text(json.dumps(metrics))
    ctx.stop()
""")


@pytest.fixture(scope="module")
def val_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A preprocess artifact of 8 labelled synthetic pairs (2 logs)."""
    folder = tmp_path_factory.mktemp("validation")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": GENERATOR}}}))
    workspace = Workspace.at(Store(folder / "store"), manifest)
    assert synth("mini", workspace).status == "complete"
    run = preprocess(PreprocessConfig(dataset="mini", split="val"), workspace)
    assert run.status == "complete"
    return run.artifact_path


def one_process_metrics(val_data: Path, batch_size: int) -> dict[str, float]:
    torch.manual_seed(0)
    model = SceneFlowModel(ModelConfig(**MODEL))
    dataset = PairDataset(val_data, ALL_PARTS)
    metrics = validate(model, dataset, list(range(len(dataset))), torch.device("cpu"), Distributed(), batch_size)
    assert metrics is not None
    return metrics


def torchrun(tmp_path: Path, val_data: Path, mode: str, timeout_s: float, batch_size: int, delay_s: float) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "validate.py"
    script.write_text(SCRIPT)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
               str(val_data), str(tmp_path / "metrics.json"), mode, str(timeout_s), str(batch_size), str(delay_s), json.dumps(MODEL)]
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    return subprocess.run(command, capture_output=True, text=True, env=env)


def same_metrics(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all((math.isnan(a[k]) and math.isnan(b[k])) or a[k] == b[k] for k in a)


def test_every_rank_gets_a_share_and_all_ranks_run_the_same_rounds() -> None:
    positions = list(range(11))
    shares = [ValidationShare.of(positions, 2, rank, 3) for rank in range(3)]
    assert sorted(p for share in shares for batch in share.batches for p in batch) == positions
    assert {share.rounds for share in shares} == {2} and [len(share.batches) for share in shares] == [2, 2, 2]
    assert ValidationShare.of([], 4, 1, 2) == ValidationShare((), 0)


def test_the_official_subset_is_every_fifth_pair_of_the_split(val_data: Path) -> None:
    dataset = PairDataset(val_data)
    order = sorted(range(len(dataset)), key=lambda i: (dataset.log_ids[i], dataset.timestamps_ns_0[i]))
    assert validation_pairs(dataset, "official") == sorted(order[::5])
    assert validation_pairs(dataset, "all") == list(range(len(dataset)))


def test_batched_validation_equals_one_pair_at_a_time_to_float_rounding(val_data: Path) -> None:
    # Not bit for bit: a batch sums its pillars' features in another order (measured: 9e-8 relative at most),
    # which is why val_batch_size is part of a training's id.
    batched, single = one_process_metrics(val_data, 3), one_process_metrics(val_data, 1)
    assert batched.keys() == single.keys()
    for name in single:
        assert math.isnan(single[name]) == math.isnan(batched[name]), name
        if not math.isnan(single[name]):
            assert batched[name] == pytest.approx(single[name], rel=1e-6, abs=1e-9), name


@pytest.mark.slow
def test_two_gloo_processes_give_the_metrics_of_one(val_data: Path, tmp_path: Path) -> None:
    done = torchrun(tmp_path, val_data, "validate", 60, 1, 0.0)
    assert done.returncode == 0, done.stderr[-3000:]
    assert same_metrics(json.loads((tmp_path / "metrics.json").read_text()), one_process_metrics(val_data, 1))


@pytest.mark.slow
def test_a_slow_validation_never_makes_a_rank_wait_past_a_short_timeout(val_data: Path, tmp_path: Path) -> None:
    # 8 pairs at 2 s each: 16 s of validation, 8 s per rank; no collective waits longer than one batch (2 s), so a
    # 6 s collective timeout holds with 4 s to spare for a loaded machine, while a wait for a whole rank's share fails.
    done = torchrun(tmp_path, val_data, "validate", 6, 1, 2.0)
    assert done.returncode == 0, done.stderr[-3000:]
    assert same_metrics(json.loads((tmp_path / "metrics.json").read_text()), one_process_metrics(val_data, 1))
    # The control: rank 0 busy for 16 s while rank 1 waits in a barrier exceeds the 6 s timeout and fails.
    (tmp_path / "metrics.json").unlink()
    control = torchrun(tmp_path, val_data, "busy-rank-0", 6, 1, 2.0)
    assert control.returncode != 0 and not (tmp_path / "metrics.json").exists()


class _NoMotion(torch.nn.Module):
    """Predicts a zero residual everywhere: the ego-motion baseline as a model."""

    def forward(self, pc0: torch.Tensor, pc0_batch: torch.Tensor, pc1: torch.Tensor, pc1_batch: torch.Tensor, batch_size: int, history: object = ()) -> ModelOutput:
        return ModelOutput(torch.zeros_like(pc0), torch.ones(len(pc0), dtype=torch.bool))


def test_validation_scores_and_sums_as_eval_does(excerpt_store: Path) -> None:
    # The same pairs (one subset rule), each scored by eval's own ScoringPair and summed by eval's own function:
    # validation of a model that predicts the ego motion gives the eval stage's numbers for the baseline, exactly.
    from conftest import REPO_MANIFEST

    from deflow_pipeline.evaluation.summary import METRICS_FILE, EvalSummary
    from deflow_pipeline.specs import EvalConfig
    from deflow_pipeline.stages import evaluate

    workspace = Workspace.at(Store(excerpt_store), REPO_MANIFEST)
    (data,) = (excerpt_store / "preprocess").iterdir()
    dataset = PairDataset(data, ALL_PARTS)
    ctx = Distributed()
    ours = validate(_NoMotion(), dataset, validation_pairs(dataset, "all"), torch.device("cpu"), ctx)
    run = evaluate(EvalConfig(data=data.name, runs=[], subset="all", bev_pairs=0), workspace)
    (baseline,) = EvalSummary.read(run.artifact_path / METRICS_FILE).runs
    assert ours is not None and ours.keys() == {*baseline.official, BUCKETED_METRIC}
    assert same_metrics({k: v for k, v in ours.items() if k != BUCKETED_METRIC}, dict(baseline.official))
    assert ours[BUCKETED_METRIC] == baseline.bucketed.mean_dynamic_normalized_epe
