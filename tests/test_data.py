"""The training data loader: HDF5 files opened in forked DataLoader workers read the same pairs as one process."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace


@pytest.mark.slow
def test_forked_workers_read_what_one_process_reads(tmp_path, make_dataset) -> None:
    manifest = make_dataset({"log-a": 4, "log-b": 3, "log-c": 3})
    run = preprocess(PreprocessConfig(dataset="synthetic", split="val"), Workspace.at(Store(tmp_path / "store"), manifest))
    assert run.status == "complete"
    dataset = PairDataset(run.artifact_path)
    serial = [dataset[k] for k in range(len(dataset))]  # the parent now holds open HDF5 handles: forks inherit them
    assert dataset._handles
    order = [[k] for k in reversed(range(len(dataset)))] * 2  # every worker reads every file, twice
    loader = DataLoader(dataset, batch_sampler=order, collate_fn=collate_pairs, num_workers=2, multiprocessing_context="fork")
    for indices, batch in zip(order, loader):
        expected = serial[indices[0]]
        assert batch.keys == [expected["key"]]
        # the same bytes read from the same file in a worker and in the parent: no arithmetic, so exact
        torch.testing.assert_close(batch.pc0, torch.from_numpy(expected["pair"].pc0_ego1_m).float(), rtol=0, atol=0)
        np.testing.assert_array_equal(batch.require_labels().flow_residual_m.numpy(), expected["pair"].require_labels().flow_residual_m)
