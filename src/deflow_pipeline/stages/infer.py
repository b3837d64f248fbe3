"""The infer stage: predicted flow for every pair of a preprocess artifact, and the AV2 submission archive.

Items are logs: ``data/<log_id>.h5`` holds each pair's residual flow of its kept points and (``full_flow``) AV2's
full flow of every row of sweep t0; official-subset pairs get av2's submission file and mask
(``deflow_pipeline.submission``). When every log is done, ``submission.zip`` is packed and checked by av2's
``make_submission_archive`` against the official mask archive (``mask_file``) or our ``masks.zip``.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.config import canonical_json
from deflow_pipeline.contracts.mask_archive import MaskArchive
from deflow_pipeline.contracts.pairs import NO_PARTS, FramePair, pairs_by_log, read_index
from deflow_pipeline.contracts.predictions import PairPrediction, write_log_predictions
from deflow_pipeline.devices import select_device
from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.inference.predictor import Predictor, load_predictor
from deflow_pipeline.kernel import ItemResult, ItemWork, RunOptions, Stage, StageRun, Target, run_stage
from deflow_pipeline.metrics.official import evaluated_pairs
from deflow_pipeline.references import Request, resolve_infer
from deflow_pipeline.specs import InferConfig, InferRunConfig
from deflow_pipeline.store import (
    FREE_SPACE_MARGIN_BYTES,
    ArtifactStatus,
    InputArtifact,
    ItemStatus,
    Manifest,
    atomic_dir,
    atomic_path,
    remove_temporaries,
    require_free_space,
)
from deflow_pipeline.submission import SUBMISSION_ZIP, full_flow, pack_submission, submission_pairs, write_submission_file
from deflow_pipeline.version import code_version
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True, eq=False)
class InferPlan:
    """What the predictions of one predictor on one preprocess artifact need, resolved once per run."""

    config: InferConfig
    data: InputArtifact
    predictor: Predictor
    official_masks: MaskArchive | None
    index: pd.DataFrame
    workspace: Workspace

    @property
    def data_path(self) -> Path:
        return self.data.path

    @functools.cached_property
    def submitted(self) -> set[tuple[str, int]]:
        """The (log_id, t0) of the pairs that go into the submission (none without one)."""
        return submission_pairs(pairs_by_log(self.index), self.official_masks) if self.config.submission else set()

    @functools.cached_property
    def predicted(self) -> set[tuple[str, int]]:
        """The pairs predicted: the subset's (every pair, or av2's every-5th of the split) and the submission's."""
        chosen = evaluated_pairs(pairs_by_log(self.index), self.config.subset)
        return {(log_id, t0) for log_id, timestamps in chosen.items() for t0 in timestamps} | self.submitted

    @functools.cached_property
    def logs(self) -> dict[str, tuple[str, int]]:
        """Each log with a pair to predict: its pairs file and how many, from the index read once."""
        wanted = self.index[[(str(log_id), int(t0)) in self.predicted
                             for log_id, t0 in zip(self.index["log_id"], self.index["timestamp_ns_0"])]]
        grouped = wanted.groupby("log_id")["file"]
        return {str(log_id): (str(files.iloc[0]), len(files)) for log_id, files in grouped}


class InferStage(Stage[InferConfig, InferPlan]):
    name = "infer"
    config_type = InferConfig
    progress_unit = "pair"

    resolve = staticmethod(resolve_infer)

    def open(self, request: Request, workspace: Workspace) -> Target[InferPlan]:
        config: InferConfig = request.config
        data = request.inputs["data"]
        index = read_index(data.path)
        if config.submission and config.mask_file is None and not config.own_masks and not bool(index["labelled"].all()):
            # A test split's submission packed against our masks would be refused by the board, or worse, scored
            # on other points than it predicted: that needs saying, not a default.
            raise ConfigError(f"infer on {config.data}: an unlabelled split's submission.zip is what a leaderboard takes, so it "
                              "needs the official mask archive (--mask-file <masks.zip from the challenge>); --own-masks packs it "
                              "against this project's masks instead, for a local check (the artifact records it)")
        artifact = workspace.store.open(request.spec)  # the mask file checked by the resolution
        predictor = load_predictor(request.predictors[0])
        # What the references resolved to, by id: the same artifact gives the same file whatever it was named.
        InferRunConfig({**config.to_dict(), "data": data.id}, data.id, predictor.name, predictor.identity,
                       predictor.train_artifact.name if predictor.train_artifact else None).write_if_changed(artifact.path)
        official_masks = MaskArchive(Path(config.mask_file)) if config.mask_file is not None else None
        plan = InferPlan(config, data, predictor, official_masks, index, workspace)
        return Target(artifact, tuple(sorted(plan.logs)), plan)

    def item_weight(self, target: Target[InferPlan], item: str) -> int:
        return target.context.logs[item][1]

    @contextlib.contextmanager
    def prepare(self, target: Target[InferPlan], options: RunOptions, todo: Sequence[str]) -> Iterator[ItemWork]:
        plan = target.context
        if not todo:
            yield functools.partial(self.run_item, target)
            return
        device = select_device(options.device)
        predictor = plan.predictor.to(device)
        # Points and poses, no label; a multi-frame model's windows for every pair (history repeats at a log's start).
        dataset = PairDataset(plan.data_path, NO_PARTS, num_frames=predictor.num_frames, whole_windows=False)
        positions: dict[str, list[int]] = {}  # the predicted pairs' places in the data (windows read around them)
        for position, (log_id, t0) in enumerate(zip(dataset.log_ids.tolist(), dataset.timestamps_ns_0.tolist())):
            if (log_id, t0) in plan.predicted:
                positions.setdefault(log_id, []).append(position)
        run = _LogPredictor(
            plan=plan, predictor=predictor, device=device, dataset=dataset, positions=positions, batch_size=options.batch_size,
            full_flow=plan.config.full_flow, subset=plan.submitted, artifact_path=target.artifact.path,
            file_attrs={"artifact_id": target.artifact.id, "data_artifact_id": plan.data.id, "predictor": predictor.name,
                        "predictor_identity": canonical_json(predictor.identity),
                        "config": canonical_json(target.artifact.spec.config), "code_version": canonical_json(code_version())})
        yield lambda log_id: run.log(target, log_id)

    def is_finalized(self, target: Target[InferPlan], manifest: Manifest) -> bool:
        return not target.context.config.submission or manifest.has_stage_file(SUBMISSION_ZIP)

    def finalize(self, target: Target[InferPlan], manifest: Manifest) -> Sequence[Path] | None:
        if not target.context.config.submission:
            return None
        return pack_submission(target.artifact.path, target.context.official_masks)

    def summarize(self, target: Target[InferPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        pairs = sum(state.details.get("num_pairs", 0) for state in manifest.items.values() if state.status == ItemStatus.DONE)
        notes = [f"predictor: {target.context.predictor.name}"]
        submission = None
        if manifest.status == ArtifactStatus.COMPLETE and manifest.has_stage_file(SUBMISSION_ZIP):
            submission = target.artifact.path / SUBMISSION_ZIP
            notes.append(f"submission: {submission} (checked by av2's make_submission_archive)")
            if target.context.official_masks is None and target.context.config.own_masks:
                notes.append("packed against this project's own masks (--own-masks): a local check, not a leaderboard entry")
        return f"{pairs} pairs", notes, {"predictor": target.context.predictor.name, "submission": submission}


@dataclass
class _LogPredictor:
    """One run's predictions, a log at a time: the model on its device, the pairs, the submission subset."""

    plan: InferPlan
    predictor: Predictor
    device: torch.device
    dataset: PairDataset
    positions: dict[str, list[int]]
    batch_size: int
    full_flow: bool
    subset: set[tuple[str, int]]
    file_attrs: dict[str, Any]
    artifact_path: Path

    def log(self, target: Target[InferPlan], log_id: str) -> ItemResult:
        """Write one log's predictions file and its submission files and masks; return the files."""
        started = time.perf_counter()
        artifact = target.artifact
        output = artifact.path / "data" / f"{log_id}.h5"
        submission_dir = artifact.path / "submission" / log_id
        masks_dir = artifact.path / "masks" / log_id
        remove_temporaries([output, submission_dir, masks_dir, artifact.item_record_path(log_id)])
        pairs_file = self.plan.data_path / self.plan.logs[log_id][0]
        # HDF5 cannot fail cleanly on a full disk: predictions (and full flow) take at most about the pairs' size.
        require_free_space(output, 2 * pairs_file.stat().st_size + FREE_SPACE_MARGIN_BYTES)
        with atomic_path(output) as tmp, atomic_dir(submission_dir) as tmp_submission, atomic_dir(masks_dir) as tmp_masks:
            tmp_submission.mkdir(parents=True)
            tmp_masks.mkdir(parents=True)

            def written(predicted: Iterator[tuple[FramePair, PairPrediction]]) -> Iterator[PairPrediction]:
                for pair, prediction in predicted:
                    if (pair.log_id, pair.sweep0.timestamp_ns) in self.subset:
                        write_submission_file(pair, prediction.flow_residual_m, prediction.full_flow_m,
                                              self.plan.official_masks, tmp_submission, tmp_masks)
                    yield prediction

            count = write_log_predictions(tmp, {**self.file_attrs, "log_id": log_id}, written(self.predict(self.positions[log_id])))
            names = sorted(p.name for p in tmp_submission.iterdir())
        files = [output] + [submission_dir / name for name in names]
        files += sorted(masks_dir.iterdir()) if masks_dir.is_dir() else []
        return files, {"num_pairs": count, "submission_pairs": len(names), "seconds": round(time.perf_counter() - started, 3)}

    def predict(self, positions: list[int]) -> Iterator[tuple[FramePair, PairPrediction]]:
        """Each pair with its prediction, ``batch_size`` pairs per forward pass. Writes nothing."""
        for start in range(0, len(positions), self.batch_size):
            samples = [self.dataset[position] for position in positions[start : start + self.batch_size]]  # windows too
            pairs: list[FramePair] = [sample["pair"] for sample in samples]
            batch = collate_pairs(samples).to(self.device)
            residual, in_range = self.predictor.residual_flow(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size,
                                                              batch.history)
            residual_np, in_range_np = residual.cpu().numpy(), in_range.cpu().numpy()
            offsets = np.cumsum([0] + [len(pair.pc0_ego1_m) for pair in pairs])
            for b, pair in enumerate(pairs):
                pair_residual = residual_np[offsets[b] : offsets[b + 1]]
                # Finite in float32 is not enough: the submission files are float16, whose largest value is 65504 m.
                bad = int((~np.isfinite(pair_residual.astype(np.float16)).all(axis=1)).sum())
                if bad:
                    raise PipelineError(f"{self.predictor.name}: NaN/inf flow (or beyond float16's 65504 m) for {bad} of "
                                        f"{len(pair_residual)} points of pair {pair.log_id}/{pair.sweep0.timestamp_ns}: nothing is "
                                        "written for this log (a diverged or damaged model)")
                full = full_flow(pair, pair_residual) if self.full_flow else None
                yield pair, PairPrediction(
                    timestamp_ns_0=pair.sweep0.timestamp_ns,
                    timestamp_ns_1=pair.sweep1.timestamp_ns,
                    flow_residual_m=pair_residual,
                    in_range=in_range_np[offsets[b] : offsets[b + 1]],
                    num_points_raw_0=pair.sweep0.num_points_raw,
                    full_flow_m=full,
                )


def infer(config: InferConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Predict every pair of this shard's logs; pack the submission when all logs of the artifact are done."""
    return run_stage(InferStage(), config, workspace or Workspace.at(), options)


__all__ = ["InferConfig", "InferStage", "infer"]
