"""A researcher's second week: overrides on whole pipelines, sweeps, resuming a run by its id (issue 44, items 2-3)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import yaml
from click.testing import CliRunner
from conftest import REPO, REPO_MANIFEST, mini_workspace

from deflow_pipeline.cli import main
from deflow_pipeline.config import expand_sweep
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.pipeline import pipeline_steps, with_settings
from deflow_pipeline.specs import TrainConfig
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace


def run(*args: str):
    return CliRunner().invoke(main, list(args))


def test_a_sweep_is_a_run_per_value_and_a_comma_inside_a_value_is_its_own() -> None:
    assert expand_sweep(["learning_rate=1e-4,2e-4", "epochs=3"]) == [("learning_rate=1e-4", "epochs=3"), ("learning_rate=2e-4", "epochs=3")]
    assert expand_sweep(["a=1,2", "b=x,y"]) == [("a=1", "b=x"), ("a=1", "b=y"), ("a=2", "b=x"), ("a=2", "b=y")]
    for whole in ("model.point_cloud_range_m=[-32,-32,-3,32,32,3]", "model={decoder: gru, gru_iterations: 2}", "name='a, b'"):
        assert expand_sweep([whole]) == [(whole,)]
    try:
        expand_sweep(["learning_rate=1e-4,"])
    except ConfigError as error:
        assert "one of them is empty" in str(error)
    else:
        raise AssertionError("an empty value of a sweep was taken")


def test_a_pipelines_setting_names_its_section_and_the_files_own_references_follow_it(tmp_path: Path) -> None:
    """`pipeline --set` was refused (the infer and eval sections name the training by the file, so a setting would part
    them). Now the settings make a file of their own whose references to itself name it: one training, the set one."""
    workspace = Workspace.at(Store(tmp_path / "store"), REPO_MANIFEST)
    demo = REPO / "pipelines" / "demo.yaml"
    derived = with_settings(demo, ("train.learning_rate=1e-4", "eval.bev_pairs=1"), tmp_path / "derived")
    steps = pipeline_steps(derived, workspace)
    trains = [step for step in steps if step.stage == "train"]
    assert len(trains) == 1 and trains[0].config.learning_rate == 1e-4, [step.key for step in steps]
    assert trains[0].config.name == "demo learning_rate=1e-4"
    # the same run the stage command makes with the same --set: same id, same name
    direct = TrainConfig.load(demo, settings=["learning_rate=1e-4"])
    assert trains[0].config.identity() == direct.identity() and trains[0].config.name == direct.name
    (infer,) = [step for step in steps if step.stage == "infer" and step.key != "infer ego-motion"]
    (evaluation,) = [step for step in steps if step.stage == "eval"]
    assert infer.needs == ("preprocess demo/val", trains[0].key) and evaluation.config.bev_pairs == 1
    assert evaluation.config.runs == [str(derived)] and infer.config.checkpoint == str(derived)
    # the same settings make the same file; a section only the settings touch keeps the file's name for its run
    assert with_settings(demo, ("train.learning_rate=1e-4", "eval.bev_pairs=1"), tmp_path / "derived") == derived
    untouched = pipeline_steps(with_settings(demo, ("eval.bev_pairs=1",), tmp_path / "derived"), workspace)
    assert [step.config.name for step in untouched if step.stage == "train"] == ["demo"]
    # a bare key, a section the file lacks, a key the section lacks: refused, naming the file or the form
    for settings, expected in ((("learning_rate=1e-4",), "SECTION.KEY=VALUE"), (("pseudolabel.min_sweeps=3",), "has no 'pseudolabel'"),
                               (("train.learnin_rate=1e-4",), "did you mean learning_rate")):
        try:
            with_settings(demo, settings, tmp_path / "derived")
        except ConfigError as error:
            assert expected in str(error) and (expected != "did you mean learning_rate" or str(demo) in str(error)), str(error)
        else:
            raise AssertionError(f"{settings} was taken")


def test_pipeline_and_submit_pipeline_take_settings_and_sweep_a_chain_per_value(tmp_path: Path, own_tmpdir: Path) -> None:
    base = ["--store", str(tmp_path / "store"), "--data-manifest", str(REPO_MANIFEST)]
    dry = run(*base, "pipeline", "--config", "pipelines/demo.yaml", "--set", "train.learning_rate=1e-4,2e-4", "--dry-run")
    assert dry.exit_code == 0, dry.output
    headers = [line for line in dry.output.splitlines() if line.startswith("# pipelines/demo.yaml")]
    assert [header.split(": ")[0] for header in headers] == ["# pipelines/demo.yaml with train.learning_rate=1e-4",
                                                              "# pipelines/demo.yaml with train.learning_rate=2e-4"]
    assert dry.output.count("== train: after") == 2 and not (tmp_path / "store").exists()
    slurm = tmp_path / "slurm.yaml"
    slurm.write_text(yaml.safe_dump({"slurm": {stage: {"time": "00:10:00"} for stage in ("synth", "preprocess", "train", "infer", "eval")}}))
    queued = run(*base, "submit", "pipeline", "--config", "pipelines/demo.yaml", "--slurm-config", str(slurm),
                 "--set", "train.learning_rate=1e-4,2e-4", "--dry-run")
    assert queued.exit_code == 0, queued.output
    assert queued.output.count("  train: would submit") == 2, queued.output
    trains = [TrainConfig.load(Path(line.split()[1].rstrip(":"))) for line in queued.output.splitlines() if line.startswith("pipeline ")]
    assert sorted(config.learning_rate for config in trains) == [1e-4, 2e-4], queued.output
    assert not (tmp_path / "store").exists()
    # the file's own slurm section takes settings too; beside --slurm-config they would be lost: refused
    clash = run(*base, "submit", "pipeline", "--config", "pipelines/demo.yaml", "--slurm-config", str(slurm),
                "--set", "slurm.train.time=02:00:00", "--dry-run")
    assert clash.exit_code == 2 and "--set slurm.*" in clash.output, clash.output
    own = tmp_path / "own.yaml"
    own.write_text(yaml.safe_dump({**yaml.safe_load((REPO / "pipelines" / "demo.yaml").read_text()), "slurm": yaml.safe_load(slurm.read_text())["slurm"]}))
    timed = run(*base, "submit", "pipeline", "--config", str(own), "--set", "slurm.train.time=02:00:00", "--dry-run")
    assert timed.exit_code == 0, timed.output
    (train_script,) = [line.split("script: ")[1] for line in timed.output.splitlines() if "script: " in line and "-train.sbatch" in line]
    assert "#SBATCH --time=02:00:00" in Path(train_script).read_text()


def test_a_training_sweep_is_a_run_per_value_each_named_by_it_and_a_run_resumes_by_its_id(mini: Path) -> None:
    """`train --set learning_rate=1e-4,2e-4` trains one run per value in turn; `train --resume ID` goes on with the
    config the run recorded (its exact command line was needed), and refuses a change that would make another run."""
    workspace = mini_workspace(mini, "sweep-store")
    base = ["--store", str(workspace.store.root), "--data-manifest", str(mini / "data_manifest.yaml")]
    pipeline = str(mini / "pipeline.yaml")
    swept = run(*base, "train", "--config", pipeline, "--device", "cpu", "--set", "learning_rate=1e-4,2e-4", "--set", "max_steps=1")
    assert swept.exit_code == 0, swept.output
    assert "== train 1/2: learning_rate=1e-4 max_steps=1" in swept.output and "== train 2/2: learning_rate=2e-4 max_steps=1" in swept.output
    runs = {json.loads((path / "config.json").read_text())["train"]["name"]: path for path in (workspace.store.root / "train").iterdir()}
    assert set(runs) == {"pipeline learning_rate=1e-4 max_steps=1", "pipeline learning_rate=2e-4 max_steps=1"}
    first = runs["pipeline learning_rate=1e-4 max_steps=1"]
    again = run(*base, "train", "--resume", first.name[:6], "--device", "cpu", "--set", "tracking.run_name=again")
    assert again.exit_code == 0 and first.name in again.output and "already" in again.output, again.output
    dry = run(*base, "train", "--resume", first.name[:6], "--dry-run")
    assert f"# train artifact {first.name}" in dry.output and "(exists)" in dry.output, dry.output
    other = run(*base, "train", "--resume", first.name[:6], "--set", "learning_rate=3e-4")
    assert other.exit_code == 2 and "another run" in other.output and f"--init-from {first.name}:last" in other.output, other.output
    both = run(*base, "train", "--resume", first.name[:6], "--config", pipeline)
    assert both.exit_code == 2 and "one of them" in both.output
    record = run(*base, "train", "--config", str(first / "config.json"), "--dry-run")
    assert record.exit_code == 2 and "train --resume" in record.output, record.output


def test_listings_and_comparisons_name_evaluations_their_data_and_runs_by_full_ids(mini: Path, tmp_path: Path) -> None:
    """`artifacts` showed eval and infer rows without their data or runs, evaluations had no names, the report's runs
    table recorded the typed id start, `compare` repeated the baseline per evaluation and had no train column."""
    workspace = mini_workspace(mini, "sweep-store")
    base = ["--store", str(workspace.store.root), "--data-manifest", str(mini / "data_manifest.yaml")]
    if not (workspace.store.root / "train").is_dir():  # this test alone: the runs the sweep test trains
        assert run(*base, "train", "--config", str(mini / "pipeline.yaml"), "--device", "cpu", "--set", "learning_rate=1e-4,2e-4",
                   "--set", "max_steps=1").exit_code == 0
    trained = sorted(path.name for path in (workspace.store.root / "train").iterdir())
    evaluations = []
    for number, train_id in enumerate(trained):
        (tmp_path / f"ablation-{number}.yaml").write_text(yaml.safe_dump({"eval": {"data": "mini/val", "subset": "all", "bev_pairs": 0,
                                                                                    "runs": [train_id[:6]]}}))
        done = run(*base, "eval", "--config", str(tmp_path / f"ablation-{number}.yaml"), "--device", "cpu")
        assert done.exit_code == 0, done.output
        evaluations.append(done.output.split("eval artifact ")[1].split(":")[0])
        report = (workspace.store.root / "eval" / evaluations[-1] / "report.md").read_text()
        assert f"`{train_id}`" in report and f"`{train_id[:6]}`" not in report
    listing = run(*base, "artifacts")
    rows = {line.split()[1]: line for line in listing.output.splitlines()[1:]}
    assert all(" mini/val " in rows[eval_id] and "runs ego-motion, pipeline learning_rate=" in rows[eval_id] for eval_id in evaluations)
    assert [rows[eval_id].split()[2] for eval_id in evaluations] == ["ablation-0", "ablation-1"]
    assert all(" mini/val " in row for row in rows.values() if row.startswith("infer "))
    compared = run(*base, "compare", *(eval_id[:6] for eval_id in evaluations))
    table = [line for line in compared.output.splitlines() if line.startswith("| ")][1:]  # after the header
    assert sorted(line.split(" | ")[0] for line in table) == ["| ego-motion", "| pipeline learning_rate=1e-4 max_steps=1:best",
                                                              "| pipeline learning_rate=2e-4 max_steps=1:best"], compared.output
    assert all(f"| `{train_id}` |" in compared.output for train_id in trained)
    assert "ablation-0 `" in compared.output


def test_a_models_name_that_names_none_lists_them_and_an_empty_split_is_an_error(tmp_path: Path) -> None:
    for pipeline in ("demo.yaml", "deltaflow-demo.yaml"):
        refused = run("--store", str(tmp_path / "store"), "--data-manifest", str(REPO_MANIFEST), "train", "--config",
                      str(REPO / "pipelines" / pipeline), "--set", "model.name=flow4d", "--dry-run")
        assert refused.exit_code == 2 and "key 'model.name': 'flow4d' is none of the names it may have: 'deflow', 'deltaflow'" in refused.output
        assert "Input should be 'deflow'" not in refused.output and refused.output.count("\n") == 1, refused.output
    (tmp_path / "data" / "sensor" / "val").mkdir(parents=True)
    manifest = tmp_path / "manifest.yaml"
    manifest.write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"empty": {"kind": "av2-sensor", "root": "data", "splits": ["val"]}}}))
    empty = run("--store", str(tmp_path / "store"), "--data-manifest", str(manifest), "preprocess", "--dataset", "empty", "--split", "val")
    assert empty.exit_code == 2 and "holds no log" in empty.output and "0/0" not in empty.output, empty.output


# -- cluster plans that survive a real site (item 6) -------------------------------------------------------------


def test_a_training_is_planned_for_a_cluster_before_its_data_is_preprocessed(tmp_path: Path, own_tmpdir: Path) -> None:
    """`submit train --dry-run` was refused until AV2 train was preprocessed (hours). Now the script is written: the
    job resolves its artifact when it starts. The 4-GPU DeltaFlow file is the authors' recipe at 4 x 5 windows; the
    node-local copy is quoted and guarded, srun passes the CPUs on; a real submission still needs the data."""
    from deflow_pipeline.slurm import SlurmConfig

    base = ["--store", str(tmp_path / "store"), "--data-manifest", str(REPO_MANIFEST)]
    four = REPO / "pipelines" / "deltaflow-4gpu.yaml"
    dry = run(*base, "submit", "train", "--config", str(four), "--dry-run")
    assert dry.exit_code == 0 and "its id is known once its inputs are made" in dry.output, dry.output
    script = Path(dry.output.split("script: ")[1].split()[0]).read_text()
    assert "#SBATCH --gpus-per-node=4" in script and "#SBATCH --ntasks-per-node=4" in script
    assert "srun --wait=120 --cpus-per-task=8 " in script and '--stage-data "$TMPDIR"' in script
    (guard,) = [line for line in script.splitlines() if line.startswith(": ")]
    unset = subprocess.run(["env", "-u", "TMPDIR", "bash", "-c", f"set -u; {guard}; echo reached"], capture_output=True, text=True)
    assert unset.returncode != 0 and "TMPDIR: is not set on this node" in unset.stderr and "reached" not in unset.stdout
    assert subprocess.run(["bash", "-c", f"set -u; TMPDIR=/tmp; {guard}"]).returncode == 0
    assert not (tmp_path / "store").exists()
    real = run(*base, "submit", "train", "--config", str(four))
    assert real.exit_code == 2 and "does not exist: run `deflow-pipeline preprocess --dataset av2 --split train` first" in real.output
    # the recipe is deltaflow.yaml's but for the windows per GPU: the same 20 a step, the same clip on the mean loss
    ours, theirs = TrainConfig.load(four), TrainConfig.load(REPO / "pipelines" / "deltaflow.yaml")
    differing = {key for key in ours.identity().keys() | theirs.identity().keys() if ours.identity().get(key) != theirs.identity().get(key)}
    assert differing == {"batch_size_per_device", "grad_clip_norm", "grad_clip_sum_norm"}, differing
    assert ours.clip_norm_of_mean == theirs.clip_norm_of_mean == 2.5 and ours.effective_batch_size == 20
    assert ours.accumulation_for(SlurmConfig.from_file(four).ranks()) == 1


def test_slurm_defaults_come_under_each_stages_own_section(tmp_path: Path) -> None:
    from deflow_pipeline.slurm import STAGE_RESOURCES, SlurmConfig

    slurm = SlurmConfig.build({"defaults": {"partition": "gpu", "account": "lab", "setup": ["module load cuda"]},
                               "train": {"setup": ["echo train"], "time": "01:00:00"}, "eval": {"partition": "cpu"}}, "test")
    assert slurm.train.partition == "gpu" and slurm.train.account == "lab" and slurm.train.setup == ["module load cuda", "echo train"]
    assert slurm.eval.partition == "cpu" and slurm.eval.account == "lab" and slurm.preprocess.setup == ["module load cuda"]
    assert slurm.preprocess.shards == STAGE_RESOURCES["preprocess"]["shards"] and slurm.train.gpus_per_node == 1  # built-ins kept
    assert SlurmConfig.build({}, "test").preprocess.partition is None
    try:
        SlurmConfig.build({"stage_data_to": '/scratch/"x"'}, "test")
    except ConfigError as error:
        assert "stage_data_to" in str(error)
    else:
        raise AssertionError("a quote in stage_data_to was taken")


def test_staging_refuses_a_node_disk_without_room_before_copying(pairs: tuple[Workspace, Path], tmp_path: Path, monkeypatch) -> None:
    import shutil

    from deflow_pipeline.errors import PipelineError
    from deflow_pipeline.store import stage_artifact

    _, artifact = pairs
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda path: real(path)._replace(free=1 << 20))
    try:
        stage_artifact(artifact, tmp_path / "node")
    except PipelineError as error:
        assert "GiB free" in str(error) and str(artifact) in str(error)
    else:
        raise AssertionError("staged onto a disk without room")
    assert not list((tmp_path / "node").rglob("*.h5"))
    monkeypatch.setattr(shutil, "disk_usage", real)
    assert (stage_artifact(artifact, tmp_path / "node") / "manifest.json").is_file()


def test_make_passes_dry_run_and_sweeps_to_either_backend_and_says_a_stopped_training_resumes(tmp_path: Path) -> None:
    for backend in ("local", "slurm"):
        shown = subprocess.run(["make", "-n", "train", f"BACKEND={backend}", "DRY_RUN=1", "SET=learning_rate=1e-4,2e-4"],
                               capture_output=True, text=True, cwd=REPO)
        assert "--set learning_rate=1e-4,2e-4 --dry-run" in shown.stdout, shown.stdout
    piped = subprocess.run(["make", "-n", "pipeline", "SET=train.epochs=3"], capture_output=True, text=True, cwd=REPO)
    assert "pipeline --config pipelines/demo.yaml --jobs 1 --set train.epochs=3" in piped.stdout
    stopped = subprocess.run(["make", "-o", ".venv/.installed", "train", "CLI=sh -c 'exit 75' sh"], capture_output=True, text=True, cwd=REPO)
    assert stopped.returncode != 0 and "stopped with a checkpoint saved (exit 75); run the same make command again" in stopped.stdout


def test_a_window_longer_than_every_log_says_how_long_the_logs_are(mini: Path) -> None:
    """Issue 45, item 16: DeltaFlow on logs shorter than its window said "train data has no pairs"."""
    workspace = mini_workspace(mini, "short-logs")
    config = mini / "deltaflow-short.yaml"
    config.write_text(yaml.safe_dump({"train": {"train_data": "mini/train", "val_data": None, "epochs": 1, "effective_batch_size": 1,
                                                "batch_size_per_device": 1,
                                                "model": yaml.safe_load((REPO / "pipelines" / "deltaflow-demo.yaml").read_text())["train"]["model"]}}))
    refused = run("--store", str(workspace.store.root), "--data-manifest", str(mini / "data_manifest.yaml"), "train", "--config",
                  str(config), "--device", "cpu")
    assert "train data has no window of 5 frames: the longest log has 4 sweeps" in refused.output, refused.output
