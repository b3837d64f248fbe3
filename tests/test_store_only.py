"""After preprocess, the store is all a stage reads: with the raw logs moved away, infer (with ``submission.zip``),
eval, pseudolabel and export-osf give what they gave beside them, bit for bit; and the store is held to its size."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from conftest import DatasetFactory, h5_content

from deflow_pipeline.contracts.pairs import read_index
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.osf import export_osf
from deflow_pipeline.references import resolve_data
from deflow_pipeline.settings.extras import installed
from deflow_pipeline.specs import EvalConfig, InferConfig, PreprocessConfig, PseudolabelConfig
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.infer import infer
from deflow_pipeline.stages.preprocess import preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

CPU = RunOptions(device="cpu")


def _outputs(workspace: Workspace, out: Path) -> dict[str, object]:
    """Every file the stages after preprocess write from ``synthetic/val``, by name; then their artifacts are removed, so
    that a second call makes them again."""
    store = workspace.store.root
    found: dict[str, object] = {}
    run = infer(InferConfig(data="synthetic/val", checkpoint="ego-motion"), workspace, CPU)  # full flow and submission.zip
    assert run.status == "complete", run.failed
    found |= {f"infer/{path.name}": h5_content(path) for path in sorted((run.artifact_path / "data").glob("*.h5"))}
    found |= {f"infer/{name}": (run.artifact_path / name).read_bytes() for name in ("submission.zip", "masks.zip")}
    evaluated = evaluate(EvalConfig(data="synthetic/val", subset="all", bev_pairs=0), workspace, CPU)
    assert evaluated.status == "complete", evaluated.failed
    found["eval/metrics.json"] = (evaluated.artifact_path / "metrics.json").read_bytes()
    if installed("dufomap") and installed("hdbscan"):
        from deflow_pipeline.stages.pseudolabel import pseudolabel

        labelled = pseudolabel(PseudolabelConfig(data="synthetic/val"), workspace)
        assert labelled.status == "complete", labelled.failed
        found |= {f"pseudolabel/{path.name}": h5_content(path) for path in sorted((labelled.artifact_path / "data").glob("*.h5"))}
    for frame in ("up_lidar", "ego"):
        exported = export_osf(resolve_data("synthetic/val", workspace), out / frame, frame)  # type: ignore[arg-type]
        assert not exported.failed and exported.logs == ("log-a",)
        found |= {f"osf/{frame}/{path.name}": h5_content(path) if path.suffix == ".h5" else path.read_bytes()
                  for path in sorted(exported.split_dir.iterdir())}
    for stage in ("infer", "eval", "pseudolabel"):
        shutil.rmtree(store / stage, ignore_errors=True)
    return found


@pytest.mark.slow
def test_every_stage_after_preprocess_gives_the_same_files_with_the_raw_logs_moved_away(make_dataset: DatasetFactory,
                                                                                        tmp_path: Path) -> None:
    made = make_dataset({"log-a": 6})  # AV2 sensor logs in tmp_path/data: the excerpt's sweeps, six in a row
    manifest = tmp_path / "data_manifest.yaml"  # beside the data, not in it: only the data moves away
    entries = yaml.safe_load(made.read_text())
    entries["datasets"]["synthetic"]["root"] = str((made.parent / entries["datasets"]["synthetic"]["root"]).resolve())
    manifest.write_text(yaml.safe_dump(entries))
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    assert preprocess(PreprocessConfig(dataset="synthetic", split="val"), workspace).status == "complete"
    beside = _outputs(workspace, tmp_path / "osf-beside")
    (tmp_path / "data").rename(tmp_path / "moved-away")
    away = _outputs(Workspace.at(Store(tmp_path / "store"), manifest), tmp_path / "osf-away")
    assert sorted(away) == sorted(beside)
    assert len([name for name in beside if name.startswith("osf/")]) == 2 * 4  # a log file and three index files each
    for name in beside:
        assert away[name] == beside[name], name


def test_readers_read_what_they_use(make_dataset: DatasetFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """eval reads only the pairs it scores (the official subset: a fifth), a window of 5 opens 5 sweep groups (each
    once), and a file's link check runs once per open, not per group read."""
    from deflow_pipeline.contracts import logfile, pairs
    from deflow_pipeline.stages import eval as eval_stage

    manifest = make_dataset({"log-a": 11})  # 10 pairs: av2's every-5th rule scores 2
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    data = preprocess(PreprocessConfig(dataset="synthetic", split="val"), workspace).artifact_path
    read: list[str] = []
    original_read = eval_stage.read_pair
    monkeypatch.setattr(eval_stage, "read_pair", lambda path, name, *args, **kwargs: read.append(name) or original_read(path, name, *args, **kwargs))
    evaluated = evaluate(EvalConfig(data="synthetic/val", bev_pairs=0), workspace, CPU)
    assert evaluated.status == "complete" and evaluated.manifest.items["log-a"].details["evaluated_pairs"] == 2 == len(read)

    opened: list[str] = []
    checked: list[str] = []
    original_group, original_check = pairs.PAIRS_FILE.group, logfile.storage_outside
    monkeypatch.setattr(logfile, "storage_outside", lambda parent, name: checked.append(name) or original_check(parent, name))
    path = data / "data" / "log-a.h5"
    with pairs.open_pairs_file(path) as handle:
        assert len(checked) == 11  # every sweep's group, once, at the open
        monkeypatch.setattr(pairs.LogFileFormat, "group", lambda self, p, h, name: opened.append(name) or original_group(p, h, name))
        window = pairs.read_window(path, str(read_index(data)["group"].iloc[6]), 5, handle)
    assert len(opened) == 5 == len(set(opened)) == window.num_frames and len(checked) == 11
