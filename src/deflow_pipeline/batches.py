"""Training data: frame pairs (or N-frame windows) from a preprocess artifact, batched without padding, in a seeded
order. HDF5 files are opened lazily in each process that reads them, never before a fork; a batch is ragged (points
of all pairs concatenated, with a per-point pair index).
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from deflow_pipeline.contracts.pairs import (
    LABELS_ONLY,
    FramePair,
    PairPart,
    open_pairs_file,
    read_index,
    read_pair,
    read_window,
    window_pairs,
)
from deflow_pipeline.contracts.pseudolabels import open_pseudolabels_file, read_pair_pseudolabels
from deflow_pipeline.errors import InputError, PipelineError

os.environ.setdefault("HDF5_USE_FILE_LOCKING", "FALSE")  # shared cluster filesystems refuse HDF5 locks


@dataclass
class BatchLabels:
    """The flow labels of a batch's pc0 points (:class:`~deflow_pipeline.contracts.pairs.PairLabels`, concatenated)."""

    flow_residual_m: Tensor  # (N0, 3) float32, metres per pair
    is_valid: Tensor  # (N0,) bool
    category: Tensor  # (N0,) int64
    instance: Tensor | None = None  # (N0,) int64, the store's per-log object ids (0: none); None if a pair lacks them


@dataclass
class BatchClusters:
    """SeFlow's pseudo-labels of a batch: a cluster id per point, 0 = static (``deflow_pipeline.contracts.pseudolabels``)."""

    pc0: Tensor  # (N0,) int64
    pc1: Tensor  # (N1,) int64


@dataclass
class PairBatch:
    """A ragged batch of ``batch_size`` frame pairs (ego frame of t1, metres) and the parts its pairs were read
    with: ``labels`` (training), ``clusters`` (SeFlow); None when not read. (Validation scores the pairs themselves,
    as eval does: ``training.validation.collate_scored``.)"""

    pc0: Tensor  # (N0, 3)
    pc0_batch: Tensor  # (N0,) pair index
    pc1: Tensor  # (N1, 3)
    pc1_batch: Tensor  # (N1,)
    ego1_SE3_ego0: Tensor  # (B, 4, 4) float64
    batch_size: int
    keys: list[tuple[str, str]]  # (log_id, group) of each pair
    labels: BatchLabels | None = None
    clusters: BatchClusters | None = None
    #: Windows of N frames: the N-2 frames before pc0, oldest first, each ``(points (M, 3), pair index (M,))`` in
    #: the ego frame of t1 (``contracts.pairs.read_window``); empty for pairs.
    history: tuple[tuple[Tensor, Tensor], ...] = ()

    def to(self, device: torch.device | str) -> PairBatch:
        return _moved(self, device)

    def require_labels(self) -> BatchLabels:
        if self.labels is None:
            raise PipelineError(f"batch of {self.keys[0][0]}/{self.keys[0][1]}...: its pairs were read without flow labels")
        return self.labels

    def require_clusters(self) -> BatchClusters:
        if self.clusters is None:
            raise PipelineError(f"batch of {self.keys[0][0]}/{self.keys[0][1]}...: its pairs were read without pseudo-labels")
        return self.clusters


def _moved(record: Any, device: torch.device | str) -> Any:
    """A batch (or one of its parts) with every tensor on ``device``."""
    values: dict[str, Any] = {}
    for item in fields(record):
        value = getattr(record, item.name)
        if isinstance(value, Tensor):
            value = value.to(device, non_blocking=True)
        elif item.name == "history":
            value = tuple((points.to(device, non_blocking=True), batch.to(device, non_blocking=True)) for points, batch in value)
        elif isinstance(value, (BatchLabels, BatchClusters)):
            value = _moved(value, device)
        values[item.name] = value
    return type(record)(**values)


class PairDataset(Dataset[dict[str, Any]]):
    """The pairs of a preprocess artifact's done logs, in index order (log, then time). The index is held as numpy
    columns, not Python objects: a DataLoader worker touching a list of tuples copies its pages (reference counts are
    writes), while an array's pages stay shared with the parent (``bench/loader.py``)."""

    def __init__(self, artifact_path: Path, parts: Collection[PairPart] = LABELS_ONLY, pseudolabels: Path | None = None,
                 logs: Collection[str] | None = None, num_frames: int = 2, whole_windows: bool = True) -> None:
        """``parts``: what to read of each pair beyond its points (:func:`~deflow_pipeline.contracts.pairs.read_pair`):
        training its labels, validation everything, inference and self-supervised training nothing.
        ``pseudolabels``: a pseudolabel artifact of these pairs, read beside them; ``logs``: only these logs' pairs.
        ``num_frames`` > 2 reads windows (the pair and its N-2 frames of history); ``whole_windows``: only the pairs
        whose window lies inside its log (training's rule), else every pair, history repeating at a log's start."""
        self.artifact_path = Path(artifact_path)
        self.parts = frozenset(parts)
        self.pseudolabels = Path(pseudolabels) if pseudolabels is not None else None
        self.num_frames = num_frames
        index = read_index(self.artifact_path)
        if logs is not None:  # only these logs' pairs (those an incomplete pseudolabel artifact has labels for)
            index = index[index["log_id"].astype(str).isin(set(logs))].reset_index(drop=True)
        #: The most sweeps of one log (its pairs + 1): what a window longer than every log is told with.
        self.longest_log_sweeps = int(index.groupby("log_id").size().max()) + 1 if len(index) else 0
        if num_frames > 2 and whole_windows:
            index = window_pairs(index, num_frames)
        self.files, file_numbers = np.unique(np.asarray(index["file"], dtype=str), return_inverse=True)
        self.file_numbers = file_numbers.astype(np.int32)
        self.groups = np.asarray(index["group"], dtype=np.bytes_)
        self.log_names, log_numbers = np.unique(np.asarray(index["log_id"], dtype=str), return_inverse=True)
        self.log_numbers = log_numbers.astype(np.int32)
        self.timestamps_ns_0 = np.asarray(index["timestamp_ns_0"], dtype=np.int64)
        self.labelled = bool(index["labelled"].all()) if len(index) else False
        self._handles: dict[str, h5py.File] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.file_numbers)

    @property
    def log_ids(self) -> np.ndarray:
        """The log id of every pair (a new array; the dataset keeps one number per pair)."""
        return self.log_names[self.log_numbers]

    def _handle(self, relative: str, root: Path | None = None) -> h5py.File:
        if self._pid != os.getpid():  # a forked worker: never reuse the parent's handles
            self._handles, self._pid = {}, os.getpid()
        key = relative if root is None else f"{root}/{relative}"
        if key not in self._handles:
            self._handles[key] = (open_pairs_file(self.artifact_path / relative) if root is None
                                  else open_pseudolabels_file(root / relative))
        return self._handles[key]

    def pair(self, index: int) -> FramePair:
        relative, group = str(self.files[self.file_numbers[index]]), self.groups[index].decode()
        return read_pair(self.artifact_path / relative, group, self._handle(relative), parts=self.parts)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self.num_frames > 2:
            relative, group = str(self.files[self.file_numbers[index]]), self.groups[index].decode()
            window = read_window(self.artifact_path / relative, group, self.num_frames, self._handle(relative), parts=self.parts)
            pair = window.pair
            sample = pair_sample(pair)
            sample["history"] = [frame.points_ego1_m for frame in window.history]
        else:
            pair = self.pair(index)
            sample = pair_sample(pair)
        if self.pseudolabels is not None:
            relative = str(self.files[self.file_numbers[index]])
            labels = read_pair_pseudolabels(self.pseudolabels / relative, pair.group_name, self._handle(relative, self.pseudolabels),
                                            len(pair.pc0_ego1_m), len(pair.pc1_ego1_m))
            sample["clusters"] = (labels.pc0_cluster, labels.pc1_cluster)
        return sample


def pair_sample(pair: FramePair) -> dict[str, Any]:
    """What :func:`collate_pairs` takes: one pair and the parts it was read with (plain data: it crosses from a
    DataLoader worker by pickle). The pair's points in the ego frame of t1 are made here, in the worker."""
    pair.pc0_ego1_m, pair.pc1_ego1_m  # noqa: B018 (cached on the pair: computed by the worker, not the training process)
    return {"key": (pair.log_id, pair.group_name), "pair": pair, "clusters": None, "history": []}


def collate_pairs(samples: list[dict[str, Any]]) -> PairBatch:
    """Concatenate pairs of any sizes; no point is dropped or padded. A part is in the batch when every pair has it."""
    pairs: list[FramePair] = [sample["pair"] for sample in samples]

    def cat(arrays: list[np.ndarray], dtype: torch.dtype) -> Tensor:
        return torch.from_numpy(np.concatenate(arrays)).to(dtype)

    def stack(arrays: list[np.ndarray]) -> Tensor:
        return torch.from_numpy(np.stack(arrays))

    def batch_index(arrays: list[np.ndarray]) -> Tensor:
        return torch.cat([torch.full((len(array),), b, dtype=torch.int64) for b, array in enumerate(arrays)])

    pc0, pc1 = [pair.pc0_ego1_m for pair in pairs], [pair.pc1_ego1_m for pair in pairs]
    labels = [pair.labels for pair in pairs]
    clusters = [sample.get("clusters") for sample in samples]
    depth = min(len(sample.get("history", [])) for sample in samples)
    history = tuple((cat(frames := [sample["history"][k] for sample in samples], torch.float32), batch_index(frames))
                    for k in range(depth))
    return PairBatch(
        pc0=cat(pc0, torch.float32), pc0_batch=batch_index(pc0), pc1=cat(pc1, torch.float32), pc1_batch=batch_index(pc1),
        ego1_SE3_ego0=stack([pair.ego1_SE3_ego0 for pair in pairs]), batch_size=len(samples), keys=[sample["key"] for sample in samples],
        labels=BatchLabels(
            flow_residual_m=cat([part.flow_residual_m for part in labels if part], torch.float32),
            is_valid=cat([part.is_valid for part in labels if part], torch.bool),
            category=cat([part.category for part in labels if part], torch.int64),
            instance=(cat([part.instance_id for part in labels if part and part.instance_id is not None], torch.int64)
                      if all(part is not None and part.instance_id is not None for part in labels) else None),
        ) if all(labels) else None,
        clusters=BatchClusters(
            pc0=cat([part[0] for part in clusters if part], torch.int64),
            pc1=cat([part[1] for part in clusters if part], torch.int64),
        ) if all(part is not None for part in clusters) else None,
        history=history,
    )


@dataclass(frozen=True)
class EffectiveBatchPlan:
    """How an epoch's seeded permutation splits into steps, devices and accumulation micro-batches: step k takes
    ``perm[k*G : (k+1)*G]`` (``G = per_device × world × accumulation``), micro-batch ``a`` of rank ``r`` slice ``r*A + a``,
    so a step's pairs do not depend on the devices; an incomplete last step is dropped."""

    num_items: int
    per_device: int
    world_size: int
    accumulation: int
    seed: int

    @property
    def effective_batch(self) -> int:
        return self.per_device * self.world_size * self.accumulation

    @property
    def steps_per_epoch(self) -> int:
        return self.num_items // self.effective_batch

    def permutation(self, epoch: int) -> np.ndarray:
        return np.random.default_rng(np.random.SeedSequence([self.seed, epoch])).permutation(self.num_items)

    def micro_batches(self, epoch: int, rank: int, first_step: int = 0) -> Iterator[list[int]]:
        """This rank's micro-batches, from step ``first_step`` to the end of the epoch, in order."""
        order = self.permutation(epoch)
        b, a_count = self.per_device, self.accumulation
        for step in range(first_step, self.steps_per_epoch):
            base = step * self.effective_batch
            for a in range(a_count):
                start = base + (rank * a_count + a) * b
                yield [int(i) for i in order[start : start + b]]


def check_labelled(dataset: PairDataset, role: str) -> None:
    if len(dataset) == 0 and dataset.num_frames > 2 and dataset.longest_log_sweeps:
        raise InputError(dataset.artifact_path, f"{role} data has no window of {dataset.num_frames} frames: the longest log has "
                                                f"{dataset.longest_log_sweeps} sweeps")
    if len(dataset) == 0:
        raise InputError(dataset.artifact_path, f"{role} data has no pairs")
    if not dataset.labelled:
        raise InputError(dataset.artifact_path, f"{role} data has no flow labels (an unlabelled split)")
