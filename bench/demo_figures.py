"""The README's demo table: what `make demo` gives, measured over the CPU matrix, and CI's check of it.

A trained model's figures move with the processor's kernels and the thread count (bench/cpu_matrix.py). So the
table is never typed in: ``measure`` runs the demo's data stages once, then its training and its two evaluations
under each demo setting (:func:`demo_settings`, each in a store that shares those data) and writes every figure
to docs/demo-figures.json; ``time`` runs ``make demo`` from a fresh store (the README's demo time, with the
machine's load around it), checks that its figures are the reference setting's, and writes the table, with its
tolerances, into README.md. ``check`` reads the figures of a store that ``make demo`` filled and exits 1 when one
falls outside the README's tolerance (CI runs it).

    python bench/demo_figures.py measure [--folder bench-data/demo-figures]   # the figures, every demo setting
    python bench/demo_figures.py time                                       # make demo timed; README's table
    python bench/demo_figures.py write                                      # README's table from the JSON again
    python bench/demo_figures.py check --store artifacts                    # after make demo

``measure --settings`` on another kind of CPU adds that machine's settings to the record (its reference stays) and
notes where they were measured: the tolerance then covers a plain run on either kind.

A figure's tolerance is ``MARGIN`` times the largest distance of any setting's value from the reference setting's
(the first: what a plain run on the measuring machine gets), and never less than the table's last printed digit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from cpu_matrix import CpuSetting, machine, matrix, plain_environment

REPO = Path(__file__).resolve().parents[1]
FIGURES_JSON = REPO / "docs" / "demo-figures.json"
README = REPO / "README.md"
DEMO = REPO / "pipelines" / "demo.yaml"
MARGIN = 2.0

#: The table's columns: av2's metric name, its heading, the digits printed.
METRICS = (("EPE 3-Way Average", "EPE 3-way", 4), ("EPE/Foreground/Dynamic", "EPE FD", 4), ("EPE/Foreground/Static", "EPE FS", 4),
           ("EPE/Background/Static", "EPE BS", 4), ("Dynamic IoU", "Dynamic IoU", 3),
           ("Bucketed mean dynamic normalized EPE", "bucketed mean dynamic norm. EPE", 3))  # fmt: skip
#: The table's rows: (evaluation, run) → how the README names it.
ROWS = ((("demo_val", "ego-motion"), "ego-motion baseline, 24 demo val pairs"), (("demo_val", "model"), "demo DeFlow, 24 demo val pairs"),
        (("excerpt", "ego-motion"), "ego-motion baseline, the real excerpt pair"), (("excerpt", "model"), "demo DeFlow, the real excerpt pair"))  # fmt: skip
BEGIN, END = "<!-- demo-figures: begin (written by bench/demo_figures.py from docs/demo-figures.json) -->", "<!-- demo-figures: end -->"


def _cli(store: Path, *arguments: str, env: dict[str, str] | None = None) -> None:
    command = [sys.executable, "-m", "deflow_pipeline", "--store", str(store), *arguments]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed (exit {done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-3000:]}")


def evaluations() -> dict[str, list[str]]:
    """The demo's two evaluations, as `make demo` runs them (the Makefile's demo target)."""
    return {"demo_val": ["eval", "--config", "pipelines/demo.yaml"],
            "excerpt": ["eval", "--data", "av2-sample/val", "--subset", "all", "--checkpoint", "pipelines/demo.yaml"]}


def figures(store: Path) -> dict[str, dict[str, dict[str, float]]]:
    """Every figure of the table from a store the demo filled: evaluation → run (ego-motion, model) → metric."""
    from deflow_pipeline.stages import artifact_spec
    from deflow_pipeline.stages.eval import EvalConfig
    from deflow_pipeline.store import Store
    from deflow_pipeline.workspace import Workspace

    os.chdir(REPO)  # the evaluations name pipelines/demo.yaml relative to the checkout, as `make demo` does
    workspace = Workspace.at(Store(store), REPO / "data_manifest.yaml")
    configs = {"demo_val": EvalConfig.load(DEMO),
               "excerpt": EvalConfig.load(None, {"data": "av2-sample/val", "subset": "all", "runs": ["pipelines/demo.yaml"]})}
    found: dict[str, dict[str, dict[str, float]]] = {}
    for name, config in configs.items():
        spec = artifact_spec("eval", config, workspace)
        manifest = workspace.store.manifest("eval", spec.artifact_id)
        if manifest is None or manifest.status != "complete":
            raise SystemExit(f"{store}: the demo's eval artifact {spec.artifact_id} ({name}) is not complete; run make demo first")
        summary = json.loads((workspace.store.root / "eval" / spec.artifact_id / "metrics.json").read_text())
        runs = {("ego-motion" if run["name"] == "ego-motion" else "model"): run for run in summary["runs"]}
        found[name] = {key: {metric: _official(run, metric) for metric, _, _ in METRICS} for key, run in runs.items()}
    return found


def _official(run: dict[str, Any], metric: str) -> float:
    if metric.startswith("Bucketed"):
        return float(run["bucketed"]["mean_dynamic_normalized_epe"])
    return float(run["official"][metric])


def tolerances(record: dict[str, Any]) -> dict[str, dict[str, dict[str, float]]]:
    """MARGIN × each figure's largest distance from the reference over the matrix, at least its last digit."""
    settings = record["settings"]
    reference = settings[record["reference"]]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for (evaluation, run), _ in ROWS:
        for metric, _, digits in METRICS:
            values = [s[evaluation][run][metric] for s in settings.values()]
            centre = reference[evaluation][run][metric]
            spread = max((abs(v - centre) for v in values if math.isfinite(v)), default=0.0)
            out.setdefault(evaluation, {}).setdefault(run, {})[metric] = max(MARGIN * spread, 10.0**-digits)
    return out


def outside(found: dict[str, dict[str, dict[str, float]]], record: dict[str, Any]) -> list[str]:
    """The figures of ``found`` outside the reference ± tolerance, one line each (NaN only where the reference is)."""
    reference, tolerance = record["settings"][record["reference"]], tolerances(record)
    lines = []
    for (evaluation, run), label in ROWS:
        for metric, heading, digits in METRICS:
            value, centre, allowed = found[evaluation][run][metric], reference[evaluation][run][metric], tolerance[evaluation][run][metric]
            if math.isnan(centre) and math.isnan(value):
                continue
            if not abs(value - centre) <= allowed:
                lines.append(f"{label}: {heading} {value:.{digits}f}, the README says {centre:.{digits}f} ± {allowed:.{digits}f}")
    return lines


def table(record: dict[str, Any]) -> str:
    """The README's block: the reference figures ± their tolerance, how and where they were measured."""
    reference, tolerance = record["settings"][record["reference"]], tolerances(record)
    lines = [BEGIN, "", "| run | " + " | ".join(heading for _, heading, _ in METRICS) + " |", "|---" * (len(METRICS) + 1) + "|"]
    for (evaluation, run), label in ROWS:
        cells = []
        for metric, _, digits in METRICS:
            value, allowed = reference[evaluation][run][metric], tolerance[evaluation][run][metric]
            cells.append("–" if math.isnan(value) else f"{value:.{digits}f}" + (f" ± {allowed:.{digits}f}" if allowed > 10.0**-digits else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if "make_demo_seconds" in record:
        minutes, seconds = divmod(round(record["make_demo_seconds"]), 60)
        where = f" on {record['timed_on']}" if "timed_on" in record else ""
        timed = (f"`make demo` from a fresh store took {minutes} min {seconds:02d} s{where} (`python bench/demo_figures.py time`; "
                 f"1-minute load average {record['load_before']:.1f} before, {record['load_after']:.1f} after: {_load_note(record)})")
    else:
        timed = "`make demo` not timed yet (`python bench/demo_figures.py time`)"
    added = record.get("added", {})  # settings measured later, on another kind of CPU: name → where and when
    axes = ", ".join(f"`{name}`" for name in record["settings"] if name != record["reference"] and name not in added)
    later = "".join(f"; and measured on {where} ({', '.join(f'`{name}`' for name, w in added.items() if w == where)})"
                    for where in dict.fromkeys(added.values()))
    lines += ["", f"Measured by `python bench/demo_figures.py measure` on {record['machine']}, {record['date']}; {timed}. The figures are the plain run's "
              f"(`{record['reference']}`); ± is {MARGIN:g} × the largest distance from them of the other settings: each one axis of "
              f"the CPU matrix changed ({axes}; [docs/robustness.md](docs/robustness.md#the-cpu-matrix-issue-41)){later}. "
              "A figure without ± is the same under every setting. CI runs `make demo` and fails when a figure falls outside.",
              "", END]
    return "\n".join(lines)


def _load_note(record: dict[str, Any]) -> str:
    """What the load says: the last minute's average at the end is the demo's own (its 2 threads) unless more ran."""
    return "nothing else ran" if record["load_after"] < 2.5 else "other work shared the 2 cores"


def write_readme(record: dict[str, Any]) -> None:
    text = README.read_text()
    block = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.DOTALL)
    if not block.search(text):
        raise SystemExit(f"{README}: no demo-figures block ({BEGIN} … {END}) to write")
    README.write_text(block.sub(lambda _: table(record), text))


def readme_block() -> str:
    found = re.search(re.escape(BEGIN) + r".*?" + re.escape(END), README.read_text(), re.DOTALL)
    return found.group(0) if found else ""


def demo_settings() -> list[CpuSetting]:
    """The reference setting and, from it, each axis of the CPU matrix changed alone: the threads, ATen's kernels,
    oneDNN's. A demo training takes minutes, so the demo samples the matrix one axis at a time (bench/cpu_matrix.py
    runs the short training-outcome tests over the whole product)."""
    settings = matrix()
    reference = settings[0]
    others = [s for s in settings[1:] if [s.kernels != reference.kernels, s.onednn != reference.onednn, s.threads != reference.threads].count(True) == 1]
    return [reference, *others]


def _data_store(folder: Path) -> Path:
    """The demo's data stages, once, as `make demo` runs them (reused when complete)."""
    base = folder / "data"
    for arguments in (["synth", "--dataset", "demo", "--jobs", "2"], ["preprocess", "--dataset", "demo", "--split", "train", "--jobs", "2"],
                      ["preprocess", "--dataset", "demo", "--split", "val", "--jobs", "2"],
                      ["preprocess", "--dataset", "av2-sample", "--split", "val"]):
        _cli(base, *arguments)
    return base


def _run_setting(setting: CpuSetting, base: Path, folder: Path) -> dict[str, Any]:
    """The demo's training and evaluations under ``setting``, in a store sharing ``base``'s data."""
    store = folder / setting.name.replace("/", "_")
    (store / "preprocess").mkdir(parents=True, exist_ok=True)  # a store a killed measurement left is resumed
    for path in (base / "preprocess").iterdir():
        if not (store / "preprocess" / path.name).exists():
            (store / "preprocess" / path.name).symlink_to(path.resolve())
    if not (store / "synth").exists():
        (store / "synth").symlink_to((base / "synth").resolve())
    env = setting.environment()
    _cli(store, "train", "--config", "pipelines/demo.yaml", env=env)
    for arguments in evaluations().values():
        _cli(store, *arguments, env=env)
    return figures(store)


def measure(folder: Path, parallel: int, only: list[str] | None = None) -> dict[str, Any]:
    """Every figure under each demo setting (the first is the reference), or under those of ``only``."""
    settings = [s for s in demo_settings() if only is None or s.name in only]
    base = _data_store(folder)
    results: dict[str, Any] = {}
    with ThreadPoolExecutor(parallel) as pool:
        for setting, found in zip(settings, pool.map(lambda s: _run_setting(s, base, folder), settings)):
            results[setting.name] = found
            print(f"{setting.name}: done", flush=True)
    return {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "reference": settings[0].name, "settings": results}


def time_demo(folder: Path) -> dict[str, Any]:
    """`make demo` from a fresh store, as a user runs it: its wall time and the machine's load around it. Its figures
    must be the reference setting's (a plain run here is that setting)."""
    store = folder / "timed"
    shutil.rmtree(store, ignore_errors=True)
    plain = plain_environment()
    load_before = os.getloadavg()[0]
    started = time.monotonic()
    done = subprocess.run(["make", "demo", f"STORE={store}"], cwd=REPO, env=plain, capture_output=True, text=True)
    seconds = time.monotonic() - started
    load_after = os.getloadavg()[0]
    if done.returncode != 0:
        raise SystemExit(f"make demo failed (exit {done.returncode}):\n{done.stdout[-3000:]}{done.stderr[-3000:]}")
    return {"make_demo_seconds": seconds, "load_before": load_before, "load_after": load_after, "timed_figures": figures(store),
            "timed_on": f"{machine()} whose plain run is `{demo_settings()[0].name}`, {time.strftime('%Y-%m-%d')}"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=["measure", "time", "write", "check"])
    parser.add_argument("--folder", type=Path, default=REPO / "bench-data" / "demo-figures", help="measure: where the stores go")
    parser.add_argument("--parallel", type=int, default=2, help="measure: settings trained at a time (results do not depend on it)")
    parser.add_argument("--store", type=Path, default=REPO / "artifacts", help="check: the store make demo filled")
    parser.add_argument("--settings", help="measure: only these settings (comma-separated names; the reference first)")
    args = parser.parse_args()
    if args.action == "measure":
        record = measure(args.folder.resolve(), args.parallel, args.settings.split(",") if args.settings else None)
        if args.settings and FIGURES_JSON.is_file():  # more settings for the same record (its reference stays)
            kept = json.loads(FIGURES_JSON.read_text())
            kept["settings"].update(record["settings"])
            if demo_settings()[0].name != kept["reference"]:  # another kind of CPU: its plain run is not the record's
                where = f"{record['machine']} whose plain run is `{demo_settings()[0].name}`, {record['date']}"
                kept.setdefault("added", {}).update({name: where for name in record["settings"]})
            record = kept
        FIGURES_JSON.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        print(f"wrote {FIGURES_JSON}; now `time`, which writes README.md's table")
        return 0
    timed_file = args.folder.resolve() / "timed.json"
    if args.action == "time":  # its own file first: it may finish before `measure` does
        timed_file.write_text(json.dumps(time_demo(args.folder.resolve()), indent=1, sort_keys=True) + "\n")
        print(f"wrote {timed_file}")
        if not FIGURES_JSON.is_file():
            print("run `write` once `measure` has written its figures")
            return 0
    record = json.loads(FIGURES_JSON.read_text())
    if args.action in ("time", "write"):
        if timed_file.is_file():
            record.update(json.loads(timed_file.read_text()))
            FIGURES_JSON.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        write_readme(record)
        different = outside(record["timed_figures"], record) if "timed_figures" in record else []
        print("wrote README.md's demo table" + "".join(f"\n  make demo's figure not as measured: {line}" for line in different))
        return 1 if different else 0
    problems = [] if readme_block() == table(record) else [f"{README}'s demo table is not the one {FIGURES_JSON.name} gives: run `python bench/demo_figures.py write`"]
    problems += outside(figures(args.store.resolve()), record)
    for line in problems:
        print(f"demo check: {line}")
    print("demo check: every figure within the README's tolerance" if not problems else f"demo check: {len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
