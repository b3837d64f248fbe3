"""What one of this project's checkpoint files says about itself, read without torch and without running code.

Artifact ids hash what a checkpoint is (SHA-256, model settings, points frame), so naming an artifact must not need
torch. This reader unpickles the ``data.pkl`` of ``torch.save``'s zip with each tensor a placeholder: plain
containers and numbers pass, torch's rebuilders become placeholders (never imported), anything else is refused
where ``torch.load(..., weights_only=True)`` would refuse it.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import InputError

CHECKPOINT_FORMAT = "deflow-pipeline-checkpoint"
CHECKPOINT_FORMAT_VERSION = 1
#: The upper lidar's origin in the ego frame of AV2's vehicles (metres), for checkpoints trained in its frame.
UP_LIDAR_IN_EGO_M = (1.35018, 0.0, 1.64042)
#: The plain types a payload may hold besides tensors (what torch's weights_only loader admits of them).
_PLAIN = {("collections", "OrderedDict"): collections.OrderedDict, ("builtins", "set"): set, ("builtins", "frozenset"): frozenset}


@dataclass(frozen=True)
class CheckpointHeader:
    """The payload of a checkpoint without its tensors."""

    path: Path
    model_config: dict[str, Any]
    points_frame: str  # "ego" | "up_lidar": the frame the weights expect their input points in
    source: dict[str, Any]  # which train artifact (or file) made it
    training_step: int | None = None  # a last.pt's optimizer steps done (None: no training state, e.g. best.pt)


class _Tensor:
    """Stands for a tensor (or a storage, or torch's own small records): only that there was one."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


class _HeaderUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _PLAIN:
            return _PLAIN[(module, name)]
        if module == "torch" or module.startswith("torch."):  # tensor rebuilders, dtypes, storage types
            return _Tensor
        raise pickle.UnpicklingError(f"{module}.{name}")

    def persistent_load(self, pid: Any) -> Any:
        return _Tensor()


def require_our_format(path: Path, payload: Any) -> None:
    """A payload of this project's checkpoint format and version (torch's loader and this reader alike), else an
    :class:`InputError` naming the file."""
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "not a deflow-pipeline checkpoint (import the authors' .ckpt with import-checkpoint)")
    if payload.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise InputError(path, f"checkpoint format version {payload.get('format_version')}, this code reads {CHECKPOINT_FORMAT_VERSION}")


def checkpoint_step(path: Path) -> int:
    """The optimizer step a checkpoint's weights were saved at: last.pt's training step, best.pt's source step
    (0 for an import or a file without either)."""
    header = read_checkpoint_header(path)
    step = header.training_step if header.training_step is not None else header.source.get("step")
    return int(step) if isinstance(step, int) else 0


def read_checkpoint_header(path: Path) -> CheckpointHeader:
    """The header of one of our checkpoints; an :class:`InputError` naming the file for anything else."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        with zipfile.ZipFile(path) as archive:
            names = [name for name in archive.namelist() if name.endswith("/data.pkl") and name.count("/") == 1]
            if len(names) != 1:
                raise InputError(path, "not a checkpoint torch.save wrote (no single <name>/data.pkl inside)")
            payload = _HeaderUnpickler(io.BytesIO(archive.read(names[0]))).load()
    except zipfile.BadZipFile:
        raise InputError(path, "not a readable checkpoint (not the zip file torch.save writes)") from None
    except pickle.UnpicklingError:
        raise InputError(path, "not a checkpoint this project reads: it holds objects beyond tensors and plain data, "
                               "which are never unpickled here (they could run code)") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, OSError) as error:
        raise InputError(path, f"not a readable checkpoint ({type(error).__name__}: {str(error)[:200]})") from None
    require_our_format(path, payload)
    if not isinstance(payload.get("model_config"), dict):
        raise InputError(path, "checkpoint lacks model_config (import the authors' .ckpt with import-checkpoint)")
    source = payload.get("source")
    training = payload.get("training")
    step = training.get("step") if isinstance(training, dict) else None
    return CheckpointHeader(path, dict(payload["model_config"]), str(payload.get("points_frame", "ego")),
                            dict(source) if isinstance(source, dict) else {}, step if isinstance(step, int) else None)


__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "UP_LIDAR_IN_EGO_M", "CheckpointHeader", "checkpoint_step", "read_checkpoint_header",
           "require_our_format"]
