"""Checkpoints: this project's format, and import of the authors' DeFlow, FastFlow3D and DeltaFlow checkpoints.

Ours is a plain dict saved with ``torch.save`` and read with ``weights_only=True``: ``format``, ``format_version``,
``model_config``, ``points_frame``, ``state_dict``, ``source``, ``code_version`` and, for training, ``training``
(optimizer, step, epoch). ``points_frame`` is the frame the weights expect: the authors' AV2 data since mid-2024 is
in the upper lidar's frame (the ego frame shifted by about (−1.35, 0, −1.64) m), older releases and ours in the ego frame.
"""

from __future__ import annotations

import collections
import pickle
import re
import shutil
import sys
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic import ValidationError

from deflow_pipeline.config import format_validation_error
from deflow_pipeline.contracts.checkpoint_header import CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_VERSION, require_our_format
from deflow_pipeline.errors import InputError, PipelineError, brief
from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig, parse_model_config
from deflow_pipeline.model.deflow import SceneFlowModel
from deflow_pipeline.model.lightning_checkpoint import CheckpointStructureError, load_lightning_checkpoint
from deflow_pipeline.model.minkunet import MINKUNET_LAYERS, MINKUNET_PLANES
from deflow_pipeline.model.registry import FlowModel, build_model
from deflow_pipeline.store import DiskFullError, atomic_path, require_free_space
from deflow_pipeline.version import code_version

PointsFrame = Literal["ego", "up_lidar"]


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write atomically (temporary file, then rename). Never writes non-finite weights; a full disk is one
    clear error (torch's own is a C++ assertion)."""
    path = Path(path)
    tensors = {k: v for k, v in payload.get("state_dict", {}).items() if torch.is_tensor(v) and v.is_floating_point()}
    bad = [k for k, v in tensors.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise PipelineError(f"{path}: not written: {len(bad)} of {len(tensors)} weight tensors hold NaN/inf, first {bad[0]} "
                            "(the training diverged)")
    size = sum(v.numel() * v.element_size() for v in payload.get("state_dict", {}).values() if torch.is_tensor(v))
    require_free_space(path, 3 * size + (16 << 20))  # the weights, the optimizer's two moments, and room
    with atomic_path(path) as tmp:
        try:
            torch.save(_canonical(payload), tmp)
        except RuntimeError as error:  # torch reports a full disk as a failed write in its zip writer
            if shutil.disk_usage(tmp.parent).free < (1 << 20) or "write" in str(error).lower():
                raise DiskFullError(path) from None
            raise


def _canonical(value: Any) -> Any:
    """The payload rebuilt so that its pickle depends on its content only: pickle writes an object seen before as a
    reference to it, so the same keys as one shared string (a literal) or as equal strings (read back from a
    resumed run's last.pt) give other bytes. Every string interned and every container new makes equal payloads
    equal files (tensors kept: their storages are shared or not by what they are)."""
    if type(value) is str:  # (a subclass, numpy's str_, cannot be interned: kept as it is)
        return sys.intern(value)
    if type(value) in (dict, collections.OrderedDict):
        return type(value)((_canonical(key), _canonical(item)) for key, item in value.items())
    if type(value) in (list, tuple):
        return type(value)(_canonical(item) for item in value)
    return value


def make_checkpoint(
    model: FlowModel, points_frame: PointsFrame = "ego", source: dict[str, Any] | None = None, **extra: Any
) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "model_config": model.config.model_dump(mode="json"),
        "points_frame": points_frame,
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
        "source": source or {},
        "code_version": code_version(),
        **extra,
    }


def _safe_load(path: Path, authors: bool = False) -> Any:
    """``torch.load`` with ``weights_only=True`` (tensors and plain data only; for the authors' files also
    omegaconf's containers, read as plain data), its errors as one line. A file that holds other objects is
    refused as such, without torch's own advice to load it unsafely: a checkpoint from elsewhere that needs code
    to be run is exactly what must not be loaded."""
    try:
        return load_lightning_checkpoint(path) if authors else torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        named = re.search(r"GLOBAL (\S+)|unrecognized function (\S+)|but got (<[^>]+>)", str(error))
        first = f" (first: {next(g for g in named.groups() if g)})" if named else ""
        raise InputError(path, "not a checkpoint this project reads: it holds objects beyond tensors and plain data"
                               f"{first}, which are never unpickled here (they could run code)") from None
    except CheckpointStructureError as error:
        raise InputError(path, f"not a checkpoint this project reads: {error}") from None
    except Exception as error:  # torch raises many types for bad files; all mean "not a checkpoint we read"
        raise InputError(path, f"not a readable checkpoint ({type(error).__name__}: {str(error)[:200]})") from None


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Read one of our checkpoints (``weights_only=True``), with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    payload = _safe_load(path)
    require_our_format(path, payload)
    return payload


def load_model(path: Path) -> tuple[FlowModel, dict[str, Any]]:
    """The model of a checkpoint, in eval mode, and the checkpoint's payload."""
    payload = read_checkpoint(path)
    if not isinstance(payload.get("model_config"), dict) or not isinstance(payload.get("state_dict"), dict):
        raise InputError(path, "checkpoint lacks model_config or state_dict (import the authors' .ckpt with import-checkpoint)")
    try:
        config = parse_model_config(payload["model_config"])
    except ValidationError as error:
        raise InputError(path, format_validation_error(error, "model_config")) from None
    model = build_model(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:  # missing, unexpected or mis-shaped tensors
        first = str(error).strip().splitlines()[0:2]
        raise InputError(path, f"its weights do not fit its model_config ({' '.join(line.strip() for line in first)[:300]})") from None
    return model.eval(), payload


# -- the authors' checkpoints --------------------------------------------------------------------------

_ENCODER_REPEATS = (3, 5, 5)


def authors_key_map(decoder: Literal["gru", "linear"]) -> dict[str, str]:
    """Their state-dict key (without the ``model.`` prefix) → ours."""
    mapping = {}
    mapping["embedder.feature_net.pfn_layers.0.0.weight"] = "pillar_net.linear.weight"
    for name in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
        mapping[f"embedder.feature_net.pfn_layers.0.1.{name}"] = f"pillar_net.norm.{name}"
    for stage, repeats in enumerate(_ENCODER_REPEATS):
        for block in range(repeats + 1):
            theirs, ours = f"backbone.encoder_step_{stage + 1}.{block}", f"backbone.encoder.{stage}.{block}"
            for name in ("weight", "bias"):
                mapping[f"{theirs}.conv.{name}"] = f"{ours}.conv.{name}"
            for name in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                mapping[f"{theirs}.batchnorm.{name}"] = f"{ours}.norm.{name}"
    for step in range(3):
        theirs, ours = f"backbone.decoder_step{step + 1}", f"backbone.decoder.{step}"
        for name in ("weight", "bias"):
            mapping[f"{theirs}.u1_u2.0.{name}"] = f"{ours}.project_coarse.{name}"
            mapping[f"{theirs}.u3.{name}"] = f"{ours}.project_skip.{name}"
            mapping[f"{theirs}.u4_u5.0.{name}"] = f"{ours}.fuse.0.{name}"
            mapping[f"{theirs}.u4_u5.1.{name}"] = f"{ours}.fuse.1.{name}"
    for name in ("weight", "bias"):
        mapping[f"backbone.decoder_step4.{name}"] = f"backbone.head.{name}"
        mapping[f"head.offset_encoder.{name}"] = f"decoder.offset_encoder.{name}"
        mapping[f"head.decoder.0.{name}"] = f"decoder.mlp.0.{name}"
        mapping[f"head.decoder.2.{name}"] = f"decoder.mlp.2.{name}"
        if decoder == "gru":
            mapping[f"head.gru.convz.{name}"] = f"decoder.gru.update.{name}"
            mapping[f"head.gru.convr.{name}"] = f"decoder.gru.reset.{name}"
            mapping[f"head.gru.convq.{name}"] = f"decoder.gru.candidate.{name}"
    return mapping


def _numbers(path: Path, key: str, value: Any, length: int | None = None) -> list[float]:
    """A stored setting that must be a list of numbers, else one line naming it (a crafted file's text or nesting
    would otherwise surface as torch's or Python's ValueError/TypeError)."""
    if (not isinstance(value, (list, tuple)) or (length is not None and len(value) != length)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        count = f"{length} numbers" if length else "a list of numbers"
        raise InputError(path, f"hyper_parameters.cfg: {key} is {brief(value)}, not {count}")
    return [float(v) for v in value]


def _integer(path: Path, key: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise InputError(path, f"hyper_parameters.cfg: {key} is {brief(value)}, not a whole number")
    return value


def _section(value: Any, key: str) -> dict[str, Any]:
    section = value.get(key) if isinstance(value, dict) else None
    return section if isinstance(section, dict) else {}


def _cfg(hyper_parameters: Any, path: Path) -> dict[str, Any]:
    """Their ``hyper_parameters['cfg']``, absent as {} (defaults then apply); present as anything but a mapping, refused:
    its settings would be replaced by defaults without a word."""
    cfg = hyper_parameters.get("cfg") if isinstance(hyper_parameters, dict) else None
    if cfg is not None and not isinstance(cfg, dict):
        raise InputError(path, f"hyper_parameters.cfg is {brief(cfg)}, not a mapping of settings")
    return cfg or {}


def _weight(path: Path, key: str, value: Any, target: torch.Tensor) -> torch.Tensor:
    """Their tensor as ours: a float weight from a float tensor only (an integer one would be cast without a word)."""
    if target.is_floating_point() and not value.is_floating_point():
        raise InputError(path, f"model.{key} holds {str(value.dtype).removeprefix('torch.')} values, not floating-point weights")
    return value.to(target.dtype)


def _their_config(hyper_parameters: Any, path: Path) -> dict[str, Any]:
    """Model settings from ``hyper_parameters.cfg`` where present (voxel size, range, iterations)."""
    settings: dict[str, Any] = {}
    cfg = _cfg(hyper_parameters, path)
    target = _section(_section(cfg, "model"), "target")
    voxel_key = "model.target.voxel_size" if "voxel_size" in target else "voxel_size"
    range_key = "model.target.point_cloud_range" if "point_cloud_range" in target else "point_cloud_range"
    voxel = target.get("voxel_size", cfg.get("voxel_size"))
    grid_range = target.get("point_cloud_range", cfg.get("point_cloud_range"))
    if voxel is not None:
        voxel = _numbers(path, voxel_key, voxel, 3)
        if voxel[0] != voxel[1]:
            raise InputError(path, f"non-square pillars {voxel[:2]} are not supported")
        settings["voxel_size_m"] = voxel[0]
    if grid_range is not None:
        settings["point_cloud_range_m"] = tuple(_numbers(path, range_key, grid_range, 6))
    if "num_iters" in target:
        settings["gru_iterations"] = _integer(path, "model.target.num_iters", target["num_iters"])
    return settings


def _their_model_tensors(path: Path, raw: Any) -> dict[str, torch.Tensor]:
    """Their ``state_dict``'s ``model.`` entries without the prefix, each a tensor, else one line."""
    if not isinstance(raw, dict) or not isinstance(raw.get("state_dict"), dict):
        raise InputError(path, "not a PyTorch Lightning checkpoint: no 'state_dict'")
    theirs = {key.removeprefix("model."): value for key, value in raw["state_dict"].items()
              if isinstance(key, str) and key.startswith("model.")}
    if not theirs:
        raise InputError(path, "no 'model.'-prefixed keys in its state_dict")
    not_tensors = [key for key, value in theirs.items() if not torch.is_tensor(value)]
    if not_tensors:
        raise InputError(path, f"state_dict entry model.{not_tensors[0]} is {brief(theirs[not_tensors[0]], 40)}, not a tensor "
                               f"({len(not_tensors)} such)")
    return theirs


def import_authors_checkpoint(path: Path, points_frame: PointsFrame) -> dict[str, Any]:
    """Convert an OpenSceneFlow DeFlow/FastFlow3D Lightning checkpoint into our checkpoint payload: the decoder read
    off the keys, voxel size, range and GRU iterations from its config (else the paper's); any missing, unexpected or
    mis-shaped key is refused."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    raw = _safe_load(path, authors=True)
    theirs = _their_model_tensors(path, raw)
    if any(key.startswith("pc2voxel.") for key in theirs):
        return _import_deltaflow(path, raw, theirs, points_frame)
    decoder: Literal["gru", "linear"] = "gru" if any(key.startswith("head.gru.") for key in theirs) else "linear"
    try:
        config = ModelConfig(decoder=decoder, **_their_config(raw.get("hyper_parameters"), path))
    except ValidationError as error:
        raise InputError(path, format_validation_error(error, "hyper_parameters.cfg")) from None
    model = SceneFlowModel(config)
    ours = model.state_dict()
    mapping = authors_key_map(decoder)
    missing = sorted(set(mapping) - set(theirs))
    unexpected = sorted(set(theirs) - set(mapping))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s), first model.{missing[0]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s), first model.{unexpected[0]}")
        raise InputError(path, f"not a DeFlow/FastFlow3D checkpoint of the known layout: {'; '.join(parts)}")
    converted = {}
    for their_key, our_key in mapping.items():
        value = theirs[their_key]
        target = ours[our_key]
        if value.dim() == 3 and target.dim() == 2 and value.shape[-1] == 1:
            value = value[..., 0]  # their 1×1 Conv1d gates are our Linear layers
        if tuple(value.shape) != tuple(target.shape):
            raise InputError(
                path, f"model.{their_key} has shape {tuple(value.shape)}, expected {tuple(target.shape)} for {config.decoder} at this grid"
            )
        converted[our_key] = _weight(path, their_key, value, target)
    model.load_state_dict(converted)
    return make_checkpoint(
        model, points_frame=points_frame, source={"kind": "authors-lightning", "path": str(path.resolve())}
    )


def _deltaflow_config(hyper_parameters: Any, theirs: dict[str, Any], path: Path) -> DeltaFlowConfig:
    """DeltaFlow's settings from ``hyper_parameters['cfg']['model']['target']`` (their key sheet §6); the head
    from the keys (a GRU or the point head). Settings not stored are the leaderboard model's."""
    target = _section(_section(_cfg(hyper_parameters, path), "model"), "target")
    settings: dict[str, Any] = {"name": "deltaflow", "decoder": "gru" if any(k.startswith("flowdecoder.gru.") for k in theirs) else "point"}
    if "voxel_size" in target:
        voxel = _numbers(path, "model.target.voxel_size", target["voxel_size"], 3)
        if len(set(voxel)) != 1:
            raise InputError(path, f"voxel size {voxel}: DeltaFlow here takes cubic voxels")
        settings["voxel_size_m"] = voxel[0]
    if "point_cloud_range" in target:
        settings["point_cloud_range_m"] = tuple(_numbers(path, "model.target.point_cloud_range", target["point_cloud_range"], 6))
    for theirs_key, ours in (("num_frames", "num_frames"), ("decay_factor", "decay_factor")):
        if theirs_key in target:
            settings[ours] = target[theirs_key]
    planes, layers = target.get("planes"), target.get("num_layer")
    planes = None if planes is None else tuple(int(v) for v in _numbers(path, "model.target.planes", planes))
    layers = None if layers is None else tuple(int(v) for v in _numbers(path, "model.target.num_layer", layers))
    if planes is not None and planes != MINKUNET_PLANES:
        raise InputError(path, f"backbone planes {list(planes)}: this project builds {list(MINKUNET_PLANES)}")
    if layers is not None:
        known = {tuple(v): name for name, v in MINKUNET_LAYERS.items()}
        if layers not in known:
            raise InputError(path, f"backbone num_layer {list(layers)}: known are {sorted(map(list, known))}")
        settings["backbone"] = known[layers]
    try:
        return DeltaFlowConfig.model_validate(settings)
    except ValidationError as error:
        raise InputError(path, format_validation_error(error, "hyper_parameters.cfg.model.target")) from None


def _import_deltaflow(path: Path, raw: dict[str, Any], theirs: dict[str, Any], points_frame: PointsFrame) -> dict[str, Any]:
    """Their DeltaFlow: our modules carry their names, so the keys map to themselves; any missing, unexpected or
    mis-shaped key is refused, naming it."""
    config = _deltaflow_config(raw.get("hyper_parameters"), theirs, path)
    model = build_model(config)
    ours = model.state_dict()
    missing, unexpected = sorted(set(ours) - set(theirs)), sorted(set(theirs) - set(ours))
    if missing or unexpected:
        parts = ([f"{len(missing)} missing key(s), first model.{missing[0]}"] if missing else []) + (
            [f"{len(unexpected)} unexpected key(s), first model.{unexpected[0]}"] if unexpected else [])
        raise InputError(path, f"not a DeltaFlow checkpoint of the known layout: {'; '.join(parts)}")
    for key, target in ours.items():
        if tuple(theirs[key].shape) != tuple(target.shape):
            raise InputError(path, f"model.{key} has shape {tuple(theirs[key].shape)}, expected {tuple(target.shape)}")
    model.load_state_dict({key: _weight(path, key, theirs[key], target) for key, target in ours.items()})
    return make_checkpoint(model, points_frame=points_frame, source={"kind": "authors-lightning", "path": str(path.resolve())})
