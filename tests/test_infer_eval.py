"""Infer and eval: equality with av2's own evaluator, masks and subset, submission files, full flow, report."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from av2.evaluation.scene_flow.eval import evaluate_zip, results_to_dict
from av2.evaluation.scene_flow.make_annotation_files import make_annotation_files
from av2.evaluation.scene_flow.make_mask_files import make_mask_files
from conftest import DATA_ROOT, REPO, VAL_LOG

import deflow_pipeline
from deflow_pipeline.av2_rigid import rigid_flow_float32
from deflow_pipeline.contracts.av2log import read_lidar_sweep
from deflow_pipeline.contracts.pairs import iter_pairs, read_pair
from deflow_pipeline.contracts.predictions import open_predictions_file, read_prediction
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.evaluation.view import rerun_entity
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.metrics.official import evaluation_points
from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.stages import artifact_spec, evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.infer import InferConfig, infer
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.status import status_report
from deflow_pipeline.store import Store, json_text
from deflow_pipeline.workspace import Workspace

GENERATOR = {"seed": 3, "logs": {"val": 3}, "sweeps_per_log": 5, "num_structures": 6, "num_moving_agents": 10,
             "lidar": {"azimuth_steps": 240, "num_beams": 32}}  # fmt: skip
SMALL_MODEL = ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0), gru_iterations=2)
CPU = RunOptions(device="cpu")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A store with 3 synthetic val logs preprocessed (12 pairs), an untrained small model's checkpoint, infer done."""
    folder = tmp_path_factory.mktemp("eval")
    manifest = folder / "data_manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"mini": {"kind": "synthetic", "generator": GENERATOR}}}))
    store = Store(folder / "store")
    synth_result = synth("mini", Workspace.at(store, manifest))
    data = preprocess(PreprocessConfig(dataset="mini", split="val"), Workspace.at(store, manifest))
    torch.manual_seed(0)
    checkpoint = folder / "model.pt"
    save_checkpoint(checkpoint, make_checkpoint(SceneFlowModel(SMALL_MODEL)))
    return {"folder": folder, "manifest": manifest, "store": store.root, "data": data.artifact_path,
            "synth": synth_result.artifact_path, "checkpoint": checkpoint}


def _infer(ws: dict[str, Path], checkpoint: str, **config: object) -> Path:
    result = infer(InferConfig(data="mini/val", checkpoint=checkpoint, **config), Workspace.at(Store(ws["store"]), ws["manifest"]), CPU)  # type: ignore[arg-type]
    assert result.status == "complete", result.failed
    return result.artifact_path


def test_our_masks_and_subset_equal_av2s_mask_files(workspace: dict[str, Path], tmp_path: Path) -> None:
    artifact = _infer(workspace, "ego-motion")
    official = tmp_path / "masks.zip"
    with torch.no_grad():  # av2's loader with kornia 0.9 needs it (a non-leaf requires_grad)
        make_mask_files(str(official), str(workspace["synth"].parent), workspace["synth"].name, "val")
    with zipfile.ZipFile(official) as theirs, zipfile.ZipFile(artifact / "masks.zip") as ours:
        assert sorted(theirs.namelist()) == sorted(ours.namelist())
        assert len(theirs.namelist()) == 3  # 12 pairs over 3 logs: av2 takes pairs 0, 5 and 10 of the whole split
        for name in theirs.namelist():
            expected = pd.read_feather(theirs.open(name))["mask"].to_numpy()
            np.testing.assert_array_equal(pd.read_feather(ours.open(name))["mask"].to_numpy(), expected, err_msg=name)
            assert 0 < expected.sum() < len(expected)


def av2_annotations(data_dir: Path, name: str, split: str, masks: Path, out: Path) -> Path:
    """av2's own annotation files (``make_annotation_files``: its loader, its float32 labels) for a split."""
    if split != "val":  # av2's make_annotation_files reads split "val" whatever it is given
        raise ValueError("av2's make_annotation_files makes val annotations only")
    with torch.no_grad():  # av2's loader with kornia 0.9 needs it (a non-leaf requires_grad)
        make_annotation_files(str(out), str(masks), str(data_dir), name, split)
    return out


def test_our_ground_truth_equals_av2s_own_annotation_files(workspace: dict[str, Path], tmp_path: Path) -> None:
    artifact = _infer(workspace, "ego-motion")
    annotations = av2_annotations(workspace["synth"].parent, workspace["synth"].name, "val", artifact / "masks.zip", tmp_path / "gt")
    files = sorted(annotations.glob("*/*.feather"))
    assert len(files) == 3
    for path in files:
        pair = read_pair(workspace["data"] / "data" / f"{path.parent.name}.h5", path.stem)
        assert pair.av2_truth is not None and pair.labels is not None
        points = evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2, pair.pc0_rows)
        use = points.evaluated
        theirs = pd.read_feather(path)
        # Bit for bit by construction (av2's and kornia's own functions on av2's arrays: deflow_pipeline.av2_rigid and
        # labels), so on any CPU; validity and category are float64 decisions, equal away from cuboid faces.
        np.testing.assert_array_equal(pair.av2_truth.flow_m[use], theirs[["flow_tx_m", "flow_ty_m", "flow_tz_m"]].to_numpy(), err_msg=path.name)
        np.testing.assert_array_equal(pair.av2_truth.is_dynamic[use], theirs["is_dynamic"].to_numpy())
        np.testing.assert_array_equal(pair.labels.is_valid[use], theirs["is_valid"].to_numpy())
        np.testing.assert_array_equal(pair.labels.category[use], theirs["category_indices"].to_numpy())
        np.testing.assert_array_equal(points.is_close[use], theirs["is_close"].to_numpy())
        assert theirs["is_dynamic"].any() and (~theirs["is_dynamic"]).any()


@pytest.mark.slow  # a whole infer and eval (or several)
def test_eval_equals_av2s_evaluator_on_the_submission_and_av2s_own_annotation_files(workspace: dict[str, Path], tmp_path: Path) -> None:
    store = Store(workspace["store"])
    result = evaluate(EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])]), Workspace.at(store, workspace["manifest"]), CPU)  # type: ignore[arg-type]
    assert result.status == "complete" and "summary" in result.details
    assert [run.reference for run in result.details["runs"]] == ["ego-motion", str(workspace["checkpoint"])]
    annotations = av2_annotations(workspace["synth"].parent, workspace["synth"].name, "val",
                                  result.details["runs"][1].infer_path / "masks.zip", tmp_path / "annotations")
    for run, entry in zip(result.details["runs"], result.details["summary"].runs):
        theirs = results_to_dict(evaluate_zip(annotations, run.infer_path / "submission.zip"))
        ours = entry.official
        assert sorted(ours) == sorted(theirs)
        for key, value in theirs.items():
            np.testing.assert_allclose(ours[key], value, rtol=1e-9, atol=1e-12, err_msg=f"{run.name}: {key}")
    model = result.details["summary"].runs[1].official
    assert model["EPE/Foreground/Dynamic"] > 0 and 0 <= model["Dynamic IoU"] <= 1

    report = (result.artifact_path / "report.md").read_text()
    assert "| **ego-motion** |" in report and f"| **{result.details['runs'][1].name}** |" in report
    for line in report.splitlines():
        if line.startswith("![") and "](" in line:
            figure = result.artifact_path / line.split("](")[1].rstrip(")")
            assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", figure
    assert len(list((result.artifact_path / "figures").glob("bev_*.png"))) == 2
    csv = pd.read_csv(result.artifact_path / "metrics.csv")
    assert list(csv["run"]) == [run.name for run in result.details["runs"]]
    np.testing.assert_allclose(csv["EPE 3-Way Average"], [e.official["EPE 3-Way Average"] for e in result.details["summary"].runs])
    manifest = json.loads((result.artifact_path / "manifest.json").read_text())
    assert {"metrics.json", "metrics.csv", "report.md"} <= {entry["path"] for entry in manifest["files"]}


@pytest.mark.slow  # a whole infer and eval (or several)
def test_compare_puts_the_runs_of_several_evaluations_side_by_side(workspace: dict[str, Path], tmp_path: Path) -> None:
    from click.testing import CliRunner

    from deflow_pipeline.cli import main

    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    every = evaluate(EvalConfig(data="mini/val", subset="all", bev_pairs=0, runs=[str(workspace["checkpoint"])]), ws, CPU)  # type: ignore[arg-type]
    official = evaluate(EvalConfig(data="mini/val", subset="official", bev_pairs=0), ws, CPU)  # type: ignore[arg-type]
    shown = CliRunner().invoke(main, ["--store", str(workspace["store"]), "--data-manifest", str(workspace["manifest"]), "compare",
                                      every.artifact_id, official.artifact_id, "--csv", str(tmp_path / "runs.csv")])
    assert shown.exit_code == 0, shown.output
    table = pd.read_csv(tmp_path / "runs.csv")
    assert list(table["eval"]) == [every.artifact_id] * 2 + [official.artifact_id]
    assert list(table["pairs"]) == [12, 12, 3] and table.iloc[0]["run"] == "ego-motion"
    summary = every.details["summary"]
    assert table.iloc[1]["EPE 3-Way Average"] == pytest.approx(summary.runs[1].official["EPE 3-Way Average"])
    assert f"| {summary.runs[1].name} | – | `{every.artifact_id}` |" in shown.output  # a checkpoint file: no training


def test_ego_motion_baseline_scores_zero_residual(workspace: dict[str, Path]) -> None:
    result = evaluate(EvalConfig(data="mini/val", subset="all"), Workspace.at(Store(workspace["store"]), workspace["manifest"]), CPU)  # type: ignore[arg-type]
    assert "summary" in result.details and [run.name for run in result.details["summary"].runs] == ["ego-motion"]
    baseline = result.details["summary"].runs[0]
    assert result.details["summary"].evaluated_pairs == 12
    assert baseline.official["Dynamic IoU"] == 0.0  # it never calls a point dynamic
    assert baseline.official["EPE/Background/Static"] < 1e-3  # only float16 rounding of the files remains
    assert baseline.official["EPE/Foreground/Dynamic"] > 0.1
    dynamic = [c.dynamic_normalized_epe for c in baseline.bucketed.classes.values() if c.dynamic_points]
    np.testing.assert_allclose(dynamic, 1.0)

    report = result.artifact_path / "report.md"
    written = report.stat().st_mtime_ns
    again = evaluate(EvalConfig(data="mini/val", subset="all"), Workspace.at(Store(workspace["store"]), workspace["manifest"]), CPU)  # type: ignore[arg-type]
    assert again.artifact_id == result.artifact_id and again.processed == () and again.skipped == tuple(sorted(again.skipped))
    assert json.loads(json_text(again.details["summary"].to_json())) == json.loads((result.artifact_path / "metrics.json").read_text())
    assert report.stat().st_mtime_ns == written  # nothing redone, nothing rewritten


def test_full_flow_covers_every_raw_point_and_ground_gets_the_rigid_flow(workspace: dict[str, Path]) -> None:
    artifact = _infer(workspace, str(workspace["checkpoint"]))
    data_file = sorted((workspace["data"] / "data").glob("*.h5"))[0]
    pair = next(iter_pairs(data_file))
    path = artifact / "data" / data_file.name
    with open_predictions_file(path) as handle:
        prediction = read_prediction(path, pair.group_name, handle, full_flow=True)
    sweep = read_lidar_sweep(workspace["synth"] / "sensor" / "val" / pair.log_id / "sensors" / "lidar" / f"{pair.sweep0.timestamp_ns}.feather",
                             pair.sweep0.timestamp_ns)
    assert prediction.full_flow_m is not None and len(prediction.full_flow_m) == sweep.num_points_raw
    rigid = pair.rigid_flow_m(sweep.xyz_ego_m.astype(np.float64))  # the exact one: av2's float32 one is within 1 mm
    ground = np.ones(sweep.num_points_raw, dtype=bool)
    ground[pair.pc0_index] = False
    assert ground.sum() > 1000
    np.testing.assert_allclose(prediction.full_flow_m[ground], rigid[ground], atol=2e-3)
    np.testing.assert_allclose(prediction.full_flow_m[pair.pc0_index], rigid[pair.pc0_index] + prediction.flow_residual_m, atol=2e-3)
    av2_rigid = rigid_flow_float32(pair.ego1_SE3_ego0_av2, sweep.xyz_ego_m)  # what the submission files build on
    np.testing.assert_array_equal(prediction.full_flow_m[ground], av2_rigid[ground])  # the same function on the same sweep
    assert np.abs(prediction.flow_residual_m).max() > 0  # the (untrained) model does predict something
    assert not prediction.in_range.all()  # the small model's ±25.6 m range leaves far points out ...
    assert np.all(prediction.flow_residual_m[~prediction.in_range] == 0)  # ... with the ego motion alone


def test_predict_api_matches_the_infer_stage(workspace: dict[str, Path]) -> None:
    artifact = _infer(workspace, str(workspace["checkpoint"]))
    data_file = sorted((workspace["data"] / "data").glob("*.h5"))[1]
    pair = next(iter_pairs(data_file))
    with open_predictions_file(artifact / "data" / data_file.name) as handle:
        expected = read_prediction(artifact / "data" / data_file.name, pair.group_name, handle, full_flow=True)
    points_ego0 = pair.pc0_ego0_m.astype(np.float64)
    flow = deflow_pipeline.predict(points_ego0, pair.pc1_ego1_m, pair.ego1_SE3_ego0, checkpoint=workspace["checkpoint"])
    assert expected.full_flow_m is not None
    np.testing.assert_allclose(flow.residual_flow_m, expected.flow_residual_m, atol=2e-5)
    np.testing.assert_allclose(flow.flow_m, expected.full_flow_m[pair.pc0_index], atol=2e-3)  # exact vs av2's float32 rigid part
    assert flow.is_dynamic.dtype == bool and flow.in_range.dtype == bool

    baseline = deflow_pipeline.predict(points_ego0, pair.pc1_ego1_m, pair.ego1_SE3_ego0, checkpoint="ego-motion")
    np.testing.assert_allclose(baseline.flow_m, pair.pc0_ego1_m - points_ego0, atol=1e-5)
    assert not baseline.is_dynamic.any()
    with pytest.raises(InputError, match="history: .* reads two frames: it takes no history"):
        deflow_pipeline.predict(points_ego0, pair.pc1_ego1_m, pair.ego1_SE3_ego0, history=[(points_ego0, np.eye(4))],
                                checkpoint=workspace["checkpoint"])
    with pytest.raises(InputError, match="pc1: expected an \\(N, 3\\) array"):
        deflow_pipeline.predict(points_ego0, pair.pc1_ego1_m[:, :2], checkpoint="ego-motion")
    with pytest.raises(ConfigError, match="no such file"):
        deflow_pipeline.predict(points_ego0, pair.pc1_ego1_m, checkpoint=workspace["folder"] / "missing.pt")


def test_a_frame_without_a_prediction_fails_the_eval_naming_it(workspace: dict[str, Path], tmp_path: Path) -> None:
    store_root = tmp_path / "store"
    (store_root / "preprocess").mkdir(parents=True)
    (store_root / "preprocess" / workspace["data"].name).symlink_to(workspace["data"])
    (store_root / "synth").symlink_to(workspace["store"] / "synth")
    store = Store(store_root)
    infer(InferConfig(data="mini/val", checkpoint="ego-motion"), Workspace.at(store, workspace["manifest"]), CPU)
    victim = sorted((store_root / "infer").glob("*/data/*.h5"))[0]
    recorded = victim.stat()
    with h5py.File(victim, "a") as handle:  # HDF5 keeps the file size
        first = sorted(handle.keys(), key=int)[0]
        del handle[first]
    os.utime(victim, ns=(recorded.st_atime_ns, recorded.st_mtime_ns))  # and the time: the cheap check trusts it
    result = evaluate(EvalConfig(data="mini/val", subset="all"), Workspace.at(store, workspace["manifest"]), CPU)  # type: ignore[arg-type]
    assert result.status == "failed" and "summary" not in result.details
    (error,) = result.failed.values()
    assert str(victim) in error and f"has no prediction at t0 = {first}" in error
    assert not (result.artifact_path / "metrics.json").exists()


def test_test_split_submission_with_the_official_mask_archive(tmp_path: Path) -> None:
    """The real excerpt's unlabelled test log: masks made by av2's own tool, submission checked by av2's validator."""
    store = Store(tmp_path / "store")
    manifest = REPO / "data_manifest.yaml"
    preprocess(PreprocessConfig(dataset="av2-sample", split="test"), Workspace.at(store, manifest))
    masks = tmp_path / "official_masks.zip"
    with torch.no_grad():
        make_mask_files(str(masks), str(DATA_ROOT), "av2-sample", "test")
    artifact = infer(InferConfig(data="av2-sample/test", checkpoint="ego-motion", mask_file=str(masks)), Workspace.at(store, manifest), CPU)
    assert artifact.status == "complete" and artifact.details["submission"] is not None
    with zipfile.ZipFile(masks) as official, zipfile.ZipFile(artifact.details["submission"]) as submitted:
        (name,) = official.namelist()
        assert submitted.namelist() == [name]
        mask = pd.read_feather(official.open(name))["mask"].to_numpy()
        rows = pd.read_feather(submitted.open(name))
    assert len(rows) == mask.sum() and list(rows.columns) == ["flow_tx_m", "flow_ty_m", "flow_tz_m", "is_dynamic"]
    assert all(rows[c].dtype == np.float16 for c in ("flow_tx_m", "flow_ty_m", "flow_tz_m"))
    assert not (artifact.artifact_path / "masks.zip").exists()  # the official archive is the reference

    with pytest.raises(ConfigError, match="mask_file needs full_flow"):
        infer(InferConfig(data="av2-sample/test", checkpoint="ego-motion", mask_file=str(masks), full_flow=False), Workspace.at(store, manifest), CPU)
    with pytest.raises(InputError, match="mask_file not found"):
        infer(InferConfig(data="av2-sample/test", checkpoint="ego-motion", mask_file=str(tmp_path / "none.zip")), Workspace.at(store, manifest), CPU)

    # Without the official archive a test-split submission is refused (it once packed against our masks without a
    # word), before any artifact is made; --own-masks packs it against ours and the run says so.
    made = sorted(path.name for path in (store.root / "infer").iterdir())
    with pytest.raises(ConfigError, match="needs the official mask archive .* --own-masks"):
        infer(InferConfig(data="av2-sample/test", checkpoint="ego-motion"), Workspace.at(store, manifest), CPU)
    assert sorted(path.name for path in (store.root / "infer").iterdir()) == made
    own = infer(InferConfig(data="av2-sample/test", checkpoint="ego-motion", own_masks=True), Workspace.at(store, manifest), CPU)
    assert own.status == "complete" and (own.artifact_path / "masks.zip").is_file()
    assert any("own masks (--own-masks): a local check, not a leaderboard entry" in note for note in own.notes)


def test_real_pair_masks_equal_av2s_and_full_flow_is_read_from_the_raw_log(tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    manifest = REPO / "data_manifest.yaml"
    preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(store, manifest))
    artifact = infer(InferConfig(data="av2-sample/val", checkpoint="ego-motion"), Workspace.at(store, manifest), CPU).artifact_path
    official = tmp_path / "masks.zip"
    with torch.no_grad():
        make_mask_files(str(official), str(DATA_ROOT), "av2-sample", "val")
    with zipfile.ZipFile(official) as theirs, zipfile.ZipFile(artifact / "masks.zip") as ours:
        (name,) = theirs.namelist()
        np.testing.assert_array_equal(pd.read_feather(ours.open(name))["mask"], pd.read_feather(theirs.open(name))["mask"])
    with open_predictions_file(artifact / "data" / f"{VAL_LOG.name}.h5") as handle:
        (group,) = handle.keys()
        full = handle[group]["full_flow"][()]
    assert len(full) == len(pd.read_feather(VAL_LOG / "sensors" / "lidar" / f"{group}.feather"))


@pytest.mark.slow
def test_cli_infer_and_eval_errors_are_clear(workspace: dict[str, Path]) -> None:
    base = [sys.executable, "-m", "deflow_pipeline", "--store", str(workspace["store"]), "--data-manifest", str(workspace["manifest"])]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    bad = subprocess.run([*base, "infer", "--data", "mini/val", "--checkpoint", "nope.pt"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "checkpoint 'nope.pt': no such file" in bad.stderr and "Traceback" not in bad.stderr
    missing = subprocess.run([*base, "eval", "--data", "mini/val", "--checkpoint", "0123456789abcdef"], capture_output=True, text=True, env=env)
    assert missing.returncode == 2 and "no train artifact with id 0123456789abcdef" in missing.stderr
    ok = subprocess.run([*base, "eval", "--data", "mini/val", "--subset", "all", "--device", "cpu"], capture_output=True, text=True, env=env)
    assert ok.returncode == 0, ok.stderr
    assert "ego-motion" in ok.stdout and "report:" in ok.stdout


def test_view_writes_one_pairs_recording_with_every_runs_flow_and_says_how_to_open_it(workspace: dict[str, Path]) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk is the optional 'viewer' extra (`make test` installs it)")
    from click.testing import CliRunner

    from deflow_pipeline.cli import main

    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    result = evaluate(EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])], bev_pairs=0, subset="all"), ws, CPU)  # type: ignore[arg-type]
    base = ["--store", str(workspace["store"]), "--data-manifest", str(workspace["manifest"]), "view", result.artifact_id]
    shown = CliRunner().invoke(main, [*base, "--pair", "2"])
    assert shown.exit_code == 0, shown.output
    path = result.artifact_path / "view" / "pair-2.rrd"
    assert f"open it with: rerun {path}" in shown.output and "1 pair(s)" in shown.output
    content = path.read_bytes()
    assert content[:4] == b"RRF2"  # rerun's file magic
    trained = rerun_entity(result.details["runs"][1].name)
    for entity in (b"pc0", b"pc1", b"flow/labels", b"flow/ego-motion", f"flow/{trained}".encode(), b"error/ego-motion", f"error/{trained}".encode()):
        assert entity in content, entity
    spread = CliRunner().invoke(main, [*base, "--max-pairs", "3"])
    assert spread.exit_code == 0 and "3 pair(s)" in spread.output
    assert (result.artifact_path / "view" / "pairs-3.rrd").stat().st_size > 2 * len(content)  # three pairs, not one
    wrong = CliRunner().invoke(main, [*base, "--pair", "12"])
    assert wrong.exit_code == 2 and "has pairs 0 to 11" in wrong.output


def test_view_and_the_viewer_it_opens_send_no_usage_analytics(workspace: dict[str, Path], tmp_path: Path) -> None:
    """Issue 45: rerun's analytics were left on for `view`. Writing the recording leaves no trace of rerun's analytics
    in the user's home (its SDK sends nothing), and the viewer `--open` starts runs with them off."""
    pytest.importorskip("rerun", reason="rerun-sdk is the optional 'viewer' extra (`make test` installs it)")
    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    result = evaluate(EvalConfig(data="mini/val", runs=["ego-motion"], bev_pairs=0, subset="all"), ws, CPU)  # type: ignore[arg-type]
    home, bin_dir = tmp_path / "home", tmp_path / "bin"
    home.mkdir()
    bin_dir.mkdir()
    seen = tmp_path / "viewer-saw"
    fake_viewer = bin_dir / "rerun"  # stands in for the viewer: no display here; says what it was started with
    fake_viewer.write_text(f'#!/bin/sh\nprintf "%s\\n%s\\n" "${{CI:-unset}}" "$1" > {seen}\n')
    fake_viewer.chmod(0o755)
    env = {key: value for key, value in os.environ.items() if key != "CI" and not key.startswith("XDG_")}
    env.update(HOME=str(home), PATH=f"{bin_dir}{os.pathsep}{env['PATH']}")
    shown = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(workspace["store"]), "--data-manifest",
                            str(workspace["manifest"]), "view", result.artifact_id, "--pair", "0", "--open"],
                           env=env, capture_output=True, text=True, timeout=600)
    assert shown.returncode == 0, shown.stderr
    recording = result.artifact_path / "view" / "pair-0.rrd"
    assert recording.is_file()
    assert [path for path in home.rglob("*") if "rerun" in path.name.lower()] == []  # no analytics id, config or events
    for _ in range(100):  # the viewer is started, not waited for
        if seen.is_file() and seen.read_text().count("\n") == 2:
            break
        time.sleep(0.1)
    assert seen.read_text().splitlines() == ["1", str(recording)]


def test_an_official_subset_eval_predicts_only_the_pairs_it_scores(workspace: dict[str, Path]) -> None:
    """It once predicted all 12 pairs to score 3 (at AV2 scale five times the inference needed). Now its runs'
    infer artifacts hold the scored pairs alone, and the scores equal those read from every pair's predictions."""
    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    runs = [str(workspace["checkpoint"])]
    official = evaluate(EvalConfig(data="mini/val", runs=runs, bev_pairs=1, subset="official"), ws, CPU)  # type: ignore[arg-type]
    assert official.status == "complete" and official.details["summary"].evaluated_pairs == 3
    for run in official.details["runs"]:
        predicted = 0
        for path in sorted((run.infer_path / "data").glob("*.h5")):
            with h5py.File(path, "r") as handle:
                predicted += len(handle.keys())
        assert predicted == 3, run.name
    # The same scores as from an every-pair infer artifact (the one an eval of every pair reads), for each run.
    everything = _infer(workspace, runs[0])
    assert everything not in {run.infer_path for run in official.details["runs"]}
    scored = {run.name: run.official for run in official.details["summary"].runs}
    rescored = evaluate(EvalConfig(data="mini/val", runs=runs, bev_pairs=0, subset="official",  # type: ignore[arg-type]
                                   submissions=[str(everything / "submission.zip")]), ws, CPU)
    assert rescored.artifact_id != official.artifact_id
    submitted = next(run for run in rescored.details["summary"].runs if run.is_submission)
    for metric, value in scored[official.details["runs"][1].name].items():
        assert submitted.official[metric] == pytest.approx(value, rel=1e-3, abs=1e-4, nan_ok=True), metric  # float16 files
    # view shows only the pairs the eval scored (the others have no predictions in its artifacts).
    pytest.importorskip("rerun", reason="rerun-sdk is the optional 'viewer' extra (`make test` installs it)")
    from deflow_pipeline.evaluation.view import write_view

    assert write_view(ws.store, official.artifact_id, max_pairs=10)[1] == 3
    with pytest.raises(ConfigError, match="not in it: give one of \\[0, 5, 10\\]"):
        write_view(ws.store, official.artifact_id, pair=1)


@pytest.mark.slow
def test_on_the_real_pair_the_baseline_reproduces_av2s_rigid_flow_example_on_av2s_files(tmp_path: Path) -> None:
    """av2's example submission (its loader's float32 ego motion as the flow, nothing dynamic), scored by av2's
    evaluator against av2's annotation files, equals our ego-motion baseline's metrics.json; a model's too."""
    from av2.evaluation.scene_flow.utils import get_eval_point_mask, get_eval_subset, write_output_file
    from av2.torch.data_loaders.scene_flow import SceneFlowDataloader
    from kornia.geometry.linalg import transform_points

    store, manifest = Store(tmp_path / "store"), REPO / "data_manifest.yaml"
    preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(store, manifest))
    torch.manual_seed(0)
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(checkpoint, make_checkpoint(SceneFlowModel(SMALL_MODEL)))
    result = evaluate(EvalConfig(data="av2-sample/val", runs=[str(checkpoint)], subset="all", bev_pairs=0),
                      Workspace.at(store, manifest), CPU)
    assert result.status == "complete"
    masks = result.details["runs"][0].infer_path / "masks.zip"
    annotations = av2_annotations(DATA_ROOT, "av2-sample", "val", masks, tmp_path / "annotations")

    example = tmp_path / "example"
    with torch.no_grad():
        loader = SceneFlowDataloader(DATA_ROOT, "av2-sample", "val")
        for index in get_eval_subset(loader):
            sweep_0, _, ego1_SE3_ego0, _ = loader[index]
            pc = sweep_0.lidar.as_tensor()[:, :3]
            rigid = transform_points(ego1_SE3_ego0.matrix(), pc[None])[0] - pc
            mask = get_eval_point_mask(sweep_0.sweep_uuid, masks)
            write_output_file(rigid[mask].numpy(), np.zeros(int(mask.sum()), dtype=bool), sweep_0.sweep_uuid, example)
    shutil.make_archive(str(tmp_path / "example"), "zip", example)
    theirs = results_to_dict(evaluate_zip(annotations, tmp_path / "example.zip"))
    ours = result.details["summary"].runs[0].official
    for key, value in theirs.items():
        np.testing.assert_allclose(ours[key], value, rtol=1e-9, atol=1e-12, err_msg=key)
    # The figures av2's example gives on av2's files (and our own earlier submission did not: BS 0.000823).
    # BS is exactly 0 by construction (our rigid flow is av2's, bit for bit); the others to 7 decimals, as av2's
    # example prints them: numpy's SIMD sums may differ by ~1e-16 between CPUs, far below that.
    assert ours["EPE/Background/Static"] == 0 and round(ours["EPE/Foreground/Dynamic"], 7) == 0.6737204
    assert round(ours["EPE 3-Way Average"], 7) == 0.2266548 and round(ours["Accuracy Relax/Foreground/Dynamic"], 7) == 0.0252886
    for run, entry in zip(result.details["runs"], result.details["summary"].runs):
        scored = results_to_dict(evaluate_zip(annotations, run.infer_path / "submission.zip"))
        for key, value in scored.items():
            np.testing.assert_allclose(entry.official[key], value, rtol=1e-9, atol=1e-12, err_msg=f"{run.name}: {key}")
    # av2's example as a submission, on av2's annotation files, beside our runs: av2's figures again, and the
    # 2024 metric of its background 0 (its rigid part removed with the float32 ego motion that made it).
    beside = evaluate(EvalConfig(data="av2-sample/val", runs=[str(checkpoint)], submissions=[str(tmp_path / "example.zip")],
                                 annotations=str(annotations), subset="all", bev_pairs=0), Workspace.at(store, manifest), CPU)
    assert beside.status == "complete", beside.failed
    *ours_runs, example_run = beside.details["summary"].runs
    for key, value in theirs.items():
        np.testing.assert_allclose(example_run.official[key], value, rtol=1e-9, atol=1e-12, err_msg=key)
    for mine, before in zip(ours_runs, result.details["summary"].runs):
        assert mine.official == pytest.approx(before.official, rel=1e-12, nan_ok=True)
    assert example_run.bucketed.classes["BACKGROUND"].static_epe < 1e-4


def _rewrite_zip(source: Path, target: Path, change: dict[str, bytes | None]) -> Path:
    """A copy of a zip with members replaced (bytes) or left out (None)."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for name in old.namelist():
            content = change.get(name, old.read(name))
            if content is not None:
                new.writestr(name, content)
    return target


def _feather_bytes(frame: pd.DataFrame) -> bytes:
    buffer = io.BytesIO()
    frame.to_feather(buffer)
    return buffer.getvalue()


@pytest.mark.slow  # a whole infer and eval (or several)
def test_someone_elses_submission_on_av2s_annotation_files_beside_our_runs(workspace: dict[str, Path], tmp_path: Path) -> None:
    """A submission archive from elsewhere, scored against av2's own annotation files in one report with our model:
    equal to av2's evaluate_zip, and to the model it was made from."""
    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    model_infer = _infer(workspace, str(workspace["checkpoint"]))
    theirs_zip = tmp_path / "elsewhere" / "their-entry.zip"
    theirs_zip.parent.mkdir()
    shutil.copy(model_infer / "submission.zip", theirs_zip)
    annotations = av2_annotations(workspace["synth"].parent, workspace["synth"].name, "val", model_infer / "masks.zip", tmp_path / "gt")
    result = evaluate(EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])], submissions=[str(theirs_zip)],
                                 annotations=str(annotations), bev_pairs=1), ws, CPU)
    assert result.status == "complete", result.failed
    baseline, model, submitted = result.details["summary"].runs
    assert submitted.name == "their-entry.zip" and result.details["summary"].subset == "annotations"
    assert result.details["summary"].evaluated_pairs == 3
    expected = results_to_dict(evaluate_zip(annotations, theirs_zip))
    for key, value in expected.items():
        np.testing.assert_allclose(submitted.official[key], value, rtol=1e-9, atol=1e-12, err_msg=key)
        np.testing.assert_allclose(model.official[key], value, rtol=1e-9, atol=1e-12, err_msg=key)
    # The 2024 metric of the archive: its residual is float16 full flow − av2's float32 rigid flow.
    for meta, values in model.bucketed.classes.items():
        np.testing.assert_allclose(submitted.bucketed.classes[meta].static_epe, values.static_epe, atol=2e-3, equal_nan=True, err_msg=meta)
    report = (result.artifact_path / "report.md").read_text()
    assert "| **their-entry.zip** |" in report and "submission `their-entry.zip`" in report
    assert "the given annotation files" in report
    assert len(list((result.artifact_path / "figures").glob("bev_*.png"))) == 1
    # The id follows the archive's content, not its place; another archive is another evaluation.
    moved = tmp_path / "their-entry.zip"
    shutil.copy(theirs_zip, moved)
    spec = artifact_spec("eval", EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])], submissions=[str(moved)],
                                       annotations=str(annotations), bev_pairs=1), ws)
    assert spec.artifact_id == result.artifact_id


@pytest.mark.slow
def test_a_wrong_submission_archive_or_annotation_folder_is_an_error_naming_the_file(workspace: dict[str, Path], tmp_path: Path) -> None:
    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    good = _infer(workspace, "ego-motion") / "submission.zip"
    with zipfile.ZipFile(good) as archive:
        first = sorted(archive.namelist())[0]
        frame = pd.read_feather(io.BytesIO(archive.read(first)))
    cases = {
        "missing": ({first: None}, f"has no prediction for 1 of the 3 evaluated frames, first {first}"),
        "float32": ({first: _feather_bytes(frame.astype({"flow_tx_m": np.float32}))},
                    f"{first}: column flow_tx_m is float32, av2's format needs float16"),
        "rows": ({first: _feather_bytes(frame.iloc[:-1].reset_index(drop=True))},
                 f"{first} has {len(frame) - 1} rows, the frame {len(frame)} evaluated points"),
        "columns": ({first: _feather_bytes(frame.drop(columns=["is_dynamic"]))}, f"{first} lacks column(s) is_dynamic"),
        "garbage": ({first: b"not feather"}, f"{first} is not a feather file"),
        # a NaN row would be skipped by av2's metrics (a better score), an infinite one overflow them
        "nan": ({first: _feather_bytes(frame.assign(flow_tx_m=frame["flow_tx_m"].where(frame.index != 0, np.float16("nan"))))},
                f"{first}: 1 of {len(frame)} rows have a NaN or infinite flow"),
        "inf": ({first: _feather_bytes(frame.assign(flow_ty_m=np.full(len(frame), np.inf, np.float16)))},
                f"{first}: {len(frame)} of {len(frame)} rows have a NaN or infinite flow"),
    }
    # a flipped byte inside a member's compressed data: its CRC fails when it is read
    rotten = tmp_path / "rotten.zip"
    rotten.write_bytes(good.read_bytes())
    with zipfile.ZipFile(good) as archive:
        info = archive.getinfo(first)
    data = bytearray(rotten.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + info.compress_size // 2] ^= 0xFF
    rotten.write_bytes(bytes(data))
    result = evaluate(EvalConfig(data="mini/val", submissions=[str(rotten)], bev_pairs=0), ws, CPU)
    (text,) = result.failed.values()
    assert str(rotten) in text and f"{first} cannot be read from the archive" in text and "unexpected" not in text
    for name, (change, message) in cases.items():
        bad = _rewrite_zip(good, tmp_path / f"{name}.zip", change)
        try:
            result = evaluate(EvalConfig(data="mini/val", submissions=[str(bad)], bev_pairs=0), ws, CPU)
        except InputError as error:
            text = str(error)
        else:  # a frame's problem fails that log's item, naming the archive; the other logs are evaluated
            assert result.status == "failed", name
            (text,) = result.failed.values()
            assert len(result.processed) == 2, name
        assert str(bad) in text and message in text, f"{name}: {text}"
    cut = tmp_path / "cut.zip"  # a copy or download that stopped half-way: no end record
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match="cut.zip: a zip archive cut short"):
        evaluate(EvalConfig(data="mini/val", submissions=[str(cut)], bev_pairs=0), ws, CPU)
    # The same damage to an infer artifact's own submission.zip: status and artifacts no longer call it complete.
    original = good.read_bytes()
    good.write_bytes(cut.read_bytes())
    report = status_report(good.parent, query_slurm=False)
    assert report.startswith(f"infer {good.parent.name} (ego-motion): damaged") and "submission.zip" in report, report
    assert {summary.id: (summary.name, summary.status) for summary in ws.store.list()}[good.parent.name] == ("ego-motion", "damaged")
    good.write_bytes(original)
    not_zip = tmp_path / "entry.zip"
    not_zip.write_text("hello")
    with pytest.raises(InputError, match="not a zip archive"):
        evaluate(EvalConfig(data="mini/val", submissions=[str(not_zip)], bev_pairs=0), ws, CPU)
    with pytest.raises(InputError, match="submission archive not found"):
        evaluate(EvalConfig(data="mini/val", submissions=[str(tmp_path / "none.zip")], bev_pairs=0), ws, CPU)
    # Annotation files of frames the data does not have, or of other points, are refused by name too.
    other = tmp_path / "annotations" / "not-a-log-of-ours"
    other.mkdir(parents=True)
    frame.to_feather(other / "315966265259836000.feather")
    with pytest.raises(InputError, match="holds 1 frame\\(s\\) the data .* has no pair for, first not-a-log-of-ours/315966265259836000"):
        evaluate(EvalConfig(data="mini/val", annotations=str(tmp_path / "annotations"), bev_pairs=0), ws, CPU)
    base = [sys.executable, "-m", "deflow_pipeline", "--store", str(workspace["store"]), "--data-manifest", str(workspace["manifest"])]
    cli = subprocess.run([*base, "eval", "--data", "mini/val", "--submission", str(tmp_path / "missing.zip"), "--device", "cpu"],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert cli.returncode == 2 and str(tmp_path / "missing.zip") in cli.stderr and "Traceback" not in cli.stderr, cli.stderr


@pytest.mark.slow
def test_a_presentation_setting_redraws_the_report_and_evaluates_nothing_again(workspace: dict[str, Path]) -> None:
    ws = Workspace.at(Store(workspace["store"]), workspace["manifest"])
    config = EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])], subset="all", bev_pairs=1, distance_bin_m=5)
    first = evaluate(config, ws, CPU)
    stats = {path: path.stat().st_mtime_ns for path in (first.artifact_path / "stats").glob("*.parquet")}
    records = {path: path.read_bytes() for path in (first.artifact_path / "items").glob("*.json")}
    metrics = (first.artifact_path / "metrics.json").read_text()
    redrawn = evaluate(config.model_copy(update={"bev_pairs": 3, "distance_bin_m": 10}), ws, CPU)
    assert redrawn.artifact_id == first.artifact_id and redrawn.processed == ()
    assert {path: path.stat().st_mtime_ns for path in stats} == stats  # no log evaluated again
    assert {path: path.read_bytes() for path in records} == records
    assert (redrawn.artifact_path / "metrics.json").read_text() == metrics
    assert len(list((redrawn.artifact_path / "figures").glob("bev_*.png"))) == 3
    assert json.loads((redrawn.artifact_path / "report.json").read_text())["presentation"]["distance_bin_m"] == 10
    manifest = json.loads((redrawn.artifact_path / "manifest.json").read_text())
    assert manifest["status"] == "complete" and sum("bev_" in entry["path"] for entry in manifest["stage_files"]) == 3
    # Fewer pictures: the old ones go, from the folder and the manifest.
    fewer = evaluate(config.model_copy(update={"bev_pairs": 0}), ws, CPU)
    assert not list((fewer.artifact_path / "figures").glob("bev_*.png"))
    # The same presentation again: nothing is redrawn.
    report = fewer.artifact_path / "report.md"
    written = report.stat().st_mtime_ns
    evaluate(config.model_copy(update={"bev_pairs": 0}), ws, CPU)
    assert report.stat().st_mtime_ns == written


def test_the_distance_table_counts_every_labelled_point_and_the_figures_show_the_model_grid(workspace: dict[str, Path]) -> None:
    result = evaluate(EvalConfig(data="mini/val", runs=[str(workspace["checkpoint"])], subset="all", bev_pairs=1),
                      Workspace.at(Store(workspace["store"]), workspace["manifest"]), CPU)
    distances = np.concatenate([np.linalg.norm(pair.pc0_ego0_m[pair.labels.is_valid, :2].astype(np.float64), axis=1)
                                for path in sorted((workspace["data"] / "data").glob("*.h5")) for pair in iter_pairs(path)])
    counts = np.histogram(distances, bins=[0, 35, 50, 75, 100, np.inf])[0]
    report = (result.artifact_path / "report.md").read_text()
    (row,) = [line for line in report.splitlines() if line.startswith("| points (dynamic) |")]
    assert [int(cell.split(" (")[0].replace(",", "")) for cell in row.strip("|").split("|")[1:]] == list(counts)
    assert counts[0] > 0 and counts[1] > 0  # points inside and beyond the small model's 25.6 m grid
    model = result.details["runs"][1]
    assert model.grid_xy_m == (-25.6, 25.6, -25.6, 25.6)
    summary = result.details["summary"].runs
    beyond = [(a.epe_m, b.epe_m) for a, b in zip(summary[0].error_by_distance, summary[1].error_by_distance)
              if a.from_m >= 25.6 * np.sqrt(2) + 1]
    assert beyond and all(a == pytest.approx(b) for a, b in beyond)  # outside its grid a model is the baseline
