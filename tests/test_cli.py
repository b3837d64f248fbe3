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

# What these tests start (dry runs that leave their scripts for the reader, torchrun's log folders) stays in each test's own folder.
pytestmark = pytest.mark.usefixtures("own_tmpdir")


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
    assert header.split() == ["STAGE", "ID", "NAME", "STATUS", "SIZE", "CREATED", "INPUT", "DETAILS"]
    assert row.split()[0] == "preprocess" and row.split()[3] == "complete" and row.split()[-2:] == ["av2-sample/val", "-"]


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
                                      "slurm": {stage: {"time": "01:00:00"} for stage in ("preprocess", "train", "infer", "eval")}}))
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


@pytest.mark.parametrize("habit", ["optimizer.lr=2e-4", "lr=2e-4", "epochs=3", "+max_epoch=3", "max_epochs=3", "num_workers=2",
                                   "voxel_size=0.5", "seed_everything=7", "batch_size=2", "gpus=4", "no_such_thing=1"])
def test_another_tools_habit_is_answered_with_what_the_command_accepts(excerpt_store: Path, habit: str) -> None:
    """Once `num_workers=4` and `gpus=4` were answered with --set num_workers/--set gpus (then refused), `+max_epoch=3`
    with max_steps. Every suggestion is fed back here: the command takes it."""
    import re

    store = str(excerpt_store)
    demo = str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml")
    result = run("--store", store, "train", "--config", demo, habit)
    assert result.exit_code == 2 and "unexpected extra argument" not in result.output, result.output
    settings = [found for found in re.findall(r"--set (\S+)", result.output) if found != "KEY=VALUE:"]
    flag = re.search(r"the flag (--\S+ \S+)", result.output)
    if habit.startswith(("gpus", "no_such")):
        assert not settings and flag is None
        assert "torchrun --nproc_per_node" in result.output or "--dry-run prints them all" in result.output
        return
    assert len(settings) + (flag is not None) == 1, result.output
    given = ["--set", settings[0]] if settings else flag[1].split()  # type: ignore[index]
    again = run("--store", store, "--data-manifest", str(REPO_MANIFEST), "train", "--config", demo, "--set", "train_data=av2-sample/val",
                "--set", "val_data=null", *given, "--dry-run")
    assert again.exit_code == 0, (given, again.output)
    if settings:  # the value reached the key meant
        resolved = yaml.safe_load(again.output.split("\n# ")[0])["train"]
        key, _, value = settings[0].partition("=")
        for part in key.split("."):
            resolved = resolved[part]
        assert float(resolved) == float(habit.rpartition("=")[2]) == float(value)


def test_a_run_option_habit_is_answered_with_the_flag_that_command_has() -> None:
    preprocess = run("preprocess", "--dataset", "av2-sample", "--split", "val", "num_workers=4")
    assert preprocess.exit_code == 2 and "here that is the flag --jobs 4" in preprocess.output
    evaluation = run("eval", "--data", "av2-sample/val", "batch_size=4")
    assert evaluation.exit_code == 2 and "here that is the flag --batch-size 4" in evaluation.output


def test_a_wrong_key_given_with_set_gets_the_key_meant_and_a_section_check_one_line(tmp_path: Path) -> None:
    """`--set lr` got no suggestion (a bare lr= did); a bad effective batch printed the whole config; a bad best_metric
    Python's enum reprs."""
    demo = str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml")
    lr = run("train", "--config", demo, "--set", "lr=2e-4", "--dry-run")
    assert lr.exit_code == 2 and "key 'lr': unknown key (did you mean learning_rate?)" in lr.output
    batch = run("train", "--config", demo, "--set", "effective_batch_size=5", "--dry-run")
    assert batch.exit_code == 2 and batch.output.count("\n") == 1 and "train_data" not in batch.output, batch.output
    assert "effective_batch_size 5 is not a multiple of batch_size_per_device 2" in batch.output
    metric = run("train", "--config", demo, "--set", "best_metric=epe", "--dry-run")
    assert metric.exit_code == 2 and "<MetricName" not in metric.output
    assert "Input should be 'Bucketed Mean Dynamic Normalized EPE', 'EPE 3-Way Average' or 'Dynamic IoU'" in metric.output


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


def _stage_command(target: str, backend: str, *variables: str) -> list[str]:
    """The deflow-pipeline command ``make -n TARGET`` would run, from the stage name on (a submission's
    ``submit --slurm-config FILE`` taken off), and the options only a local run takes (--jobs, --shard)."""
    done = subprocess.run(["make", "-n", target, f"BACKEND={backend}", *variables], capture_output=True, text=True,
                          cwd=REPO_MANIFEST.parent)
    assert done.returncode == 0, done.stderr
    (line,) = [line for line in done.stdout.splitlines() if "deflow-pipeline" in line and f" {target} " in f"{line} "]
    words = line.split()
    words = words[words.index(target):]
    if backend == "slurm":
        head = line.split()[: line.split().index(target)]
        assert head[-3:] == ["submit", "--slurm-config", "pipelines/cluster.yaml"], head
        return words
    here = []
    while words:
        word = words.pop(0)
        if word in ("--jobs", "--shard"):
            words.pop(0)
            continue
        here.append(word)
    return here


@pytest.mark.parametrize(("target", "variables"), [
    ("train", ('SET=learning_rate=2e-4 epochs=3', "CONFIG=pipelines/demo.yaml")),
    ("eval", ("SET=subset=all", "DATA=demo/val", "CHECKPOINT=ego-motion")),
    ("infer", ("SET=batch_size=4", "DATA=demo/val")),
    ("preprocess", ("SET=workers=2", "DATASET=demo", "SPLIT=train")),
    ("pseudolabel", ("SET=min_sweeps=3", "DATASET=demo")),
    ("pipeline", ("CONFIG=pipelines/demo.yaml",)),
])
def test_what_make_queues_on_slurm_is_what_it_runs_here(target: str, variables: tuple[str, ...]) -> None:
    """`make X BACKEND=slurm` once dropped every SET= override: the job ran the defaults. Both backends now pass the
    same stage arguments; only how it runs differs (here: --jobs/--shard; there: the slurm section)."""
    here, queued = _stage_command(target, "local", *variables), _stage_command(target, "slurm", *variables)
    assert here == queued
    settings = [value for variable in variables if variable.startswith("SET=") for value in variable[4:].split()]
    assert [here[k + 1] for k, word in enumerate(here) if word == "--set"] == settings


def test_an_id_is_taken_by_its_first_digits_where_it_is_unique(tmp_path: Path) -> None:
    """Ids had to be typed in full (16 hex digits); now, as git takes a commit's, any unique start of 4 or more."""
    import shutil

    store = tmp_path / "store"
    base = ["--store", str(store), "--data-manifest", str(REPO_MANIFEST)]
    assert run(*base, "preprocess", "--dataset", "av2-sample", "--split", "val").exit_code == 0
    (data_id,) = [path.name for path in (store / "preprocess").iterdir()]
    by_name = run(*base, "eval", "--data", "av2-sample/val", "--subset", "all", "--set", "bev_pairs=0")
    by_prefix = run(*base, "eval", "--data", data_id[:6], "--subset", "all", "--set", "bev_pairs=0")
    assert by_name.exit_code == 0 and by_prefix.exit_code == 0, by_prefix.output
    (eval_id,) = [path.name for path in (store / "eval").iterdir()]  # the same artifact
    assert f"eval artifact {eval_id}" in by_prefix.output
    compared = run(*base, "compare", eval_id[:5])
    assert compared.exit_code == 0 and "ego-motion" in compared.output
    status = run(*base, "status", "--no-slurm", data_id[:4])
    assert status.exit_code == 0 and data_id in status.output and eval_id not in status.output
    # Two ids with that start: refused, naming both.
    twin = store / "preprocess" / (data_id[:4] + "0" * 12 if data_id[4:] != "0" * 12 else data_id[:4] + "1" * 12)
    shutil.copytree(store / "preprocess" / data_id, twin)
    ambiguous = run(*base, "eval", "--data", data_id[:4], "--subset", "all")
    assert ambiguous.exit_code == 2 and f"preprocess id {data_id[:4]} is ambiguous" in ambiguous.output
    assert data_id in ambiguous.output and twin.name in ambiguous.output
    # One rule everywhere (`status a` listed every match, `curves cc7` refused 3 digits): 4 or more, ambiguous refused.
    listed = run(*base, "status", "--no-slurm", data_id[:4])
    assert listed.exit_code == 2 and f"artifact id {data_id[:4]} is ambiguous" in listed.output and twin.name in listed.output
    for command in (["status", "--no-slurm"], ["verify"], ["compare"], ["curves"], ["view"]):
        short = run(*base, *command, eval_id[:3])
        assert short.exit_code == 2 and "4 or more of its first" in short.output, (command, short.output)
    assert run(*base, "status", "--no-slurm", eval_id[:4]).exit_code == 0
    unknown = run(*base, "status", "--no-slurm", eval_id, "0123abcd")  # an unknown id beside a known one: said, not skipped
    assert unknown.exit_code == 2 and "no artifact with id 0123abcd" in unknown.output, unknown.output


def test_a_run_is_named_by_its_pipeline_file_and_what_changed_it(excerpt_store: Path) -> None:
    """Six runs once all listed as `demo`: the name now carries each --set and the checkpoint fine-tuned from."""
    from deflow_pipeline.config import run_label

    demo = str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml")
    dry = run("--store", str(excerpt_store), "--data-manifest", str(REPO_MANIFEST), "train", "--config", demo,
              "--set", "train_data=av2-sample/val", "--set", "val_data=null", "--set", "learning_rate=2e-4", "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert yaml.safe_load(dry.output.split("\n# ")[0])["train"]["name"] == "demo train_data=av2-sample/val val_data=null learning_rate=2e-4"
    assert run_label("demo", [], "0125651c9d3e4f5a:last") == "demo from 0125651c:last"
    assert run_label("demo", ["epochs=3", "name=x"], "/data/ours.pt") == "demo epochs=3 from ours.pt"
    named = run("--store", str(excerpt_store), "train", "--config", demo, "--set", "name=mine", "--set", "train_data=av2-sample/val",
                "--set", "val_data=null", "--dry-run")
    assert yaml.safe_load(named.output.split("\n# ")[0])["train"]["name"] == "mine"  # a name given is kept


def test_a_generated_name_never_refuses_a_run_and_lists_what_changed_the_id(excerpt_store: Path) -> None:
    """Round four: five --set (or two and --wandb --tensorboard) ended in 'name: at most 80 characters'; --max-steps
    was missing from the name and tracking.* was in it."""
    from deflow_pipeline.config import NAME_LIMIT
    from deflow_pipeline.settings.extras import installed

    demo = str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml")
    base = ("--store", str(excerpt_store), "--data-manifest", str(REPO_MANIFEST), "train", "--config", demo)

    def name_of(*arguments: str) -> str:
        dry = run(*base, *arguments, "--dry-run")
        assert dry.exit_code == 0, dry.output
        return str(yaml.safe_load(dry.output.split("\n# ")[0])["train"]["name"])

    five = name_of("--set", "train_data=av2-sample/val", "--set", "val_data=null", "--set", "max_steps=1",
                   "--set", "effective_batch_size=1", "--set", "batch_size_per_device=1")
    assert len(five) <= NAME_LIMIT and five.startswith("demo train_data=av2-sample/val val_data=null") and five.endswith(" more"), five
    tracked = name_of("--set", "train_data=av2-sample/val", "--set", "val_data=null", "--set", "tracking.run_name=r1", "--max-steps", "3")
    assert tracked == "demo max_steps=3 train_data=av2-sample/val val_data=null", tracked  # what made the id, nothing else
    if installed("wandb") and installed("tensorboard"):  # the 'tracking' extra: the flags' settings are refused without it
        flagged = name_of("--set", "train_data=av2-sample/val", "--set", "val_data=null", "--wandb", "--tensorboard", "--max-steps", "3")
        assert flagged == tracked, flagged
    # a setting to the file's own value changes no id, and a key set twice shows its last value once
    same = name_of("--set", "train_data=av2-sample/val", "--set", "val_data=null", "--set", "learning_rate=1e-3",
                   "--set", "learning_rate=2e-4", "--set", f"epochs={yaml.safe_load(Path(demo).read_text())['train']['epochs']}")
    assert same == "demo train_data=av2-sample/val val_data=null learning_rate=2e-4", same
    # a name written by hand past the limit is still refused, naming the key
    long = run(*base, "--set", "name=" + "x" * (NAME_LIMIT + 1), "--set", "train_data=av2-sample/val", "--set", "val_data=null", "--dry-run")
    assert long.exit_code == 2 and "'name'" in long.output and "80 characters" in long.output, long.output


def test_pipeline_dry_run_lists_its_steps_and_writes_nothing(tmp_path: Path) -> None:
    store = tmp_path / "store"
    demo = str(REPO_MANIFEST.parent / "pipelines" / "demo.yaml")
    dry = run("--store", str(store), "--data-manifest", str(REPO_MANIFEST), "pipeline", "--config", demo, "--dry-run")
    assert dry.exit_code == 0, dry.output
    lines = dry.output.strip().splitlines()
    assert lines[0].startswith("== synth demo: synth artifact ") and lines[0].endswith("(not made yet)")
    assert lines[1] == "== preprocess demo/train: after synth demo (its id is known once they are made)"
    assert lines[-1] == "# dry run, nothing done" and len(lines) == 8 and not store.exists()


def test_a_stage_that_does_not_exist_and_an_unwritable_csv_are_errors_not_silence(tmp_path: Path) -> None:
    """`artifacts --stage bogus` said "no artifacts" and `verify --stage bogus` exited 0; `compare --csv
    /dev/null/x.csv` ended in FileExistsError."""
    for command in ("artifacts", "verify", "status"):
        result = run("--store", str(tmp_path / "store"), command, "--stage", "bogus")
        assert result.exit_code == 2 and "'bogus' is not one of" in result.output, (command, result.output)
    store = tmp_path / "store"
    base = ["--store", str(store), "--data-manifest", str(REPO_MANIFEST)]
    assert run(*base, "preprocess", "--dataset", "av2-sample", "--split", "val").exit_code == 0
    assert run(*base, "eval", "--data", "av2-sample/val", "--subset", "all", "--set", "bev_pairs=0").exit_code == 0
    (eval_id,) = [path.name for path in (store / "eval").iterdir()]
    written = run(*base, "compare", eval_id, "--csv", "/dev/null/x.csv")
    assert written.exit_code == 2 and written.output.startswith("error: --csv /dev/null/x.csv: cannot write there"), written.output


def test_an_id_never_leads_out_of_the_store(tmp_path: Path) -> None:
    """Round three: `view ../../s1/eval/<id>` wrote into another store and `compare` read any path."""
    stores = {name: tmp_path / name for name in ("mine", "other")}
    base = {name: ["--store", str(path), "--data-manifest", str(REPO_MANIFEST)] for name, path in stores.items()}
    assert run(*base["other"], "preprocess", "--dataset", "av2-sample", "--split", "val").exit_code == 0
    assert run(*base["other"], "eval", "--data", "av2-sample/val", "--subset", "all", "--set", "bev_pairs=0").exit_code == 0
    (eval_id,) = [path.name for path in (stores["other"] / "eval").iterdir()]
    before = sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*"))
    escape = f"../../other/eval/{eval_id}"
    for command in (["view", escape, "--pair", "0"], ["compare", escape], ["curves", escape]):
        result = run(*base["mine"], *command)
        assert result.exit_code == 2 and "not an artifact id" in result.output, (command, result.output)
    assert sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*")) == before
