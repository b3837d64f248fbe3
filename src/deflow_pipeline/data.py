"""Training data: frame pairs from a preprocess artifact, batched without padding, in a seeded order.

HDF5 files are opened lazily inside each process that reads them (DataLoader workers included), never
before a fork. A batch is ragged: points of all pairs concatenated, with a per-point pair index.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from deflow_pipeline.errors import InputError
from deflow_pipeline.pairs import Challenge2024Points, FramePair, open_pairs_file, read_index, read_pair
from deflow_pipeline.pseudolabels import open_pseudolabels_file, read_pair_pseudolabels

os.environ.setdefault("HDF5_USE_FILE_LOCKING", "FALSE")  # shared cluster filesystems refuse HDF5 locks


@dataclass
class PairBatch:
    """A ragged batch of ``batch_size`` frame pairs (ego frame of t1, metres)."""

    pc0: Tensor  # (N0, 3)
    pc0_batch: Tensor  # (N0,) pair index
    pc1: Tensor  # (N1, 3)
    pc1_batch: Tensor  # (N1,)
    ego1_SE3_ego0: Tensor  # (B, 4, 4) float64
    flow: Tensor | None  # (N0, 3) residual labels
    flow_is_valid: Tensor | None  # (N0,)
    flow_category: Tensor | None  # (N0,)
    batch_size: int
    keys: list[tuple[str, str]]  # (log_id, group) of each pair
    # av2's convention, for validation with av2's ground truth (a dataset opened with av2=True); else None
    pc0_ego0: Tensor | None = None  # (N0, 3) the sweep file's values, ego frame t0
    ego1_SE3_ego0_av2: Tensor | None = None  # (B, 4, 4) float32
    flow_av2: Tensor | None = None  # (N0, 3) av2's full flow (float16 values)
    flow_is_dynamic_av2: Tensor | None = None  # (N0,)
    pc0_index: Tensor | None = None  # (N0,) row of each pc0 point in its sweep file t0
    num_points_raw_0: Tensor | None = None  # (B,) rows of each pair's sweep file t0
    challenge2024: list[Challenge2024Points] | None = None  # each pair's 2024 challenge points (labelled, av2=True)
    # SeFlow's pseudo-labels (a dataset opened with pseudolabels=...): cluster id, 0 = static; else None
    pc0_cluster: Tensor | None = None  # (N0,)
    pc1_cluster: Tensor | None = None  # (N1,)

    def to(self, device: torch.device | str) -> PairBatch:
        moved: dict[str, Any] = {}
        for item in fields(self):
            value = getattr(self, item.name)
            moved[item.name] = value.to(device, non_blocking=True) if isinstance(value, Tensor) else value
        return PairBatch(**moved)


class PairDataset(Dataset[dict[str, Any]]):
    """The pairs of a preprocess artifact's done logs, in index order (log, then time).

    The index is held as a few numpy columns (a log number, a group name, a t0 timestamp per pair), not as
    Python objects: a DataLoader worker touching a list of 110k tuples would copy every page of it (reference
    counts are writes), an array's pages stay shared with the parent (``bench/loader.py`` measures both).
    """

    def __init__(self, artifact_path: Path, av2: bool = False, pseudolabels: Path | None = None, labels: bool = True) -> None:
        """``av2``: also read av2's convention (validation, inference); training does without it.
        ``pseudolabels``: a pseudolabel artifact of these pairs, read beside them; ``labels=False``: no flow label."""
        self.artifact_path = Path(artifact_path)
        self.av2 = av2
        self.pseudolabels = Path(pseudolabels) if pseudolabels is not None else None
        self.read_labels = labels
        index = read_index(self.artifact_path)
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
        return read_pair(self.artifact_path / relative, group, self._handle(relative), av2=self.av2, labels=self.read_labels)

    def __getitem__(self, index: int) -> dict[str, Any]:
        pair = self.pair(index)
        sample = pair_sample(pair)
        if self.pseudolabels is not None:
            relative = str(self.files[self.file_numbers[index]])
            labels = read_pair_pseudolabels(self.pseudolabels / relative, pair.group_name, self._handle(relative, self.pseudolabels),
                                            len(pair.pc0_ego1_m), len(pair.pc1_ego1_m))
            sample.update(pc0_cluster=labels.pc0_cluster, pc1_cluster=labels.pc1_cluster)
        return sample


def pair_sample(pair: FramePair) -> dict[str, Any]:
    """What :func:`collate_pairs` takes: the arrays of one pair."""
    return {
        "key": (pair.log_id, pair.group_name),
        "pc0": pair.pc0_ego1_m,
        "pc1": pair.pc1_ego1_m,
        "ego1_SE3_ego0": pair.ego1_SE3_ego0,
        "flow": pair.flow_residual_m,
        "flow_is_valid": pair.flow_is_valid,
        "flow_category": pair.flow_category,
        "pc0_ego0": pair.pc0_ego0_m,
        "ego1_SE3_ego0_av2": pair.ego1_SE3_ego0_av2,
        "flow_av2": pair.flow_av2_m,
        "flow_is_dynamic_av2": pair.flow_is_dynamic_av2,
        "pc0_index": pair.pc0_index,
        "num_points_raw_0": pair.num_points_raw_0,
        "challenge2024": pair.challenge2024,
    }


def collate_pairs(samples: list[dict[str, Any]]) -> PairBatch:
    """Concatenate pairs of any sizes; no point is dropped or padded."""
    def cat(name: str, dtype: torch.dtype) -> Tensor:
        return torch.from_numpy(np.concatenate([s[name] for s in samples])).to(dtype)

    def batch_index(name: str) -> Tensor:
        return torch.cat([torch.full((len(s[name]),), b, dtype=torch.int64) for b, s in enumerate(samples)])

    labelled = all(s["flow"] is not None for s in samples)
    av2 = all(s.get("ego1_SE3_ego0_av2") is not None for s in samples)
    av2_labelled = av2 and all(s.get("flow_av2") is not None for s in samples)
    pseudolabelled = all(s.get("pc0_cluster") is not None for s in samples)
    return PairBatch(
        pc0=cat("pc0", torch.float32),
        pc0_batch=batch_index("pc0"),
        pc1=cat("pc1", torch.float32),
        pc1_batch=batch_index("pc1"),
        ego1_SE3_ego0=torch.from_numpy(np.stack([s["ego1_SE3_ego0"] for s in samples])),
        flow=cat("flow", torch.float32) if labelled else None,
        flow_is_valid=cat("flow_is_valid", torch.bool) if labelled else None,
        flow_category=cat("flow_category", torch.int64) if labelled else None,
        batch_size=len(samples),
        keys=[s["key"] for s in samples],
        pc0_ego0=cat("pc0_ego0", torch.float32) if av2 else None,
        ego1_SE3_ego0_av2=torch.from_numpy(np.stack([s["ego1_SE3_ego0_av2"] for s in samples])) if av2 else None,
        flow_av2=cat("flow_av2", torch.float32) if av2_labelled else None,
        flow_is_dynamic_av2=cat("flow_is_dynamic_av2", torch.bool) if av2_labelled else None,
        pc0_index=cat("pc0_index", torch.int64) if av2 else None,
        num_points_raw_0=torch.tensor([s["num_points_raw_0"] for s in samples], dtype=torch.int64) if av2 else None,
        challenge2024=[s["challenge2024"] for s in samples] if all(s.get("challenge2024") is not None for s in samples) else None,
        pc0_cluster=cat("pc0_cluster", torch.int64) if pseudolabelled else None,
        pc1_cluster=cat("pc1_cluster", torch.int64) if pseudolabelled else None,
    )


@dataclass(frozen=True)
class EffectiveBatchPlan:
    """How an epoch's seeded permutation splits into steps, devices and accumulation micro-batches.

    Step k of an epoch uses the pairs ``perm[k*G : (k+1)*G]`` with ``G = per_device × world × accumulation``;
    micro-batch ``a`` of rank ``r`` takes slice ``r*A + a`` of size ``per_device``. So the pairs of a step do
    not depend on how they are spread over devices. An epoch's incomplete last step is dropped, so every
    rank does the same number of steps.
    """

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
    if len(dataset) == 0:
        raise InputError(dataset.artifact_path, f"{role} data has no pairs")
    if not dataset.labelled:
        raise InputError(dataset.artifact_path, f"{role} data has no flow labels (an unlabelled split)")
