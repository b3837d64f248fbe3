"""Shared fixtures: the real AV2 excerpt, and AV2-format datasets built from it in a temporary folder."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from deflow_pipeline.synth.tiled import tile_log

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"  # the reference documents and the local SLURM tools, beside the repository
DATA_ROOT = REPO / "data"  # the AV2 excerpt ships inside the repository (its NOTICE.md: CC BY-NC-SA 4.0)
SAMPLE_ROOT = DATA_ROOT / "av2-sample"
VAL_LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
VAL_LOG = SAMPLE_ROOT / "sensor" / "val" / VAL_LOG_ID
REPO_MANIFEST = REPO / "data_manifest.yaml"

if not VAL_LOG.is_dir():  # pragma: no cover - a broken checkout, not a test outcome
    raise RuntimeError(f"the AV2 excerpt is expected at {SAMPLE_ROOT} (it is part of the repository)")


# The files that take longest (CI's --durations), first: with `--dist loadfile --no-loadscope-reorder` a worker takes
# the next file in this order, so the longest start at once instead of ending the run alone on one worker.
LONGEST_FIRST = ("test_slurm.py", "test_train.py", "test_bench.py", "test_recipe.py", "test_pseudolabel.py", "test_validation.py",
                 "test_integrity.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its own order


def write_manifest(root: Path, name: str = "synthetic", splits: tuple[str, ...] = ("val",), extra: str = "") -> Path:
    path = root / "data_manifest.yaml"
    path.write_text(
        "schema_version: 1\n"
        "datasets:\n"
        f"  {name}:\n"
        "    kind: av2-sensor\n"
        "    root: .\n"
        f"    splits: [{', '.join(splits)}]\n" + extra
    )
    return path


DatasetFactory = Callable[..., Path]


@pytest.fixture(scope="session")
def excerpt_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store holding the real excerpt's val split, preprocessed once per test process: every test that only
    reads the excerpt's pairs shares it (tests that change a store make their own)."""
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.store import Store
    from deflow_pipeline.workspace import Workspace

    root = tmp_path_factory.mktemp("excerpt") / "store"
    run = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(root), REPO_MANIFEST))
    assert run.status == "complete", run.failed
    return root


@pytest.fixture(scope="session")
def excerpt_val(excerpt_store: Path) -> Path:
    """The preprocess artifact of the excerpt's val split (in :func:`excerpt_store`)."""
    (artifact,) = (excerpt_store / "preprocess").iterdir()
    return artifact


@pytest.fixture
def make_dataset(tmp_path: Path) -> DatasetFactory:
    """``make_dataset({"log-a": 12, "log-b": 6})`` → manifest path of dataset 'synthetic', split 'val'.

    Each log repeats the excerpt's two real sweeps at real annotated timestamps (see deflow_pipeline.excerpt).
    """

    def factory(logs: dict[str, int], split: str = "val", labelled: bool = True, extra: str = "") -> Path:
        root = tmp_path / "data"
        for k, (log_id, num_sweeps) in enumerate(sorted(logs.items())):
            tile_log(VAL_LOG, root / "sensor" / split, log_id, num_sweeps, labelled=labelled, first_sweep=7 * k)
        return write_manifest(root, splits=(split,), extra=extra)

    return factory


def h5_content(path: Path) -> dict[str, object]:
    """Every attribute and dataset of an HDF5 file, for exact comparisons."""
    content: dict[str, object] = {}
    with h5py.File(path, "r") as handle:
        content["/attrs"] = {k: _plain(v) for k, v in handle.attrs.items()}

        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset):
                content[name] = (obj.dtype.str, obj.shape, obj[()].tobytes())
            content[name + "/attrs"] = {k: _plain(v) for k, v in obj.attrs.items()}  # type: ignore[attr-defined]

        handle.visititems(visit)
    return content


def _plain(value: object) -> object:
    return value.tolist() if isinstance(value, np.ndarray) else value


def wait_until(condition: Callable[[], bool], what: str, process: subprocess.Popen[Any] | None = None, poll_s: float = 0.05) -> None:
    """Poll until ``condition()`` holds. No deadline: a test waits for an event, never for an amount of time (how
    fast this machine is today is no test outcome; CI's own time limit ends a hang). A ``process`` that ends before
    the event fails the wait, with its exit code."""
    while not condition():
        if process is not None and process.poll() is not None:
            if condition():
                return
            raise AssertionError(f"{what}: the process ended (exit {process.returncode}) first")
        time.sleep(poll_s)


def copy_store(folder: Path, name: str) -> Path:
    """``folder/name``: a fresh store holding ``folder/store``'s preprocessed data and synthetic logs (by symlinks),
    nothing trained."""
    store = folder / name
    (store / "preprocess").mkdir(parents=True)
    for path in (folder / "store" / "preprocess").iterdir():
        (store / "preprocess" / path.name).symlink_to(path)
    (store / "synth").symlink_to(folder / "store" / "synth")
    return store


def lightning_state(layout: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, Any]:
    """A Lightning ``state_dict`` of random weights with these keys and shapes under ``model.``, as the authors'
    checkpoints hold them (batch-norm counters, positive running variances)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    state: dict[str, Any] = {}
    for key, shape in layout.items():
        if key.endswith("num_batches_tracked"):
            state[f"model.{key}"] = torch.tensor(7)
        elif key.endswith("running_var"):
            state[f"model.{key}"] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[f"model.{key}"] = torch.randn(shape, generator=generator) * 0.05
    return state
