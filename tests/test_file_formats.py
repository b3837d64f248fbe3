"""File formats: strict JSON, canonical bytes, a hand-edited manifest not trusted, mask archives and submission zips checked before they are read.

Each test reproduces a case in which an earlier version gave a wrong result with exit 0, lost a model, or
died with a raw traceback (the helpers and fixtures they share are in conftest.py)."""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import (
    CONFIG,
    CPU,
    DatasetFactory,
)

from deflow_pipeline.errors import InputError
from deflow_pipeline.specs import EvalConfig, InferConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

# -- file formats: strict JSON, canonical bytes ---------------------------------------------------------


@pytest.mark.slow
def test_outputs_are_strict_json_and_canonical(pairs: tuple[Workspace, Path], tmp_path: Path, make_dataset: DatasetFactory) -> None:
    workspace, artifact = pairs
    run = evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)

    def no_constants(name: str) -> None:
        raise AssertionError(f"metrics.json holds {name}")

    json.loads((run.artifact_path / "metrics.json").read_text(), parse_constant=no_constants)
    (run.artifact_path / "report.md").unlink()
    (run.artifact_path / ".metrics.csv.tmp-deadbeef").write_text("left by a killed run")
    again = evaluate(EvalConfig(data=artifact.name, subset="all", bev_pairs=0), workspace, CPU)
    assert (again.artifact_path / "report.md").is_file() and not list(again.artifact_path.glob(".*.tmp-*"))

    # One artifact id, one content: named by DATASET/SPLIT or by id, in another store, at another time.
    elsewhere = Workspace.at(Store(tmp_path / "elsewhere"), workspace.data_manifest)
    preprocess(CONFIG, elsewhere)
    time.sleep(2.1)  # zip times have a 2-second resolution
    by_name = infer(InferConfig(data="synthetic/val", checkpoint="ego-motion"), elsewhere, CPU)
    by_id = infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    assert by_name.artifact_id == by_id.artifact_id
    for name in ("submission.zip", "masks.zip"):
        assert (by_name.artifact_path / name).read_bytes() == (by_id.artifact_path / name).read_bytes(), name
    with h5py.File(by_name.artifact_path / "data" / "log-a.h5") as a, h5py.File(by_id.artifact_path / "data" / "log-a.h5") as b:
        assert a.attrs["config"] == b.attrs["config"]
    with zipfile.ZipFile(by_id.artifact_path / "submission.zip") as archive:
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}


def test_an_empty_official_mask_archive_is_refused(pairs: tuple[Workspace, Path], tmp_path: Path) -> None:
    workspace, artifact = pairs
    with zipfile.ZipFile(tmp_path / "empty.zip", "w"):
        pass
    with pytest.raises(InputError, match="empty.zip: holds no masks"):
        infer(InferConfig(data=artifact.name, checkpoint="ego-motion", mask_file=str(tmp_path / "empty.zip")), workspace, CPU)


def test_a_hand_edited_manifest_is_not_trusted_by_a_consumer(pairs: tuple[Workspace, Path]) -> None:
    workspace, artifact = pairs
    manifest_path = artifact / "manifest.json"
    original = manifest_path.read_text()
    edited = json.loads(original)
    item = next(iter(edited["items"]))
    edited["items"][item]["details"]["num_pairs"] += 6  # valid JSON, a valid manifest: a lie about the content
    try:
        manifest_path.write_text(json.dumps(edited, indent=2, sort_keys=True))
        with pytest.raises(InputError, match=r"manifest.json: does not match the artifact's item records"):
            infer(InferConfig(data=artifact.name, checkpoint="ego-motion"), workspace, CPU)
    finally:
        manifest_path.write_text(original)


def test_a_submission_zip_bomb_is_refused_before_it_is_inflated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Round three: a 1.5 MB archive took 3.8 GB of memory in `eval --submission` (a good one 0.68 GB), a 6 MB one
    ended in MemoryError. A member may declare no more than a frame of its points can take; members are counted."""
    import tracemalloc

    import pandas as pd

    from deflow_pipeline import submission
    from deflow_pipeline.submission import SubmissionArchive

    rows = 1000
    frame = pd.DataFrame({**{c: np.zeros(rows, np.float16) for c in ("flow_tx_m", "flow_ty_m", "flow_tz_m")}, "is_dynamic": np.zeros(rows, bool)})
    good = io.BytesIO()
    frame.to_feather(good)
    assert len(good.getvalue()) <= submission.frame_file_bound_bytes(rows)  # what av2's format takes fits the bound
    path = tmp_path / "bomb.zip"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("log-a/1.feather", good.getvalue())
        archive.writestr("log-a/2.feather", good.getvalue() + b"\0" * (64 << 20))  # 64 MiB of zeros: 64 KiB zipped
    assert path.stat().st_size < 200 << 10
    opened = SubmissionArchive(path)
    assert opened.read("log-a", 1, rows).flow_m.shape == (rows, 3)
    tracemalloc.start()
    with pytest.raises(InputError, match=r"bomb.zip: log-a/2.feather declares 67,1\d\d,\d\d\d bytes uncompressed; a frame of 1,000 evaluated points takes at most"):
        opened.read("log-a", 2, rows)
    assert tracemalloc.get_traced_memory()[1] < 8 << 20  # nothing inflated
    tracemalloc.stop()
    monkeypatch.setattr(submission, "MAX_SUBMISSION_MEMBERS", 1)
    with pytest.raises(InputError, match="bomb.zip: holds 2 members; a submission has one per evaluated frame"):
        SubmissionArchive(path)
