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
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
from comparison import (  # noqa: E402  (bench/comparison.py, beside this script)
    COMPONENTS,
    SeedSummary,
    better_verdict,
    largest_swing,
    near_verdict,
    seed_spread,
    validation_curve,
    worse_components,
)
from split_stats import SplitStats, split_stats  # noqa: E402  (bench/split_stats.py)

from deflow_pipeline.contracts.metrics_log import read_metrics  # noqa: E402
from deflow_pipeline.errors import ConfigError  # noqa: E402
from deflow_pipeline.metrics.selection import best_validation  # noqa: E402
from deflow_pipeline.model.config import DeltaFlowConfig  # noqa: E402
from deflow_pipeline.references import resolve_data, train_artifact_id  # noqa: E402
from deflow_pipeline.specs import EvalConfig, TrainConfig  # noqa: E402
from deflow_pipeline.stages import evaluate  # noqa: E402
from deflow_pipeline.workspace import Workspace  # noqa: E402

METRICS = ("EPE 3-Way Average", "EPE/Foreground/Dynamic", "EPE/Foreground/Static", "EPE/Background/Static",
           "Dynamic IoU", "Bucketed mean dynamic normalized EPE")  # fmt: skip
METRIC_HEADS = ("EPE 3-way", "EPE FD", "EPE FS", "EPE BS", "Dyn. IoU", "bucketed dyn.")

#: The papers' AV2 val numbers (3-way, FD, FS, BS), for direction only: DeFlow (ICRA 2024) Table "decoder
#: design" (all with FastFlow3D's loss, 0.2 m), Table "loss types" (FastFlow3D's network) and Table "GRU
#: iterations" (DeFlow); SeFlow (ECCV 2024) has no val row for the full model beside DeFlow's, so none here.
PAPER: dict[str, tuple[float, float, float, float] | None] = {
    "fastflow3d": (0.0852, 0.2326, 0.0206, 0.0025),
    "gru-fastflow3d-loss": (0.0564, 0.1309, 0.0337, 0.0045),
    "linear-zeroflow-loss": (0.0843, 0.2112, 0.0202, 0.0201),
    "linear-deflow-loss": (0.0787, 0.2045, 0.0277, 0.0041),
    "deflow-gru2": (0.0528, 0.1222, 0.0308, 0.0055),
    "deflow": (0.0516, 0.1212, 0.0289, 0.0047),
    "deflow-gru8": (0.0517, 0.1214, 0.0295, 0.0042),
    "seflow": None,
}

#: The models trained with three seeds, and their runs, one per seed: their spread is what every verdict is read
#: against. The headline models, and FastFlow3D with PyTorch's initialisation (the recipe element that mattered).
SEEDS = {"deflow": ("deflow", "deflow-seed1", "deflow-seed2"), "fastflow3d": ("fastflow3d", "fastflow3d-seed1", "fastflow3d-seed2"),
         "fastflow3d-pytorch-init": ("fastflow3d-pytorch-init", "fastflow3d-pytorch-init-seed1", "fastflow3d-pytorch-init-seed2"),
         "deflow-z8": ("deflow-z8", "deflow-z8-seed1", "deflow-z8-seed2"),
         "deltaflow": ("deltaflow", "deltaflow-seed1", "deltaflow-seed2"),
         "deltaflow-2frames": ("deltaflow-2frames", "deltaflow-2frames-seed1", "deltaflow-2frames-seed2"),
         "deltaflow-deflow-loss": ("deltaflow-deflow-loss", "deltaflow-deflow-loss-seed1", "deltaflow-deflow-loss-seed2"),
         "deltaflow-authors-init": ("deltaflow-authors-init", "deltaflow-authors-init-seed1", "deltaflow-authors-init-seed2")}

#: DeltaFlow's rows beside DeFlow on the same z range (deflow-z8): (model or run, what it changes).
DELTAFLOW_ROWS = (
    ("deflow-z8", "DeFlow (GRU ×4, DeFlow's loss) on DeltaFlow's z range, ±8 m: the reference"),
    ("deltaflow", "DeltaFlow, 5 frames, its own loss; PyTorch's init, the head's BatchNorm over the batch"),
    ("deltaflow-2frames", "as deltaflow, 2 frames"),
    ("deltaflow-deflow-loss", "as deltaflow, DeFlow's loss (the authors' leaderboard command's)"),
    ("deltaflow-authors-init", "as deltaflow, the authors' xavier init and per-sample head BatchNorm"),
    ("deltaflow-equal-compute", "as deltaflow, trained for DeFlow's CPU time"),
    ("deltaflow-0.5m", "as deltaflow, 0.5 m voxels: an 8 m/s mover crosses a voxel between frames"),
)

#: FastFlow3D with one element of the authors' recipe changed: (run, what changed).
RECIPE_RUNS = (
    ("fastflow3d-pytorch-init", "PyTorch's initialisation (the authors': xavier-uniform, zero bias)"),
    ("fastflow3d-clip5", "gradient clipping at 5.0 on the mean loss (the authors' scale: 0.3125)"),
    ("fastflow3d-invalid-excluded", "points absent at t1 left out of the loss (the authors': a zero residual)"),
)

#: The benchmark's aims for a recipe that converges: the seed spread of EPE 3-way (m), DeFlow's EPE FD over the
#: ego-motion baseline's on the held-out scenes, the largest EPE FD change (m) between consecutive validations
#: once past the first two epochs.
AIM_SPREAD_M, AIM_FD_RATIO, AIM_SWING_M = 0.01, 0.35, 0.05

#: The paper's findings as (claim, kind, run, other run(s), metric). A headline model is its seeds' mean.
#: "better": the run's score is lower than every other's by more than the largest seed spread of the headline
#: models in that metric; "near": within that spread of the other's.
FINDINGS = (
    ("DeFlow beats FastFlow3D (each with its own loss)", "better", "deflow", ("fastflow3d",), "EPE 3-Way Average"),
    ("the GRU decoder beats the linear one (both with FastFlow3D's loss)", "better", "gru-fastflow3d-loss", ("fastflow3d",),
     "EPE 3-Way Average"),
    ("DeFlow's loss beats FastFlow3D's and ZeroFlow's (linear decoder)", "better", "linear-deflow-loss",
     ("fastflow3d", "linear-zeroflow-loss"), "EPE 3-Way Average"),
    ("4 GRU iterations beat 2 and 8", "better", "deflow", ("deflow-gru2", "deflow-gru8"), "EPE 3-Way Average"),
    ("SeFlow without labels comes near its supervised twin (2 iterations)", "near", "seflow", ("deflow-gru2",),
     "EPE 3-Way Average"),
    ("DeltaFlow: more frames, lower dynamic error (5 frames against 2)", "better", "deltaflow", ("deltaflow-2frames",),
     "EPE/Foreground/Dynamic"),
    ("DeltaFlow: more frames, lower dynamic error (5 frames against 2)", "better", "deltaflow", ("deltaflow-2frames",),
     "Bucketed mean dynamic normalized EPE"),
    ("DeltaFlow beats DeFlow (the 2024 board's metric; the same z range)", "better", "deltaflow", ("deflow-z8",),
     "Bucketed mean dynamic normalized EPE"),
    ("DeltaFlow beats DeFlow with DeFlow's loss (the architecture alone)", "better", "deltaflow-deflow-loss", ("deflow-z8",),
     "Bucketed mean dynamic normalized EPE"),
    ("DeltaFlow beats DeFlow at equal CPU time", "better", "deltaflow-equal-compute", ("deflow-z8",),
     "Bucketed mean dynamic normalized EPE"),
    ("DeltaFlow beats DeFlow at 0.5 m voxels", "better", "deltaflow-0.5m", ("deflow-z8",), "Bucketed mean dynamic normalized EPE"),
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
        return best_validation(self.entries, self.config.best_metric)


def _runs(config: EvalConfig, workspace: Workspace) -> list[Run]:
    runs = []
    for reference in config.runs:
        path = Path(reference.rsplit(":", 1)[0] if reference.endswith((":best", ":last")) else reference)
        train = TrainConfig.load(path)
        train_id = train_artifact_id(train, workspace)
        runs.append(Run(path.stem, train, train_id, read_metrics(workspace.store.find("train", train_id))))
    return runs


def _trained_only(config: EvalConfig, workspace: Workspace) -> tuple[EvalConfig, list[str]]:
    """The report's config with only the runs whose training is complete, and the names of the others (a
    benchmark cut short by its budget is reported for what it holds, and says what it lacks)."""
    trained, untrained = [], []
    for reference in config.runs:
        try:
            manifest = workspace.store.manifest("train", train_artifact_id(TrainConfig.load(Path(reference)), workspace))
        except ConfigError:  # an input it needs is not made (the SeFlow run's pseudo-labels): not trained either
            manifest = None
        (trained if manifest is not None and manifest.status == "complete" else untrained).append(reference)
    return config.model_copy(update={"runs": trained}), [Path(reference).stem for reference in untrained]


def _row_of(metrics: pd.DataFrame, train_id: str) -> pd.Series:
    rows = metrics[metrics["train_artifact"] == train_id] if "train_artifact" in metrics else metrics[
        metrics["run"].str.contains(train_id, regex=False)]  # runs are named by their config now, the id beside
    if len(rows) != 1:
        raise SystemExit(f"eval metrics.csv: {len(rows)} rows for train artifact {train_id}")
    return rows.iloc[0]


def _seeds(rows: dict[str, pd.Series], metric: str) -> dict[str, SeedSummary]:
    """Each headline model over those of its seeds that were scored."""
    return {model: SeedSummary(tuple(float(rows[name][metric]) for name in names if name in rows))
            for model, names in SEEDS.items() if any(name in rows for name in names)}


def _score(rows: dict[str, pd.Series], name: str, metric: str) -> float:
    """A run's score; a headline model's is its seeds' mean."""
    return _seeds(rows, metric)[name].mean if name in SEEDS else float(rows[name][metric])


def _model_of(name: str) -> str:
    """The headline model a seed's run belongs to (its own name for every other run)."""
    return next((model for model, names in SEEDS.items() if name in names), name)


def _shown(name: str, seeds: dict[str, SeedSummary]) -> str:
    if name not in seeds:
        return name
    count = len(seeds[name].values)
    return f"{name} (mean of {count} seeds)" if count > 1 else f"{name} (1 seed)"


def _network(config: TrainConfig) -> str:
    """The table's network column: DeFlow's decoder, or DeltaFlow's backbone, frames and head."""
    model = config.model
    if isinstance(model, DeltaFlowConfig):
        return f"DeltaFlow {model.backbone}, {model.num_frames} frames, {model.decoder} head"
    return f"GRU ×{model.gru_iterations}" if model.decoder == "gru" else model.decoder


def _span(values: list[float]) -> str:
    """One value, or the range of several (minutes, one decimal)."""
    low, high = f"{min(values):.1f}", f"{max(values):.1f}"
    return low if low == high else f"{low}–{high}"


def _yes(met: bool) -> str:
    return "**yes**" if met else "**no**"


def curves_figure_name(out: Path) -> str:
    """The learning-curve figure beside a results file: benchmark-results.md → benchmark-curves.png."""
    return f"{out.stem.removesuffix('-results')}-curves.png"


def _curves_figure(path: Path, runs: list[Run]) -> None:
    """Validation EPE FD and EPE 3-way after each epoch: the headline models in colour (a line style per seed),
    every other run grey."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colours = {"deflow": "C0", "fastflow3d": "C1", "fastflow3d-pytorch-init": "C2", "deltaflow": "C3", "deltaflow-2frames": "C4",
               "deflow-z8": "C5", "deltaflow-deflow-loss": "C6", "deltaflow-authors-init": "C7"}
    for r in runs:
        model = _model_of(r.name)
        seed_style = ("-", "--", ":")[SEEDS[model].index(r.name)] if model in SEEDS else "-"
        style = ({"color": colours[model], "lw": 1.6, "ls": seed_style, "marker": "o", "ms": 3, "label": r.name} if model in SEEDS
                 else {"color": "0.6", "lw": 0.9, "ls": "--", "label": None})
        for ax, metric in zip(axes, ("EPE/Foreground/Dynamic", "EPE 3-Way Average")):
            curve = validation_curve(r.entries, metric)
            ax.plot(range(1, len(curve) + 1), curve, **style)
    for ax, title in zip(axes, ("Validation EPE FD", "Validation EPE 3-way")):
        ax.set(xlabel="epoch", ylabel="metres", title=f"{title} (bench/val; other runs grey)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    config, _ = _trained_only(EvalConfig.load(fit), workspace)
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


def write_results(report: Path, fit: Path | None, out: Path, workspace: Workspace) -> None:
    config, untrained = _trained_only(EvalConfig.load(report), workspace)
    artifact_path, artifact_id = _evaluated(config, workspace)
    summary = json.loads((artifact_path / "metrics.json").read_text())
    metrics = pd.read_csv(artifact_path / "metrics.csv")
    baseline = metrics[metrics["run"] == "ego-motion"].iloc[0]
    runs = _runs(config, workspace)
    rows = {r.name: _row_of(metrics, r.train_id) for r in runs}
    baseline_fd = float(baseline["EPE/Foreground/Dynamic"])

    rewrite = f"`python bench/benchmark_report.py --report {report} --fit {fit or 'none'} --out {out}`"
    lines = [
        "# Benchmark results (generated)",
        "",
        f"Written by `bench/benchmark_report.py` from eval artifact `{artifact_id}` (data: preprocess artifact "
        f"`{summary['data_artifact']}`, {summary['evaluated_pairs']} pairs of bench-holdout/val; code {summary['code_version']['git_commit'][:10]}"
        f"{' with local changes' if summary['code_version'].get('git_dirty') else ''}, package {summary['code_version']['package']}). "
        f"Do not edit: `make benchmark` rewrites it ({rewrite}). "
        "What the runs are and what the tables mean: [benchmark.md](benchmark.md).",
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
        "| run | network | loss | seed | epochs | train artifact | minutes | peak host GiB | best step | "
        + " | ".join(METRIC_HEADS) + " | FD/baseline | paper 3-way |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * (len(METRICS) + 2),
        "| ego-motion baseline | – | – | – | – | – | – | – | – | " + " | ".join(_fmt(baseline[m], 3 if "Bucketed" in m else 4) for m in METRICS)
        + " | 1.00 | – |",
    ]
    for r in runs:
        decoder = _network(r.config)
        best = r.best()
        paper = PAPER.get(_model_of(r.name))
        lines.append(
            f"| {r.name} | {decoder} | {r.config.loss} | {r.config.seed} | {r.config.epochs} | `{r.train_id}` | {r.minutes:.1f} | {_fmt(r.peak_host_gib, 1)} | "
            f"{best['step'] if best else '–'} | " + " | ".join(_fmt(rows[r.name][m], 3 if "Bucketed" in m else 4) for m in METRICS)
            + f" | {float(rows[r.name]['EPE/Foreground/Dynamic']) / baseline_fd:.2f} | {_fmt(paper[0] if paper else None)} |"
        )
    if untrained:
        lines += ["", f"Not trained with this recipe (the CPU budget of the re-run did not hold them; docs/benchmark.md): "
                      f"{', '.join(untrained)}. The findings that need them are left out below."]

    three_way, fd = _seeds(rows, "EPE 3-Way Average"), _seeds(rows, "EPE/Foreground/Dynamic")
    spread = seed_spread(three_way.values())
    lines += ["", "## Seeds: what changing only the seed does", "",
              "Each model here trains with seeds 0, 1 and 2 (nothing else differs; the seeds column says how many this file "
              "holds), scored on bench-holdout/val. "
              "Mean ± sample standard deviation; spread: the largest difference between two seeds. The largest "
              f"3-way spread, **{spread:.4f} m**, is what every 3-way verdict below is read against (a verdict in "
              "another metric: the largest spread in that metric).", "",
              "| model | seeds | EPE 3-way | 3-way spread | EPE FD | FD spread | FD/baseline (each seed) |", "|---|---|---|---|---|---|---|"]
    for model, summary in three_way.items():
        ratios = ", ".join(f"{v / baseline_fd:.2f}" for v in fd[model].values)
        lines.append(f"| {model} | {len(summary.values)} | {summary.mean:.4f} ± {summary.std:.4f} | {summary.spread:.4f} | "
                     f"{fd[model].mean:.4f} ± {fd[model].std:.4f} | {fd[model].spread:.4f} | {ratios} |")

    present = [(name, what) for name, what in DELTAFLOW_ROWS if name in rows or name in three_way]
    if present:
        by_name = {r.name: r for r in runs}
        lines += ["", "## DeltaFlow beside DeFlow: loss, recipe, compute and voxel size apart", "",
                  "Every row on the same scored points and the same z range (±8 m) as `deflow-z8`; a model with seeds is their "
                  "mean ± sample standard deviation; steps and CPU minutes are each run's (its seeds' range).", "",
                  "| model | what changes | seeds | EPE 3-way | EPE FD | EPE BS | Dyn. IoU | bucketed dyn. | steps | CPU minutes a run |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, what in present:
            members = [n for n in SEEDS.get(name, (name,)) if n in rows]

            def cell(metric: str, digits: int = 4, members: list[str] = members) -> str:
                summary = SeedSummary(tuple(float(rows[n][metric]) for n in members))
                return f"{summary.mean:.{digits}f}" + (f" ± {summary.std:.{digits}f}" if len(members) > 1 else "")

            minutes = [by_name[n].minutes for n in members]
            steps = sorted({max(int(e.get("step", 0)) for e in by_name[n].entries) for n in members})
            lines.append(f"| {name} | {what} | {len(members)} | {cell('EPE 3-Way Average')} | {cell('EPE/Foreground/Dynamic')} | "
                         f"{cell('EPE/Background/Static')} | {cell('Dynamic IoU', 3)} | {cell('Bucketed mean dynamic normalized EPE', 3)} | "
                         f"{', '.join(map(str, steps))} | {_span(minutes)} |")

    lines += ["", "## The paper's findings here", "",
              "A headline model's score is its seeds' mean. \"Holds beyond the spread\": the difference exceeds the largest "
              "seed spread in that metric; \"same direction within it\": it does not; \"does not hold\": the other way "
              "round, with the parts of the 2023 metric where the model said to be better is worse by more than 10 %.", "",
              "| the paper found | metric | here | reproduces | why not |", "|---|---|---|---|---|"]
    for claim, kind, run_name, others, metric in FINDINGS:
        if not all(name in rows or name in three_way for name in (run_name, *others)):
            continue
        mine = _score(rows, run_name, metric)
        theirs = [_score(rows, o, metric) for o in others]
        metric_spread = seed_spread(_seeds(rows, metric).values())  # the spread in the metric the claim is read in
        verdict = near_verdict(mine, theirs, metric_spread) if kind == "near" else better_verdict(mine, theirs, metric_spread)
        shown = f"{_shown(run_name, three_way)} {mine:.4f} vs " + ", ".join(
            f"{_shown(o, three_way)} {v:.4f}" for o, v in zip(others, theirs))
        why = "–"
        if verdict == "does not hold":
            parts = {m: _score(rows, run_name, m) for m, _, _ in COMPONENTS}
            reference = {m: _score(rows, others[0], m) for m, _, _ in COMPONENTS}
            worse = worse_components(parts, reference)
            why = (f"{run_name} is worse in " + ", ".join(worse)) if worse else "no part of the 2023 metric is worse by 10 %"
        lines.append(f"| {claim} | {metric} (seed spread {metric_spread:.4f}) | {shown} | {verdict} | {why} |")

    recipe = [(name, what) for name, what in RECIPE_RUNS if name in rows]
    if recipe and "fastflow3d" in three_way:
        reference_3way, reference_fd = three_way["fastflow3d"].mean, fd["fastflow3d"].mean
        lines += ["", "## FastFlow3D under the authors' recipe, one element at a time", "",
                  f"Each run changes one element of the recipe against `fastflow3d` (its {len(three_way['fastflow3d'].values)} "
                  f"seeds' mean: 3-way {reference_3way:.4f}, FD {reference_fd:.4f} m); a run with seeds is their mean; "
                  "\"better\" only beyond the seed spread.", "",
                  "| run | what changes | EPE 3-way | EPE FD | FD/baseline | Dyn. IoU | better than the recipe |", "|---|---|---|---|---|---|---|"]
        for name, what in recipe:
            mine = {metric: _score(rows, name, metric) for metric in ("EPE 3-Way Average", "EPE/Foreground/Dynamic", "Dynamic IoU")}
            verdict = better_verdict(mine["EPE 3-Way Average"], [reference_3way], spread)
            lines.append(f"| {_shown(name, three_way)} | {what} | {mine['EPE 3-Way Average']:.4f} | {mine['EPE/Foreground/Dynamic']:.4f} | "
                         f"{mine['EPE/Foreground/Dynamic'] / baseline_fd:.2f} | {mine['Dynamic IoU']:.4f} | {verdict} |")

    swings = {r.name: largest_swing(validation_curve(r.entries, "EPE/Foreground/Dynamic"), after=2) for r in runs}
    deflow_ratio = fd["deflow"].mean / baseline_fd if "deflow" in fd else float("nan")
    worst_swing = max(swings.items(), key=lambda item: -1.0 if math.isnan(item[1]) else item[1])
    lines += ["", "## Does the recipe converge? The aims", "",
              "| aim | measured | met |", "|---|---|---|",
              f"| seed spread of EPE 3-way at most {AIM_SPREAD_M} m | "
              + ", ".join(f"{m} {s.spread:.4f} m" for m, s in three_way.items()) + f" | {_yes(spread <= AIM_SPREAD_M)} |",
              f"| DeFlow's EPE FD at most {AIM_FD_RATIO}× the ego-motion baseline's (held-out scenes) | "
              + (f"{deflow_ratio:.2f}× (seed mean; each seed " + ", ".join(f"{v / baseline_fd:.2f}" for v in fd["deflow"].values)
                 + f") | {_yes(deflow_ratio <= AIM_FD_RATIO)} |" if "deflow" in fd else "DeFlow not trained in this run | – |"),
              f"| no validation EPE FD change above {AIM_SWING_M} m between consecutive epochs after the first two | "
              f"largest: {worst_swing[0]} {worst_swing[1]:.3f} m | {_yes(all(v <= AIM_SWING_M for v in swings.values()))} |"]

    figure = out.parent / curves_figure_name(out)
    _curves_figure(figure, runs)
    lines += ["", "## Learning curves: validation on bench/val after each epoch", "",
              f"![validation EPE FD and EPE 3-way after each epoch, every run]({figure.name})", "",
              "EPE FD (m) / EPE 3-way (m) at each validation; \"largest swing\": the largest EPE FD change between "
              "consecutive epochs from epoch 2→3 on (a curve that has settled has one near 0).", ""]
    epochs = max(len(validation_curve(r.entries, "EPE 3-Way Average")) for r in runs)
    lines += ["| run | " + " | ".join(f"epoch {k + 1}" for k in range(epochs)) + " | largest swing |",
              "|---|" + "---|" * (epochs + 1)]
    for r in runs:
        curve_fd, curve_3way = validation_curve(r.entries, "EPE/Foreground/Dynamic"), validation_curve(r.entries, "EPE 3-Way Average")
        cells = [f"{a:.3f} / {b:.4f}" for a, b in zip(curve_fd, curve_3way)]
        cells += ["–"] * (epochs - len(cells))
        lines.append(f"| {r.name} | " + " | ".join(cells) + f" | {swings[r.name]:.3f} |")
    if fit is not None:
        lines += _fit_table(fit, workspace, rows, baseline_fd)
    report_md = artifact_path / "report.md"
    shown_path = report_md.relative_to(Path.cwd()) if report_md.is_relative_to(Path.cwd()) else report_md
    lines += ["", f"The eval report with its figures: `{shown_path}` (in the store, not in git).", ""]
    out.write_text("\n".join(lines))
    print(f"wrote {out} from eval artifact {artifact_id}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", type=Path, default=Path("pipelines/benchmark/report.yaml"))
    parser.add_argument("--fit", default="pipelines/benchmark/train-fit.yaml", help="the fit table's eval config; none: no fit table")
    parser.add_argument("--out", type=Path, default=Path("docs/benchmark-results.md"))
    parser.add_argument("--store", type=Path, default=None)
    args = parser.parse_args()
    write_results(args.report, None if args.fit == "none" else Path(args.fit), args.out, Workspace.at(args.store))


if __name__ == "__main__":
    main()
