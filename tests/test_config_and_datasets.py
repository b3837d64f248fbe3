"""Config validation, the data manifest and shards: clear one-line errors, deterministic selections."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import REPO_MANIFEST, SAMPLE_ROOT

from deflow_pipeline.datasets import Shard, load_datasets
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.specs import PreprocessConfig, TrainConfig
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace


def test_pipeline_file_section_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text("preprocess:\n  dataset: av2-sample\n  split: val\n  ground_height_threshold_m: 0.25\n")
    config = PreprocessConfig.load(path, {"split": "test", "dataset": None})
    assert (config.dataset, config.split, config.ground_height_threshold_m) == ("av2-sample", "test", 0.25)
    assert config.config_hash() == PreprocessConfig.load(path, {"split": "test"}).config_hash()
    assert config.config_hash() != PreprocessConfig.load(path).config_hash()


def test_unknown_and_invalid_keys_name_the_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text("preprocess:\n  dataset: d\n  split: val\n  grund_threshold: 1\n  compression: zstd\n")
    with pytest.raises(ConfigError) as error:
        PreprocessConfig.load(path)
    message = str(error.value)
    assert f"{path} [preprocess]" in message
    assert "key 'grund_threshold': unknown key" in message
    assert "key 'compression'" in message and "zstd" in message
    path.write_text("preprocess: {dataset: d}\n")
    with pytest.raises(ConfigError, match="key 'split': required but not given"):
        PreprocessConfig.load(path)
    path.write_text("preprocces:\n  dataset: d\n")
    with pytest.raises(ConfigError, match="unknown section"):
        PreprocessConfig.load(path)
    path.write_text("")  # an empty file: say so, not only which key is missing
    with pytest.raises(ConfigError, match=r"p.yaml is empty.*key 'dataset': required"):
        PreprocessConfig.load(path)
    path.write_text("train:\n  epochs: 1\n")
    with pytest.raises(ConfigError, match=r"p.yaml has no 'preprocess' section \(it has: train\)"):
        PreprocessConfig.load(path)
    path.write_text("preprocess: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        PreprocessConfig.load(path)


def get_dataset(name: str, manifest: Path) -> object:
    return Workspace.at(Store("unused-store"), manifest).dataset(name)


def test_repo_manifest_declares_the_excerpt() -> None:
    dataset = get_dataset("av2-sample", REPO_MANIFEST)
    assert dataset.root.samefile(SAMPLE_ROOT)  # the same folder, whatever the path
    assert [log.log_id for log in dataset.list_logs("val")] == ["7fab2350-7eaf-3b7e-a39d-6937a4c1bede"]
    assert dataset.is_labelled("val") and not dataset.is_labelled("test")
    assert "root" not in dataset.identity("val")


def test_manifest_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="dataset 'nope' is not declared"):
        get_dataset("nope", REPO_MANIFEST)
    with pytest.raises(ConfigError, match="has no split 'dev'"):
        get_dataset("av2-sample", REPO_MANIFEST).list_logs("dev")
    missing_root = tmp_path / "m-root.yaml"
    missing_root.write_text(f"schema_version: 1\ndatasets:\n  x:\n    kind: av2-sensor\n    root: {tmp_path}/nowhere\n    splits: [val]\n")
    with pytest.raises(ConfigError, match=rf"dataset 'x': root {tmp_path}/nowhere does not exist"):
        get_dataset("x", missing_root)
    with pytest.raises(ConfigError, match="data manifest not found"):
        load_datasets(tmp_path / "missing.yaml")
    bad = tmp_path / "m.yaml"
    bad.write_text("schema_version: 1\ndatasets:\n  x:\n    kind: kitti\n    root: .\n    splits: [a]\n")
    with pytest.raises(ConfigError, match=r"key 'datasets.x.kind'"):
        load_datasets(bad)
    frame = tmp_path / "m-frame.yaml"
    frame.write_text("schema_version: 1\ndatasets:\n  x:\n    kind: av2-sensor\n    root: .\n    splits: [a]\n    points_frame: ego\n")
    with pytest.raises(ConfigError, match="'points_frame' and 'av2_root' are only for osf-h5 datasets"):
        load_datasets(frame)
    frame.write_text("schema_version: 1\ndatasets:\n  x:\n    kind: osf-h5\n    root: .\n    splits: [a]\n    points_frame: lidar\n")
    with pytest.raises(ConfigError, match=r"datasets.x.points_frame"):
        load_datasets(frame)
    with pytest.raises(ConfigError) as error:
        get_dataset("nope", REPO_MANIFEST)
    declared = ", ".join(sorted(yaml.safe_load(REPO_MANIFEST.read_text())["datasets"]))
    assert "\n" not in str(error.value) and f"(declared: {declared})" in str(error.value) and "av2-sample" in declared


def test_a_split_name_cannot_escape_the_store_and_a_key_given_twice_is_refused(tmp_path: Path) -> None:
    escaping = tmp_path / "escape.yaml"
    escaping.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"tiny": {
        "kind": "synthetic", "generator": {"logs": {"../../../../../escaped-split": 1}}}}}))
    with pytest.raises(ConfigError, match=r"split name\(s\) '../../../../../escaped-split': ASCII letters \(a-z, A-Z\), digits"):
        load_datasets(escaping)
    for split in (".hidden", "a/b", "..", "x..y"):
        escaping.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"raw": {"kind": "av2-sensor", "root": ".", "splits": [split]}}}))
        with pytest.raises(ConfigError, match="split name"):
            load_datasets(escaping)
    twice = tmp_path / "twice.yaml"
    twice.write_text("train:\n  train_data: demo/train\n  epochs: 2\n  epochs: 5\n")
    with pytest.raises(ConfigError, match=r"twice.yaml: key 'epochs' is given twice \(lines 3 and 4\)"):
        TrainConfig.load(twice)
    twice.write_text("train:\n  train_data: demo/train\ntrain:\n  epochs: 5\n")
    with pytest.raises(ConfigError, match="key 'train' is given twice"):
        TrainConfig.load(twice)


def test_a_mapping_given_by_set_changes_the_keys_it_names_and_keeps_the_others() -> None:
    demo = Path(__file__).resolve().parents[1] / "pipelines" / "demo.yaml"
    given = TrainConfig.load(demo)
    changed = TrainConfig.load(demo, settings=["model={decoder: linear}"])
    assert changed.model.decoder == "linear" and changed.model.voxel_size_m == given.model.voxel_size_m == 1.0
    assert changed.model.point_cloud_range_m == given.model.point_cloud_range_m


def test_values_that_would_fail_an_hour_in_are_refused_at_validation_naming_the_key() -> None:
    demo = Path(__file__).resolve().parents[1] / "pipelines" / "demo.yaml"
    for setting, message in (("model.voxel_size_m=0.001", "cells along x"), ("seed=99999999999999999999999", "key 'seed'"),
                             ("epochs=99999999999999999999999", "key 'epochs'"),
                             ("model.point_cloud_range_m=[-1.0e300, -1.0e300, -3, 1.0e300, 1.0e300, 3]", "beyond ±1000 m")):
        with pytest.raises(ConfigError, match=message):
            TrainConfig.load(demo, settings=[setting])


def test_a_manifest_reached_through_a_symlink_finds_its_relative_root(tmp_path: Path) -> None:
    (tmp_path / "real" / "data" / "sensor" / "val" / "log-a").mkdir(parents=True)
    (tmp_path / "real" / "m.yaml").write_text("schema_version: 1\ndatasets:\n  x:\n    kind: av2-sensor\n    root: data\n    splits: [val]\n")
    (tmp_path / "link").symlink_to(tmp_path / "real", target_is_directory=True)
    dataset = get_dataset("x", tmp_path / "link" / "m.yaml")
    assert dataset.root.samefile(tmp_path / "real" / "data") and [e.log_id for e in dataset.list_logs("val")] == ["log-a"]


def test_a_workspace_reads_its_data_manifest_once(tmp_path: Path) -> None:
    manifest = tmp_path / "m.yaml"
    manifest.write_text("schema_version: 1\ndatasets:\n  x:\n    kind: av2-sensor\n    root: .\n    splits: [val]\n")
    workspace = Workspace.at(Store(tmp_path / "store"), manifest)
    first = workspace.dataset("x")
    manifest.write_text("not: [valid")  # a second parse would fail
    assert workspace.dataset("x") is first and workspace.datasets["x"] is first


def test_a_synth_section_in_a_pipeline_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "pipeline.yaml"
    path.write_text("synth:\n  seed: 3\ntrain:\n  train_data: demo/train\n")
    with pytest.raises(ConfigError, match="unknown section.*synth.*'generator' entry of its dataset in data_manifest.yaml"):
        TrainConfig.load(path)


@pytest.mark.parametrize("count", [1, 2, 3, 7])
def test_shards_are_disjoint_and_cover_all(count: int) -> None:
    items = [f"log-{k:02d}" for k in range(10)]
    parts = [Shard(index, count).select(items) for index in range(count)]
    assert sorted(sum(parts, [])) == items
    assert sum(len(part) for part in parts) == len(items)
    assert parts == [Shard.parse(f"{index}/{count}").select(items) for index in range(count)]


@pytest.mark.parametrize("text", ["3/3", "-1/2", "a/b", "1", "0/0"])
def test_bad_shards_are_refused(text: str) -> None:
    with pytest.raises(ConfigError):
        Shard.parse(text)
