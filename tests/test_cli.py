"""The command line: stage runs, the artifact listing, and user errors without tracebacks."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner
from conftest import REPO_MANIFEST

from deflow_pipeline.cli import main


def run(*args: str, env: dict[str, str] | None = None):
    return CliRunner().invoke(main, list(args), env=env)


def test_preprocess_then_list_artifacts(tmp_path: Path) -> None:
    env = {"DEFLOW_STORE": str(tmp_path / "store"), "DEFLOW_DATA_MANIFEST": str(REPO_MANIFEST)}
    result = run("preprocess", "--dataset", "av2-sample", "--split", "val", env=env)
    assert result.exit_code == 0, result.output
    assert "complete (1/1 logs done, 1 pairs)" in result.output
    again = run("preprocess", "--dataset", "av2-sample", "--split", "val", env=env)
    assert "this run: 0 processed, 1 already done, 0 failed" in again.output
    listing = run("artifacts", env=env)
    assert listing.exit_code == 0
    header, row = listing.output.strip().splitlines()
    assert header.split() == ["STAGE", "ID", "STATUS", "SIZE", "CREATED", "INPUT"]
    assert row.split()[0] == "preprocess" and row.split()[2] == "complete" and row.endswith("av2-sample/val")


def test_config_file_and_user_errors(tmp_path: Path) -> None:
    store = str(tmp_path / "store")
    result = run("--store", store, "--data-manifest", str(REPO_MANIFEST), "preprocess", "--dataset", "nope", "--split", "val")
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and "dataset 'nope' is not declared" in result.output
    assert "Traceback" not in result.output
    config = tmp_path / "bad.yaml"
    config.write_text("preprocess:\n  dataset: av2-sample\n  split: val\n  nonfinite_points: keep\n")
    result = run("--store", store, "--data-manifest", str(REPO_MANIFEST), "preprocess", "--config", str(config))
    assert result.exit_code == 2 and "key 'nonfinite_points'" in result.output and str(config) in result.output
    result = run("--store", store, "preprocess", "--dataset", "av2-sample", "--split", "val", "--shard", "2/2")
    assert result.exit_code == 2 and "shard 2/2" in result.output
    assert run("--store", store, "artifacts").output.startswith("no artifacts in")


def test_pipeline_config_in_repo_is_valid(tmp_path: Path) -> None:
    config = REPO_MANIFEST.parent / "pipelines" / "preprocess.yaml"
    result = run("--store", str(tmp_path), "--data-manifest", str(REPO_MANIFEST), "preprocess", "--config", str(config))
    assert result.exit_code == 0, result.output
