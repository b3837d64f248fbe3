"""Where a process runs: its device, and its place in a multi-process (DDP) job.

A job of several processes is started by ``torchrun`` (which sets RANK, WORLD_SIZE, LOCAL_RANK) or by SLURM
(``srun -n N``: its task ids become the ranks). Processes on CPU talk over gloo, on GPUs over NCCL.
"""

from __future__ import annotations

import datetime as dt
import os
from typing import Any

import torch
import torch.distributed as dist

from deflow_pipeline.errors import ConfigError


def check_device(choice: str) -> str:
    """``choice`` (auto, cpu or cuda) as the device it picks here, "cpu" or "cuda"; a ConfigError for one this
    machine lacks. Stages ask it before they open an artifact, so a wrong --device leaves nothing behind."""
    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda: no CUDA device is available (use --device cpu)")
    if choice not in ("cpu", "cuda"):
        raise ConfigError(f"device {choice!r}: use auto, cpu or cuda")
    return choice


def select_device(choice: str, local_rank: int = 0) -> torch.device:
    """auto (CUDA if present), cpu or cuda; under torchrun, the process's own GPU."""
    if check_device(choice) == "cuda":
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def slurm_ranks_to_env(environ: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Map a SLURM step's tasks (``srun -n N``) to DDP ranks when no launcher set them: RANK, WORLD_SIZE, LOCAL_RANK from
    SLURM_PROCID, SLURM_NTASKS, SLURM_LOCALID (MASTER_ADDR and MASTER_PORT come from the job script). Whether it mapped."""
    if "RANK" in environ or "SLURM_STEP_ID" not in environ or int(environ.get("SLURM_NTASKS", "1")) < 2:
        return False
    environ["RANK"] = environ["SLURM_PROCID"]
    environ["WORLD_SIZE"] = environ["SLURM_NTASKS"]
    environ["LOCAL_RANK"] = environ.get("SLURM_LOCALID", "0")
    environ.setdefault("MASTER_ADDR", "127.0.0.1")
    environ.setdefault("MASTER_PORT", str(29500 + int(environ.get("SLURM_JOB_ID", "0")) % 1000))
    return True


def process_rank() -> int:
    """This process's rank in its job (0 when it is alone), from the launcher's environment."""
    slurm_ranks_to_env()
    return int(os.environ.get("RANK", "0"))


class Distributed:
    """This process's place in a torchrun job, a SLURM step of several tasks, or a job of one."""

    def __init__(self) -> None:
        slurm_ranks_to_env()
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.started = False
        self.device = torch.device("cpu")  # where collective tensors live: NCCL takes CUDA tensors only

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def start(self, device: torch.device, timeout_s: float | None = None) -> None:
        """Join the job's process group; ``timeout_s``: how long a collective may wait (None: PyTorch's default,
        10 minutes for NCCL). Every collective here is short: no process waits while another works for long."""
        self.device = device
        if self.world_size > 1 and not dist.is_initialized():
            timeout = dt.timedelta(seconds=timeout_s) if timeout_s is not None else None
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timeout)
            self.started = True

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` is set in any process (all processes must call this together)."""
        if self.world_size == 1:
            return flag
        value = torch.tensor([1 if flag else 0], dtype=torch.int64, device=self.device)
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def gather(self, value: Any) -> list[Any]:
        """Every process's ``value`` (picklable), in rank order, in every process."""
        if self.world_size == 1:
            return [value]
        values: list[Any] = [None] * self.world_size
        dist.all_gather_object(values, value)
        return values

    def stop(self) -> None:
        if self.started:
            dist.destroy_process_group()
            self.started = False


__all__ = ["Distributed", "process_rank", "select_device", "slurm_ranks_to_env"]
