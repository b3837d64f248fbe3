"""The command line: stage runs, the artifact listing, and user errors without tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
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
    assert header.split() == ["STAGE", "ID", "NAME", "STATUS", "SIZE", "CREATED", "INPUT"]
    assert row.split()[0] == "preprocess" and row.split()[3] == "complete" and row.endswith("av2-sample/val")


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


def test_set_overrides_are_typed_validated_and_suggest_the_nearest_key(tmp_path: Path) -> None:
    store = str(tmp_path / "store")
    config = REPO_MANIFEST.parent / "pipelines" / "demo.yaml"
    result = run("--store", store, "train", "--config", str(config), "--set", "learnin_rate=2e-4")
    assert result.exit_code == 2 and "key 'learnin_rate': unknown key (did you mean learning_rate?)" in result.output
    result = run("--store", store, "train", "--config", str(config), "--set", "model.voxel_size=0.5")
    assert result.exit_code == 2 and "key 'model.voxel_size': unknown key (did you mean model.voxel_size_m?)" in result.output
    deltaflow = REPO_MANIFEST.parent / "pipelines" / "deltaflow-demo.yaml"  # a model told apart by its name: the same help
    result = run("--store", store, "train", "--config", str(deltaflow), "--set", "model.num_frame=3")
    assert result.exit_code == 2 and "key 'model.num_frame': unknown key (did you mean model.num_frames?)" in result.output
    result = run("--store", store, "train", "--config", str(config), "--set", "epochs=true")
    assert result.exit_code == 2 and "key 'epochs'" in result.output and "not a boolean" in result.output
    result = run("--store", store, "train", "--config", str(config), "--set", "no-equals-sign")
    assert result.exit_code == 2 and "expected KEY=VALUE" in result.output


def test_dry_run_prints_the_resolved_config_and_id_and_does_nothing(tmp_path: Path) -> None:
    store = tmp_path / "store"
    base = ["--store", str(store), "--data-manifest", str(REPO_MANIFEST), "preprocess", "--dataset", "av2-sample", "--split", "val"]
    dry = run(*base, "--set", "ground_height_threshold_m=0.25", "--set", "compression_level=4", "--dry-run")
    assert dry.exit_code == 0, dry.output
    resolved = yaml.safe_load(dry.output)["preprocess"]
    assert resolved["ground_height_threshold_m"] == 0.25 and resolved["compression_level"] == 4 and resolved["split"] == "val"
    assert "(not made yet); dry run, nothing done" in dry.output and not store.exists()
    done = run(*base, "--set", "ground_height_threshold_m=0.25", "--set", "compression_level=4")
    assert done.exit_code == 0 and dry.output.split("# preprocess artifact ")[1].split(":")[0] in done.output


def test_make_passes_dataset_and_split_only_when_asked() -> None:
    def planned(*variables: str) -> str:
        done = subprocess.run(["make", "-n", "preprocess", *variables], capture_output=True, text=True, cwd=REPO_MANIFEST.parent)
        (line,) = [line for line in done.stdout.splitlines() if " preprocess " in line and "deflow-pipeline" in line]
        return line

    assert "--dataset" not in planned("CONFIG=pipelines/preprocess.yaml")  # the file's own dataset and split count
    assert "--dataset av2 --split train" in planned("CONFIG=pipelines/preprocess.yaml", "DATASET=av2", "SPLIT=train")
    assert "--dataset av2-sample --split val" in planned()
    assert "--set a=1 --set b.c=2" in planned("SET=a=1 b.c=2")


@pytest.mark.slow
def test_a_log_file_gets_progress_lines_not_a_bar(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(tmp_path), "--data-manifest", str(REPO_MANIFEST),
                           "preprocess", "--dataset", "av2-sample", "--split", "val", "--progress-every", "0"],
                          capture_output=True, text=True, cwd=REPO_MANIFEST.parent)  # stderr is a pipe, not a terminal
    assert done.returncode == 0, done.stderr
    (line,) = [line for line in done.stderr.splitlines() if line.startswith("[preprocess]")]
    assert "1/1 logs (100.0 %)" in line and "logs/s" in line and "elapsed 0:00:0" in line and "ETA 0:00:00" in line
    assert "\r" not in done.stderr
    quiet = subprocess.run([sys.executable, "-m", "deflow_pipeline", "--store", str(tmp_path), "--data-manifest", str(REPO_MANIFEST),
                            "preprocess", "--dataset", "av2-sample", "--split", "val", "--force", "--no-progress"],
                           capture_output=True, text=True, cwd=REPO_MANIFEST.parent)
    assert quiet.returncode == 0 and "[preprocess]" not in quiet.stderr


def test_progress_lines_come_at_the_interval_with_the_stages_figures() -> None:
    import io

    from deflow_pipeline.progress import Progress

    stream, now = io.StringIO(), [100.0]
    with Progress(10, "train", "step", "lines", interval_s=0.2, initial=4, stream=stream, clock=lambda: now[0]) as bar:
        now[0] += 0.1
        bar.update(1, loss=0.51234, lr=4e-4)  # too soon for a line
        now[0] += 0.15
        bar.update(1, loss=0.4)  # now one
        bar.update(1)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[train] 6/10 steps (60.0 %)") and "loss 0.4, lr 0.0004" in lines[0]
    assert lines[1].startswith("[train] 7/10 steps (70.0 %)") and "ETA 0:00:0" in lines[1]


def test_a_setting_whose_package_is_missing_fails_before_anything_is_written_or_queued(tmp_path: Path, monkeypatch) -> None:
    from deflow_pipeline.settings import extras

    monkeypatch.setattr(extras, "installed", lambda module: module not in {"wandb", "tensorboard", "rerun"})
    config = tmp_path / "cluster-like.yaml"
    config.write_text(yaml.safe_dump({"train": {"train_data": "demo/train", "tracking": {"tensorboard": True, "wandb": True}},
                                      "eval": {"data": "demo/val", "rerun": True}}))
    store = tmp_path / "store"
    base = ["--store", str(store), "--data-manifest", str(REPO_MANIFEST)]
    for command in (["train", "--config", str(config)], ["train", "--config", str(config), "--dry-run"],
                    ["submit", "train", "--config", str(config), "--dry-run"], ["pipeline", "--config", str(config)],
                    ["submit", "pipeline", "--config", str(config), "--dry-run"]):
        result = CliRunner().invoke(main, [*base, *command])
        assert result.exit_code == 2, (command, result.output)
        # every missing package at once, and the one command that installs them
        assert "tracking.tensorboard: true needs the tensorboard package" in result.output, command
        assert "tracking.wandb: true needs the wandb package" in result.output and "make extras EXTRAS=tracking" in result.output
    eval_run = CliRunner().invoke(main, [*base, "eval", "--config", str(config)])
    assert eval_run.exit_code == 2 and "rerun: true needs the rerun package (the 'viewer' extra)" in eval_run.output
    assert not [path for path in store.rglob("*") if path.is_dir() and path.name in {"train", "eval", "synth", "preprocess", "pipelines"}]


def test_every_set_example_of_every_help_is_a_key_its_stage_accepts() -> None:
    import re

    from deflow_pipeline.stages import STAGES

    bases = {"pseudolabel": REPO_MANIFEST.parent / "pipelines" / "seflow-demo.yaml"}
    checked = 0
    for name, entry in STAGES.items():
        if name == "synth":
            continue
        shown = run(name, "--help")
        assert shown.exit_code == 0, shown.output
        found = [example.rstrip(".") for example in re.findall(r"--set ([\w.]+=[^\s,);]+)", " ".join(shown.output.split()))]
        examples = [example for example in found if example != "KEY=VALUE" and not example.endswith("=")]  # "init_from=..."
        assert examples, f"{name} --help shows no --set example"
        for example in examples:
            entry.config_type.load(bases.get(name, REPO_MANIFEST.parent / "pipelines" / "demo.yaml"), {}, [example])  # refused: raises
            checked += 1
    assert checked >= 10


def test_another_tools_key_value_habit_is_answered_with_the_set_form_and_the_key_meant(tmp_path: Path) -> None:
    result = run("train", "--config", str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml"), "optimizer.lr=2e-4", "epochs=3")
    assert result.exit_code == 2
    assert "a setting is given as --set KEY=VALUE, e.g. --set learning_rate=2e-4" in result.output
    assert "--set epochs=3" in result.output and "unexpected extra argument" not in result.output


def test_eval_tells_every_wrong_reference_at_once(tmp_path: Path) -> None:
    result = run("--store", str(tmp_path / "store"), "--data-manifest", str(REPO_MANIFEST), "eval", "--data", "nosuch/val",
                 "--checkpoint", "0123456789abcdef", "--checkpoint", str(tmp_path / "no.pt"))
    assert result.exit_code == 2 and "eval: 3 problems" in result.output, result.output
    assert "dataset 'nosuch' is not declared" in result.output and "no train artifact with id 0123456789abcdef" in result.output
    assert "no.pt': no such file" in result.output


def test_a_run_is_named_by_its_pipeline_file_unless_it_says_otherwise_and_the_name_is_not_in_its_id(tmp_path: Path) -> None:
    from deflow_pipeline.references import run_name
    from deflow_pipeline.specs import TrainConfig

    (tmp_path / "ablation-gru2.yaml").write_text(yaml.safe_dump({"train": {"train_data": "demo/train", "model": {"gru_iterations": 2}}}))
    config = TrainConfig.load(tmp_path / "ablation-gru2.yaml")
    assert config.name == "ablation-gru2"
    assert TrainConfig.load(tmp_path / "ablation-gru2.yaml", settings=["name=GRU x2"]).name == "GRU x2"
    assert config.config_hash() == TrainConfig.load(tmp_path / "ablation-gru2.yaml", settings=["name=other"]).config_hash()
    (tmp_path / "artifact").mkdir()
    (tmp_path / "artifact" / "config.json").write_text(json.dumps({"train": config.to_dict(), "resolved": {}}))
    assert run_name(tmp_path / "artifact") == "ablation-gru2" and run_name(tmp_path / "nothing") is None


def test_every_command_that_reads_a_checked_input_has_the_flag_its_refusal_suggests() -> None:
    # references.checked_input refuses an incomplete input suggesting --allow-incomplete: every stage that reads one
    for command in ("pseudolabel", "train", "infer", "eval"):
        shown = run(command, "--help")
        assert "--allow-incomplete" in shown.output, command
