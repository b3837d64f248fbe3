"""Write the benchmark's result tables (docs/benchmark-results.md) from its stored artifacts.

Evaluates ``pipelines/benchmark/report.yaml`` and ``train-fit.yaml`` first (a complete eval artifact is reused,
not recomputed), then reads those eval artifacts, every run's train artifact (its learning curve and time) and the split statistics,
so that every number in the file comes from an artifact whose id the file names. docs/benchmark.md says how
the benchmark is built and what the tables mean.

    python bench/benchmark_report.py [--report pipelines/benchmark/report.yaml] [--out docs/benchmark-results.md]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from deflow_pipeline.figures import TrainingCurve, best_val_entry
from deflow_pipeline.metrics_log import read_metrics
from deflow_pipeline.references import resolve_data, train_artifact_id
from deflow_pipeline.specs import EvalConfig, TrainConfig
from deflow_pipeline.split_stats import SplitStats, split_stats
from deflow_pipeline.stages.eval import evaluate
from deflow_pipeline.workspace import Workspace

METRICS = ("EPE 3-Way Average", "EPE/Foreground/Dynamic", "EPE/Foreground/Static", "EPE/Background/Static",
           "Dynamic IoU", "Bucketed mean dynamic normalized EPE")  # fmt: skip
METRIC_HEADS = ("EPE 3-way", "EPE FD", "EPE FS", "EPE BS", "Dyn. IoU", "bucketed dyn.")

#: The papers' AV2 val numbers (3-way, FD, FS, BS), for direction only: DeFlow (ICRA 2024) Table "decoder
#: design" (all with FastFlow3D's loss, 0.2 m), Table "loss types" (FastFlow3D's network) and Table "GRU
#: iterations" (DeFlow); SeFlow (ECCV 2024) has no val row for the full model beside DeFlow's, so none here.
PAPER: dict[str, tuple[float, float, float, float] | None] = {
    "fastflow3d": (0.0852, 0.2326, 0.0206, 0.0025),
    "fastflow3d-seed1": (0.0852, 0.2326, 0.0206, 0.0025),
    "gru-fastflow3d-loss": (0.0564, 0.1309, 0.0337, 0.0045),
    "linear-zeroflow-loss": (0.0843, 0.2112, 0.0202, 0.0201),
    "linear-deflow-loss": (0.0787, 0.2045, 0.0277, 0.0041),
    "deflow-gru2": (0.0528, 0.1222, 0.0308, 0.0055),
    "deflow": (0.0516, 0.1212, 0.0289, 0.0047),
    "deflow-seed1": (0.0516, 0.1212, 0.0289, 0.0047),
    "deflow-gru8": (0.0517, 0.1214, 0.0295, 0.0042),
    "seflow": None,
}

#: The paper's findings as (claim, kind, run, other run(s), metric). "better": the run's score is lower than every
#: other's by more than the seed spread of the headline runs; "near": within that spread of the other's.
FINDINGS = (
    ("DeFlow beats FastFlow3D (each with its own loss)", "better", "deflow", ("fastflow3d",), "EPE 3-Way Average"),
    ("the GRU decoder beats the linear one (both with FastFlow3D's loss)", "better", "gru-fastflow3d-loss", ("fastflow3d",),
     "EPE 3-Way Average"),
    ("DeFlow's loss beats FastFlow3D's and ZeroFlow's (linear decoder)", "better", "linear-deflow-loss",
     ("fastflow3d", "linear-zeroflow-loss"), "EPE 3-Way Average"),
    ("4 GRU iterations beat 2 and 8", "better", "deflow", ("deflow-gru2", "deflow-gru8"), "EPE 3-Way Average"),
    ("SeFlow without labels comes near its supervised twin (2 iterations)", "near", "seflow", ("deflow-gru2",),
     "EPE 3-Way Average"),
)  # fmt: skip


@dataclass(frozen=True)
class Run:
    name: str  # the config file's stem
    config: TrainConfig
    train_id: str
    entries: list[dict[str, Any]]

    @property
    def val(self) -> list[dict[str, Any]]:
        return [entry for entry in self.entries if entry.get("kind") == "val"]

    @property
    def minutes(self) -> float:
        """Training time over all of the run's processes (a resumed run logs a new "start", its clock from 0)."""
        total = segment = 0.0
        for entry in self.entries:
            if entry.get("kind") == "start":
                total, segment = total + segment, 0.0
            segment = max(segment, float(entry.get("elapsed_s", 0.0)))
        return (total + segment) / 60

    @property
    def peak_host_gib(self) -> float | None:
        """The largest peak resident memory its training logged (None: logged before the trainer recorded it)."""
        peaks = [float(entry["host_peak_rss_mib"]) for entry in self.entries if "host_peak_rss_mib" in entry]
        return max(peaks) / 1024 if peaks else None

    def best(self) -> dict[str, Any] | None:
        return best_val_entry(TrainingCurve(self.name, self.entries, self.config.best_metric, self.config.best_metric != "Dynamic IoU"))


def _runs(config: EvalConfig, workspace: Workspace) -> list[Run]:
    runs = []
    for reference in config.runs:
        path = Path(reference.rsplit(":", 1)[0] if reference.endswith((":best", ":last")) else reference)
        train = TrainConfig.load(path)
        train_id = train_artifact_id(train, workspace)
        runs.append(Run(path.stem, train, train_id, read_metrics(workspace.store.find("train", train_id))))
    return runs


def _row_of(metrics: pd.DataFrame, train_id: str) -> pd.Series:
    rows = metrics[metrics["run"].str.contains(train_id, regex=False)]
    if len(rows) != 1:
        raise SystemExit(f"eval metrics.csv: {len(rows)} rows for train artifact {train_id}")
    return rows.iloc[0]


def _seed_mean(rows: dict[str, pd.Series], name: str) -> str:
    """A headline run's two seeds as mean ± half their difference, for EPE 3-way and EPE FD."""
    parts = []
    for metric, label in (("EPE 3-Way Average", "3-way"), ("EPE/Foreground/Dynamic", "FD")):
        a, b = float(rows[name][metric]), float(rows[f"{name}-seed1"][metric])
        parts.append(f"{label} {(a + b) / 2:.4f} ± {abs(a - b) / 2:.4f}")

    return f"{name} over its two seeds: " + ", ".join(parts) + "."


def _fmt(value: Any, digits: int = 4) -> str:
    return "–" if value is None or pd.isna(value) else f"{float(value):.{digits}f}"


def _stats_table(named: dict[str, SplitStats]) -> list[str]:
    names = list(named)
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in next(iter(named.values())).as_row():
        cells = [f"{s.as_row()[key]:,}" if isinstance(s.as_row()[key], int) else f"{s.as_row()[key]:.1%}" for s in named.values()]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    for title, attribute in (("share of foreground", "category_share_of_foreground"), ("share of dynamic", "speed_share_of_dynamic")):
        keys = list(dict.fromkeys(k for s in named.values() for k in getattr(s, attribute)))
        for key in keys:
            cells = [f"{getattr(s, attribute).get(key, 0.0):.1%}" for s in named.values()]
            lines.append(f"| {title}: {key} | " + " | ".join(cells) + " |")
    return lines


def _evaluated(config: EvalConfig, workspace: Workspace) -> tuple[Path, str]:
    run = evaluate(config, workspace)
    if run.status != "complete":
        raise SystemExit(f"eval artifact {run.artifact_id} is {run.status}: no results to write")
    return run.artifact_path, run.artifact_id


def _fit_table(fit: Path, workspace: Workspace, rows: dict[str, pd.Series], baseline_fd: float) -> list[str]:
    """The headline runs on their own training scenes beside their scores on unseen ones."""
    config = EvalConfig.load(fit)
    path, artifact_id = _evaluated(config, workspace)
    metrics = pd.read_csv(path / "metrics.csv")
    train_baseline_fd = float(metrics[metrics["run"] == "ego-motion"].iloc[0]["EPE/Foreground/Dynamic"])
    lines = ["", "## Fit: the same models on the scenes they trained on", "",
             f"Eval artifact `{artifact_id}` (bench/train, every pair). FD/baseline on each split against that split's "
             f"ego-motion baseline (train {train_baseline_fd:.4f} m, holdout {baseline_fd:.4f} m).", "",
             "| run | EPE 3-way train | EPE 3-way holdout | EPE FD train | EPE FD holdout | FD/baseline train | FD/baseline holdout |",
             "|---|---|---|---|---|---|---|"]
    for r in _runs(config, workspace):
        train, held = _row_of(metrics, r.train_id), rows[r.name]
        lines.append(
            f"| {r.name} | {_fmt(train['EPE 3-Way Average'])} | {_fmt(held['EPE 3-Way Average'])} | "
            f"{_fmt(train['EPE/Foreground/Dynamic'])} | {_fmt(held['EPE/Foreground/Dynamic'])} | "
            f"{float(train['EPE/Foreground/Dynamic']) / train_baseline_fd:.2f} | {float(held['EPE/Foreground/Dynamic']) / baseline_fd:.2f} |"
        )
    return lines


def write_results(report: Path, fit: Path, out: Path, workspace: Workspace) -> None:
    config = EvalConfig.load(report)
    artifact_path, artifact_id = _evaluated(config, workspace)
    summary = json.loads((artifact_path / "metrics.json").read_text())
    metrics = pd.read_csv(artifact_path / "metrics.csv")
    baseline = metrics[metrics["run"] == "ego-motion"].iloc[0]
    runs = _runs(config, workspace)
    rows = {r.name: _row_of(metrics, r.train_id) for r in runs}
    baseline_fd = float(baseline["EPE/Foreground/Dynamic"])

    lines = [
        "# Benchmark results (generated)",
        "",
        f"Written by `bench/benchmark_report.py` from eval artifact `{artifact_id}` (data: preprocess artifact "
        f"`{summary['data_artifact']}`, {summary['evaluated_pairs']} pairs of bench-holdout/val; code {summary['code_version']['git_commit'][:10]}"
        f"{' with local changes' if summary['code_version'].get('git_dirty') else ''}, package {summary['code_version']['package']}). "
        "Do not edit: `make benchmark` rewrites it. What the runs are and what the tables mean: [benchmark.md](benchmark.md).",
        "",
        "## Data: the benchmark's splits beside the real AV2 excerpt",
        "",
        "Scored points: non-ground pc0 points with a valid label inside the 35 m box; dynamic: faster than 0.5 m/s.",
        "",
    ]
    named = {name: split_stats(resolve_data(name, workspace).path) for name in ("bench/train", "bench/val", "bench-holdout/val")}
    named["AV2 excerpt (val)"] = split_stats(resolve_data("av2-sample/val", workspace).path)
    lines += _stats_table(named)

    lines += [
        "",
        "## Every run on bench-holdout/val (its best.pt, chosen on bench/val)",
        "",
        "EPE in metres; FD/baseline: EPE FD over the ego-motion baseline's (the goal: at most 0.30). The paper's "
        "AV2 val 3-way beside each run is for direction only. Minutes: training on the 2-core machine with other "
        "runs beside it; peak host GiB: the trainer's peak resident memory (– where it ran before the trainer "
        "logged it and returned freed memory after each step).",
        "",
        "| run | decoder | loss | seed | epochs | train artifact | minutes | peak host GiB | best step | "
        + " | ".join(METRIC_HEADS) + " | FD/baseline | paper 3-way |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * (len(METRICS) + 2),
        "| ego-motion baseline | – | – | – | – | – | – | – | – | " + " | ".join(_fmt(baseline[m], 3 if "Bucketed" in m else 4) for m in METRICS)
        + " | 1.00 | – |",
    ]
    for r in runs:
        model = r.config.model
        decoder = f"GRU ×{model.gru_iterations}" if model.decoder == "gru" else model.decoder
        best = r.best()
        paper = PAPER.get(r.name)
        lines.append(
            f"| {r.name} | {decoder} | {r.config.loss} | {r.config.seed} | {r.config.epochs} | `{r.train_id}` | {r.minutes:.1f} | {_fmt(r.peak_host_gib, 1)} | "
            f"{best['step'] if best else '–'} | " + " | ".join(_fmt(rows[r.name][m], 3 if "Bucketed" in m else 4) for m in METRICS)
            + f" | {float(rows[r.name]['EPE/Foreground/Dynamic']) / baseline_fd:.2f} | {_fmt(paper[0] if paper else None)} |"
        )

    spread = max(
        (abs(float(rows[a]["EPE 3-Way Average"]) - float(rows[b]["EPE 3-Way Average"]))
         for a, b in (("deflow", "deflow-seed1"), ("fastflow3d", "fastflow3d-seed1")) if a in rows and b in rows),
        default=0.0,
    )
    lines += ["", "## The paper's findings here", "",
              f"Seed spread (largest 3-way difference between the two seeds of a headline run): {spread:.4f} m. "
              + " ".join(_seed_mean(rows, name) for name in ("deflow", "fastflow3d") if name in rows and f"{name}-seed1" in rows), "",
              "| the paper found | metric | here | reproduces |", "|---|---|---|---|"]
    for claim, kind, run_name, others, metric in FINDINGS:
        if run_name not in rows or any(o not in rows for o in others):
            continue
        mine = float(rows[run_name][metric])
        theirs = [float(rows[o][metric]) for o in others]
        margin = min(theirs) - mine
        if kind == "near":
            verdict = "yes" if abs(margin) <= spread else "no"
        else:
            verdict = "yes" if margin > spread else ("same direction, within the seed spread" if margin > 0 else "no")
        shown = f"{run_name} {mine:.4f} vs " + ", ".join(f"{o} {v:.4f}" for o, v in zip(others, theirs))
        lines.append(f"| {claim} | {metric} | {shown} | {verdict} |")

    lines += ["", "## Learning curves: validation on bench/val after each epoch", "",
              "EPE FD (m) / EPE 3-way (m) at each validation; the last column is the change of EPE FD over the last "
              "two epochs (a curve that flattens has a change near 0).", ""]
    epochs = max(len(r.val) for r in runs)
    lines += ["| run | " + " | ".join(f"epoch {k + 1}" for k in range(epochs)) + " | last change |",
              "|---|" + "---|" * (epochs + 1)]
    for r in runs:
        cells = [f"{e['EPE/Foreground/Dynamic']:.3f} / {e['EPE 3-Way Average']:.4f}" for e in r.val]
        cells += ["–"] * (epochs - len(cells))
        change = r.val[-1]["EPE/Foreground/Dynamic"] - r.val[-2]["EPE/Foreground/Dynamic"] if len(r.val) > 1 else float("nan")
        lines.append(f"| {r.name} | " + " | ".join(cells) + f" | {change:+.3f} |")
    lines += _fit_table(fit, workspace, rows, baseline_fd)
    report_md = artifact_path / "report.md"
    shown_path = report_md.relative_to(Path.cwd()) if report_md.is_relative_to(Path.cwd()) else report_md
    lines += ["", f"The eval report with its figures: `{shown_path}` (in the store, not in git).", ""]
    out.write_text("\n".join(lines))
    print(f"wrote {out} from eval artifact {artifact_id}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", type=Path, default=Path("pipelines/benchmark/report.yaml"))
    parser.add_argument("--fit", type=Path, default=Path("pipelines/benchmark/train-fit.yaml"))
    parser.add_argument("--out", type=Path, default=Path("docs/benchmark-results.md"))
    parser.add_argument("--store", type=Path, default=None)
    args = parser.parse_args()
    write_results(args.report, args.fit, args.out, Workspace.at(args.store))


if __name__ == "__main__":
    main()
