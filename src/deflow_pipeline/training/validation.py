"""Validation during training: av2's official metrics and the bucketed metric over the validation pairs, on every rank.

Rank 0 alone would take ~20 minutes on AV2 val while the others wait past NCCL's timeout. Every rank validates its
share in rounds of one batch, checking the preemption flag together after each round; the per-pair rows are then
gathered in pair order and summarized once, so the metrics equal a one-process validation's at any world size.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader

from deflow_pipeline.batches import PairBatch, PairDataset, collate_pairs
from deflow_pipeline.devices import Distributed
from deflow_pipeline.metrics.official import evaluated_pairs
from deflow_pipeline.metrics.scoring import PairScores, ScoringPair, scoring_pair_of, split_metrics, split_scores
from deflow_pipeline.progress import Progress, ProgressMode
from deflow_pipeline.settings.training import BUCKETED_METRIC, Subset


def validation_pairs(dataset: PairDataset, subset: Subset) -> list[int]:
    """The dataset positions validated: the pairs eval scores with the same ``subset`` (one rule,
    ``metrics.official.evaluated_pairs``)."""
    keys = list(zip(dataset.log_ids.tolist(), dataset.timestamps_ns_0.tolist()))
    per_log: dict[str, list[int]] = {}
    for log_id, t0 in keys:
        per_log.setdefault(log_id, []).append(t0)
    chosen = evaluated_pairs(per_log, subset)
    return [position for position, (log_id, t0) in enumerate(keys) if t0 in chosen.get(log_id, ())]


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


def collate_scored(samples: list[dict[str, Any]]) -> tuple[PairBatch, list[ScoringPair]]:
    """A batch for the model and each pair prepared for scoring as eval prepares it (``scoring_pair_of``, in the
    loader's worker): the truth is never turned into tensors and back."""
    return collate_pairs(samples), [scoring_pair_of(sample["pair"]) for sample in samples]


@torch.no_grad()
def validate(model: torch.nn.Module, dataset: PairDataset, positions: Sequence[int], device: torch.device, ctx: Distributed,
             batch_size: int = 1, workers: int = 0, progress: ProgressMode = "off", progress_interval_s: float = 30.0,
             should_stop: Callable[[], bool] = lambda: False) -> dict[str, float] | None:
    """av2's official metrics and the 2024 mean dynamic normalized EPE (:data:`BUCKETED_METRIC`) over ``positions``,
    scored and summed by eval's own functions, in every process of ``ctx`` (all call it together). None, everywhere,
    when ``should_stop()`` became true in any of them."""
    share = ValidationShare.of(positions, batch_size, ctx.rank, ctx.world_size)
    was_training = model.training
    model.eval()
    scores: list[tuple[int, PairScores]] = []
    loader = iter(DataLoader(dataset, batch_sampler=[list(batch) for batch in share.batches], collate_fn=collate_scored,
                             num_workers=workers if share.batches else 0))
    bar = Progress(len(positions), "validate", "pair", progress if ctx.is_main else "off", progress_interval_s)
    stopped = False
    for round_number in range(share.rounds):
        if round_number < len(share.batches):
            batch, scoring = next(loader)
            scores.extend(zip(share.batches[round_number], _batch_scores(model, batch, scoring, device)))
        # Rank 0 sees its own rounds; the others advance at the same pace, so this is the split's progress.
        bar.update(min(ctx.world_size * batch_size, len(positions) - bar.done))
        if ctx.any(should_stop()):
            stopped = True
            break
    bar.close()
    model.train(was_training)
    if stopped:
        return None
    gathered = sorted((row for share_rows in ctx.gather(scores) for row in share_rows), key=lambda item: item[0])
    official, bucketed = split_metrics(*split_scores([pair_scores for _, pair_scores in gathered]))
    return {**official, BUCKETED_METRIC: bucketed.mean_dynamic_normalized_epe}


def _batch_scores(model: torch.nn.Module, batch: PairBatch, scoring: list[ScoringPair], device: torch.device) -> list[PairScores]:
    """Each pair of a batch scored on the model's prediction, in batch order."""
    batch = batch.to(device)
    output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size, batch.history)
    owner, predicted = batch.pc0_batch.cpu().numpy(), output.flow_residual_m.float().cpu().numpy()
    return [pair.score(predicted[owner == b]) for b, pair in enumerate(scoring)]


__all__ = ["ValidationShare", "collate_scored", "validate", "validation_pairs"]
