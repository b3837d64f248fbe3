"""Validation during training: av2's official metrics and the 2024 challenge's bucketed metric over the
validation pairs, spread over every rank.

On AV2 val (~23.5k pairs at ~20 pairs/s on one GPU) a validation on rank 0 alone takes ~20 minutes while the
other ranks wait in a collective, past NCCL's default 10-minute timeout. Here every rank validates its own
share, in rounds of one batch each: after every round all ranks check the preemption flag together, so no
rank ever waits for more than one batch of another, and a SIGUSR1 during validation stops it within a
batch. The per-pair rows are then gathered, put back in pair order and summarized once (av2's
``results_to_dict``): the metrics equal those of a one-process validation exactly, whatever the world size.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.contracts.pairs import Av2Truth, PairLabels
from deflow_pipeline.devices import Distributed
from deflow_pipeline.geometry import SweepRows
from deflow_pipeline.metrics.bucketed import STATS_COLUMNS, summarize_buckets
from deflow_pipeline.metrics.official import (
    official_subset,
    summarize,
)
from deflow_pipeline.metrics.scoring import scoring_pair
from deflow_pipeline.progress import Progress, ProgressMode
from deflow_pipeline.settings.training import BUCKETED_METRIC, ValSubset

Rows = dict[str, list[Any]]


def validation_pairs(dataset: PairDataset, subset: ValSubset) -> list[int]:
    """The dataset positions validated: every pair, or av2's every-5th-pair subset (as the eval stage uses)."""
    if subset == "all":
        return list(range(len(dataset)))
    keys = list(zip(dataset.log_ids.tolist(), dataset.timestamps_ns_0.tolist()))
    per_log: dict[str, list[int]] = {}
    for log_id, t0 in keys:
        per_log.setdefault(log_id, []).append(t0)
    chosen = official_subset(list(per_log.items()))
    return [position for position, key in enumerate(keys) if key in chosen]


@dataclass(frozen=True)
class ValidationShare:
    """The batches (lists of dataset positions) one rank validates, and how many rounds every rank runs."""

    batches: tuple[tuple[int, ...], ...]
    rounds: int

    @classmethod
    def of(cls, positions: Sequence[int], batch_size: int, rank: int, world_size: int) -> ValidationShare:
        all_batches = [tuple(positions[i : i + batch_size]) for i in range(0, len(positions), batch_size)]
        rounds = -(-len(all_batches) // world_size)
        return cls(tuple(all_batches[rank::world_size]), rounds)


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    dataset: PairDataset,
    positions: Sequence[int],
    device: torch.device,
    ctx: Distributed,
    batch_size: int = 1,
    workers: int = 0,
    progress: ProgressMode = "off",
    progress_interval_s: float = 30.0,
    should_stop: Callable[[], bool] = lambda: False,
) -> dict[str, float] | None:
    """Official AV2 metrics (av2's functions, point-weighted) and the 2024 challenge's mean dynamic normalized
    EPE (key :data:`BUCKETED_METRIC`) over ``positions``, in every process of ``ctx``.

    All processes must call it together. Returns None, in every process, when ``should_stop()`` became true
    in any of them (checked after every round).
    """
    share = ValidationShare.of(positions, batch_size, ctx.rank, ctx.world_size)
    was_training = model.training
    model.eval()
    rows: list[tuple[int, tuple[Rows, pd.DataFrame]]] = []
    loader = iter(DataLoader(dataset, batch_sampler=[list(batch) for batch in share.batches], collate_fn=collate_pairs,
                             num_workers=workers if share.batches else 0))
    bar = Progress(len(positions), "validate", "pair", progress if ctx.is_main else "off", progress_interval_s)
    stopped = False
    for round_number in range(share.rounds):
        if round_number < len(share.batches):
            batch_positions = share.batches[round_number]
            rows.extend(zip(batch_positions, _batch_rows(model, next(loader), device)))
        # Rank 0 sees its own rounds; the others advance at the same pace, so this is the split's progress.
        bar.update(min(ctx.world_size * batch_size, len(positions) - bar.done))
        if ctx.any(should_stop()):
            stopped = True
            break
    bar.close()
    model.train(was_training)
    if stopped:
        return None
    gathered = sorted((row for share_rows in ctx.gather(rows) for row in share_rows), key=lambda item: item[0])
    metrics = summarize(pair_rows for _, (pair_rows, _) in gathered)
    # The 2024 challenge's metric on its own point set (as the eval stage scores it), from every pair's sums.
    buckets = [pair_buckets for _, (_, pair_buckets) in gathered]
    stats = pd.concat(buckets, ignore_index=True) if buckets else pd.DataFrame(columns=list(STATS_COLUMNS))
    metrics[BUCKETED_METRIC] = summarize_buckets(stats).mean_dynamic_normalized_epe
    return metrics


def _batch_rows(model: torch.nn.Module, batch: Any, device: torch.device) -> list[tuple[Rows, pd.DataFrame]]:
    """av2's rows and the 2024 metric's bucket sums for each pair of a batch, in batch order."""
    batch = batch.to(device)
    output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size)
    if batch.labels is None or batch.truth is None:
        raise ValueError("validation needs av2's ground truth: open a labelled dataset with PairDataset(path, ALL_PARTS)")
    labelled, truth = batch.labels, batch.truth
    owner = batch.pc0_batch.cpu().numpy()
    pc0_ego0, predicted = truth.pc0_ego0_m.cpu().numpy(), output.flow_residual_m.float().cpu().numpy()
    flow, dynamic = truth.flow_m.cpu().numpy(), truth.is_dynamic.cpu().numpy()
    labels, valid, category = (labelled.flow_residual_m.cpu().numpy(), labelled.is_valid.cpu().numpy(),
                               labelled.category.cpu().numpy())
    ego_motion, exact_ego_motion = truth.ego1_SE3_ego0_av2.cpu().numpy(), batch.ego1_SE3_ego0.cpu().numpy()
    pc0_index, num_rows = truth.pc0_index.cpu().numpy(), truth.num_points_raw_0.cpu().numpy()
    rows = []
    for b in range(batch.batch_size):
        mine = np.flatnonzero(owner == b)
        pair = scoring_pair(pc0_ego0[mine], SweepRows(pc0_index[mine], int(num_rows[b])), exact_ego_motion[b], ego_motion[b],
                            PairLabels(labels[mine], valid[mine], category[mine]), Av2Truth(flow[mine], dynamic[mine]),
                            truth.challenge2024[b])
        scores = pair.score(predicted[mine])
        rows.append((scores.official, scores.buckets))
    return rows


__all__ = ["ValSubset", "ValidationShare", "validate", "validation_pairs"]
