"""Shared fixtures: the real AV2 excerpt, and AV2-format datasets built from it in a temporary folder."""

from __future__ import annotations

import importlib.abc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from tiled import tile_log  # bench/tiled.py (pytest puts bench/ on the path)

from deflow_pipeline.kernel import RunOptions as _RunOptions
from deflow_pipeline.specs import PreprocessConfig as _PreprocessConfig
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"  # the local SLURM tools (and reference notes) beside a developer's clone; never needed
FIXTURES = REPO / "tests" / "fixtures"
DATA_ROOT = REPO / "data"  # the AV2 excerpt ships inside the repository (its NOTICE.md: CC BY-NC-SA 4.0)
SAMPLE_ROOT = DATA_ROOT / "av2-sample"
VAL_LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
VAL_LOG = SAMPLE_ROOT / "sensor" / "val" / VAL_LOG_ID
REPO_MANIFEST = REPO / "data_manifest.yaml"

if not VAL_LOG.is_dir():  # pragma: no cover - a broken checkout, not a test outcome
    raise RuntimeError(f"the AV2 excerpt is expected at {SAMPLE_ROOT} (it is part of the repository)")


#: The top-level modules of pyproject's optional extras (viewer, tracking, seflow, crosscheck). With
#: DEFLOW_TEST_WITHOUT_EXTRAS=1 they cannot be imported or found, as in an install without them: every test that needs
#: one must skip with its reason (CI runs the quick tier so in a clone with nothing beside it).
OPTIONAL_MODULES = frozenset({"rerun", "tensorboard", "wandb", "dufomap", "dufomap_bind", "hdbscan", "bucketed_scene_flow_eval"})


class _WithoutExtras(importlib.abc.MetaPathFinder):
    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name.partition(".")[0] in OPTIONAL_MODULES:
            raise ModuleNotFoundError(f"No module named {name!r} (hidden: DEFLOW_TEST_WITHOUT_EXTRAS)", name=name)
        return None


if os.environ.get("DEFLOW_TEST_WITHOUT_EXTRAS") == "1":
    sys.meta_path.insert(0, _WithoutExtras())


def pytest_configure(config: pytest.Config) -> None:
    """The session's temporary files go to a folder of its own, and whatever is left there at the end that pytest
    did not make is debris: the session fails naming it (a test cleans up what it makes; a stage writes nothing
    outside its artifact). xdist's workers inherit the folder from the controller, which does the check."""
    if hasattr(config, "workerinput") or os.environ.get("DEFLOW_TEST_TMPDIR"):
        return
    folder = Path(tempfile.mkdtemp(prefix="deflow-tests-"))
    (folder / CACHES).mkdir()
    os.environ.update({"TMPDIR": str(folder), "DEFLOW_TEST_TMPDIR": str(folder),
                       # torch's compiler cache is torch's, not a test's: kept apart, removed with the folder
                       "TORCHINDUCTOR_CACHE_DIR": str(folder / CACHES / "torchinductor")})
    tempfile.tempdir = None  # gettempdir() reads TMPDIR again
    config.stash[_TMP_FOLDER] = folder


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    folder = session.config.stash.get(_TMP_FOLDER, None)
    if folder is None:
        return
    debris = sorted(path.name for path in folder.iterdir() if not path.name.startswith("pytest-of-") and path.name != CACHES)
    if debris:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        print(f"\nthe tests left {len(debris)} file(s) or folder(s) in the temporary folder {folder}: {', '.join(debris[:20])}", file=sys.stderr)
    elif exitstatus == 0:
        shutil.rmtree(folder, ignore_errors=True)


CACHES = "caches"
_TMP_FOLDER = pytest.StashKey[Path]()


# The files that take longest (CI's --durations), first: with `--dist loadfile --no-loadscope-reorder` a worker takes
# the next file in this order, so the longest start at once instead of ending the run alone on one worker.
LONGEST_FIRST = ("test_slurm.py", "test_train.py", "test_bench.py", "test_recipe.py", "test_pseudolabel.py", "test_validation.py",
                 "test_changed_inputs.py", "test_disks_and_processes.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its own order
    for item in items:  # a bound on training is held to the CPU matrix only if it is marked and goes through `outcome`
        marked, recorded = item.get_closest_marker("training_outcome") is not None, "outcome" in getattr(item, "fixturenames", ())
        if marked != recorded:
            raise pytest.UsageError(f"{item.nodeid}: a test that asserts a training outcome is marked training_outcome and "
                                    "asserts it through the `outcome` fixture, both or neither")


@dataclass
class Outcomes:
    """What a ``training_outcome`` test measured, each against its bound. Under bench/cpu_matrix.py each value is also
    written to ``$DEFLOW_OUTCOMES`` (one JSON line, with the CPU setting), so the matrix's spread is measured, not
    remembered."""

    test: str
    measured: list[str] = field(default_factory=list)

    def below(self, outcome: str, value: float, bound: float) -> None:
        self.measured.append(outcome)
        sink = os.environ.get("DEFLOW_OUTCOMES")
        if sink:
            line = {"test": self.test, "outcome": outcome, "value": value, "bound": bound, "relation": "<",
                    "setting": os.environ.get("DEFLOW_CPU_SETTING", "unnamed")}
            with open(sink, "a") as handle:  # one short line per write: appends from parallel runs stay whole
                handle.write(json.dumps(line) + "\n")
        assert value < bound, f"{outcome}: {value:.4f}, not below its bound {bound:.4f} (the CPU matrix's spread: docs/cpu-matrix.md)"


@pytest.fixture
def outcome(request: pytest.FixtureRequest) -> Iterator[Outcomes]:
    """The one way a test asserts a training outcome (see :class:`Outcomes`)."""
    recorder = Outcomes(request.node.name)
    yield recorder
    if not recorder.measured:
        pytest.fail(f"{request.node.nodeid} is marked training_outcome but asserted no outcome")


@pytest.fixture
def own_tmpdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """This test's temporary folder for what it starts (subprocesses too): a dry run's scripts are left for the
    reader by design, so a test of one keeps them inside its own folder, which pytest removes."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setenv("TMPDIR", str(folder))
    monkeypatch.setattr(tempfile, "tempdir", None)
    return folder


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


def authors_layout(name: str) -> dict[str, tuple[int, ...]]:
    """The key → shape listing ``name`` of the authors' released state dicts (``tests/fixtures/README.md``):
    ``deflow_gru``, ``deflow_linear``, ``deltaflow_point`` (the whole dict) or ``deltaflow_gru_head`` (its head)."""
    listing = json.loads((FIXTURES / "authors_state_dicts.json").read_text())[name]
    return {key: tuple(shape) for key, shape in listing.items()}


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


# -- what the robustness tests share (test_verification, test_nonfinite, test_changed_inputs, ...) ---------------

CONFIG = _PreprocessConfig(dataset="synthetic", split="val")
CPU = _RunOptions(device="cpu")
MINI = {"seed": 5, "logs": {"train": 2, "val": 1}, "sweeps_per_log": 4, "num_structures": 4,
        "lidar": {"azimuth_steps": 180, "num_beams": 16}}  # fmt: skip
TINY_TRAIN = {"train_data": "mini/train", "val_data": "mini/val", "epochs": 1, "effective_batch_size": 2,
              "batch_size_per_device": 1, "checkpoint_every_steps": 1, "log_every_steps": 1,
              "model": {"voxel_size_m": 3.2, "point_cloud_range_m": [-25.6, -25.6, -3.0, 25.6, 25.6, 3.0],
                        "gru_iterations": 1}}  # fmt: skip


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deflow_pipeline", *map(str, args)], capture_output=True, text=True, cwd=REPO)


def keep_time(path: Path, change: object) -> None:
    """Apply ``change`` to a file and give it back its modification time: damage the cheap check cannot see."""
    stat = path.stat()
    change(path)  # type: ignore[operator]
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))


def rewrite_flow_in_place(path: Path) -> None:
    with h5py.File(path, "r+") as handle:  # same size: HDF5 rewrites the chunk where it is
        group = handle[sorted(handle.keys(), key=int)[0]]
        group["flow"][...] = group["flow"][()] + 1.0


@pytest.fixture
def pairs(make_dataset: DatasetFactory, tmp_path: Path) -> tuple[Workspace, Path]:
    """Two AV2-format logs preprocessed: the workspace and the artifact."""
    from deflow_pipeline.stages.preprocess import preprocess

    workspace = Workspace.at(Store(tmp_path / "store"), make_dataset({"log-a": 3, "log-b": 3}))
    run = preprocess(CONFIG, workspace)
    assert run.status == "complete"
    return workspace, run.artifact_path


@pytest.fixture(scope="session")
def mini(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic dataset, generated and preprocessed, and a pipeline file that trains a tiny model on it."""
    import yaml

    from deflow_pipeline.stages.preprocess import preprocess
    from deflow_pipeline.stages.synth import synth

    folder = tmp_path_factory.mktemp("mini")
    (folder / "data_manifest.yaml").write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": MINI}}}))
    workspace = Workspace.at(Store(folder / "store"), folder / "data_manifest.yaml")
    assert synth("mini", workspace).status == "complete"
    for split in ("train", "val"):
        assert preprocess(_PreprocessConfig(dataset="mini", split=split), workspace).status == "complete"
    (folder / "pipeline.yaml").write_text(yaml.safe_dump({"train": TINY_TRAIN}))
    return folder


def mini_workspace(mini: Path, name: str, allow_incomplete: bool = False) -> Workspace:
    """A store of its own that shares the mini data (by symlinks) but nothing trained."""
    store = mini / name
    if not store.exists():
        (store / "preprocess").mkdir(parents=True)
        for path in (mini / "store" / "preprocess").iterdir():
            (store / "preprocess" / path.name).symlink_to(path)
        (store / "synth").symlink_to(mini / "store" / "synth")
    return Workspace.at(Store(store), mini / "data_manifest.yaml", allow_incomplete)
