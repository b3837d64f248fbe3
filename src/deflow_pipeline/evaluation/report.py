"""The eval artifact's readable outputs (metrics.csv, report.md, its figures), drawn from metrics.json and the stored
pairs and predictions; nothing is evaluated. ``report.json``, written last, records the presentation settings the
report was drawn with: the eval stage redraws it when they change, and only then.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.contracts.pairs import LABELS_ONLY, pairs_by_log, read_index, read_pair
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.evaluation.figures import (
    DistanceCurve,
    TrainingCurve,
    best_val_entry,
    bev_comparison_rows,
    bev_flow_figure,
    error_by_distance_figure,
    moving_focus,
    rebin,
    scene_speed_scale,
    training_curves_figure,
)
from deflow_pipeline.evaluation.run_predictions import log_predictions
from deflow_pipeline.evaluation.summary import EvalSummary, EvaluatedRun, PredictedRun
from deflow_pipeline.labelling.osf_pairs import pose_convention_note
from deflow_pipeline.metrics.bucketed import CHALLENGE_RANGE_XYZ_M, META_CLASSES
from deflow_pipeline.metrics.official import HEADLINE
from deflow_pipeline.metrics.scoring import evaluation_points_of
from deflow_pipeline.settings.formats import CHALLENGE_GROUND_THRESHOLD_M
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.specs import EGO_MOTION, EVAL_SCHEMA_VERSION, EvalConfig
from deflow_pipeline.store import InputArtifact, atomic_write_text, read_manifest_file, write_json

PRESENTATION_FILE = "report.json"
#: The distance table's bins (metres, x-y plane, ego frame t0), as the authors' evaluation prints them.
DISTANCE_TABLE_EDGES_M = (0.0, 35.0, 50.0, 75.0, 100.0, math.inf)

#: The paper's column names for av2's results.
PAPER_COLUMNS = {
    MetricName.EPE_3WAY: "EPE 3-way", MetricName.EPE_FOREGROUND_DYNAMIC: "EPE FD", MetricName.EPE_BACKGROUND_STATIC: "EPE BS",
    MetricName.EPE_FOREGROUND_STATIC: "EPE FS", MetricName.DYNAMIC_IOU: "Dynamic IoU",
    MetricName.ACCURACY_RELAX_FOREGROUND_DYNAMIC: "AccRelax FD", MetricName.ACCURACY_STRICT_FOREGROUND_DYNAMIC: "AccStrict FD",
}  # fmt: skip
_SUBSETS = {"official": "av2 official subset: every 5th pair of the split", "all": "every pair",
            "annotations": "the frames of the given annotation files"}
PUBLISHED = {"DeFlow (paper, AV2 test)": {MetricName.EPE_3WAY: 0.0534, MetricName.EPE_FOREGROUND_DYNAMIC: 0.1340,
                                          MetricName.EPE_BACKGROUND_STATIC: 0.0029, MetricName.EPE_FOREGROUND_STATIC: 0.0232,
                                          MetricName.DYNAMIC_IOU: 0.6289}}  # fmt: skip


def _number(value: Any, digits: int = 4) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def markdown_cell(text: str) -> str:
    """A cell's text as one table cell: a '|' escaped, line breaks (a run or file may be named with them) as spaces."""
    return " ".join(str(text).split()).replace("|", "\\|")


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table (GitHub's pipe form); every cell through :func:`markdown_cell`."""
    lines = ["| " + " | ".join(map(markdown_cell, header)) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(map(markdown_cell, row)) + " |" for row in rows])


def metrics_frame(summary: EvalSummary) -> pd.DataFrame:
    """One row per run: every av2 result and the bucketed summary (metrics.csv)."""
    rows = []
    for run in summary.runs:
        row = {"run": run.name, "infer_artifact": run.infer_artifact, "train_artifact": run.train_artifact or "", **run.official,
               "Bucketed mean dynamic normalized EPE": run.bucketed.mean_dynamic_normalized_epe,
               "Bucketed mean static EPE": run.bucketed.mean_static_epe}
        for meta, values in run.bucketed.classes.items():
            row[f"Bucketed/{meta}/static EPE"] = values.static_epe
            row[f"Bucketed/{meta}/dynamic normalized EPE"] = values.dynamic_normalized_epe
        rows.append(row)
    return pd.DataFrame(rows)


def presentation_matches(artifact_path: Path, config: EvalConfig) -> bool:
    """Whether the report on disk was drawn with ``config``'s presentation settings."""
    try:
        return json.loads((Path(artifact_path) / PRESENTATION_FILE).read_text())["presentation"] == config.presentation()
    except (OSError, ValueError, KeyError, TypeError):
        return False


def write_report(
    artifact_path: Path, summary: EvalSummary, runs: list[EvaluatedRun], config: EvalConfig, data: InputArtifact,
    evaluated: dict[str, set[int]],
) -> list[Path]:
    """Draw ``summary`` (the eval stage's metrics.json) into the eval artifact: metrics.csv, the figures and
    report.md (the old drawing removed first); return their paths. Nothing here computes a metric."""
    figures_dir = artifact_path / "figures"
    for old in [*figures_dir.glob("*.png"), artifact_path / PRESENTATION_FILE]:
        old.unlink(missing_ok=True)
    written = [artifact_path / "metrics.csv"]
    atomic_write_text(written[0], metrics_frame(summary).to_csv(index=False))

    figures: list[tuple[str, Path]] = list(_bev_figures(figures_dir, runs, data.path, evaluated, config.bev_pairs))
    grids = {run.name: run.grid_xy_m for run in runs}
    curves = [DistanceCurve(entry.name, entry.error_by_distance, grids.get(entry.name)) for entry in summary.runs]
    figures.append(("Error against distance", error_by_distance_figure(figures_dir / "error_by_distance.png", curves,
                                                                        config.distance_bin_m,
                                                                        config.distance_max_m)))
    training = [curve for run in runs if (curve := _training_curve(run)) is not None]
    if training:
        figures.append(("Training curves", training_curves_figure(figures_dir / "training_curves.png", training)))
    written += [path for _, path in figures]

    report = artifact_path / "report.md"
    notes = _data_notes(data) + _training_notes(runs, training, data)
    atomic_write_text(report, _markdown(summary, runs, figures, artifact_path, notes))
    written.append(report)
    # Last: a report killed half-drawn has no record of its presentation, so the next run draws it again.
    write_json(artifact_path / PRESENTATION_FILE, {"schema_version": EVAL_SCHEMA_VERSION, "presentation": config.presentation()})
    written.append(artifact_path / PRESENTATION_FILE)
    return written


def _training_curve(run: EvaluatedRun) -> TrainingCurve | None:
    if run.train_artifact is None:
        return None
    entries = read_metrics(run.train_artifact)
    if not entries:
        return None
    metric = str(_train_manifest_value(run.train_artifact, "config", "best_metric") or MetricName.EPE_3WAY)
    return TrainingCurve(run.name, entries, metric, str(_train_manifest_value(run.train_artifact, "config", "loss") or "deflow"))


def _train_manifest_value(train_artifact: Path, section: str, key: str) -> Any:
    try:
        manifest = read_manifest_file(train_artifact / "manifest.json")
    except PipelineError:
        return None
    return dict(getattr(manifest, section)).get(key)


def _data_notes(data: InputArtifact) -> list[str]:
    """What the data's own records say it lacks: an import of the authors' files (its labels are theirs)."""
    records = [state.details for state in data.manifest.items.values() if state.details.get("imported")]
    if not records:
        return []
    frames = sorted({str(details.get("points_frame")) for details in records})
    convention = f" Its {note}." if (note := pose_convention_note(records)) else ""
    return [f"Data imported from the authors' per-log files ({len(records)} log(s), points frame {', '.join(frames)}): "
            f"{records[0]['imported']}. The 2024 bucketed metric here scores the files' non-ground points, not the "
            f"challenge's own point set.{convention}"]


def _training_notes(runs: list[EvaluatedRun], curves: list[TrainingCurve], data: InputArtifact) -> list[str]:
    """A warning for each run whose best.pt was chosen on the very split this report evaluates."""
    notes = []
    by_name = {curve.name: curve for curve in curves}
    for run in runs:
        # By the checkpoint, not the name: a second run of one name is shown "demo:best (1beed144)".
        if not isinstance(run, PredictedRun) or run.train_artifact is None or not run.chosen_best:
            continue
        if _train_manifest_value(run.train_artifact, "inputs", "val") != data.id:
            continue
        curve = by_name.get(run.name)
        best = best_val_entry(curve) if curve else None
        at = f" (step {best['step']}, {curve.best_metric} {best[curve.best_metric]:.4f})" if best and curve else ""
        notes.append(f"**{run.name}**: `:best` was chosen on this very split{at}, by the validation of its training run: "
                     "its scores here are optimistic (the checkpoint was selected on the evaluated data). Evaluate on "
                     "another split, or the `:last` checkpoint, for an unbiased figure.")
    return notes


def _distance_table(summary: EvalSummary) -> str:
    edges = list(DISTANCE_TABLE_EDGES_M)
    names = [f"{edges[k]:g}–{edges[k + 1]:g} m" if math.isfinite(edges[k + 1]) else f"{edges[k]:g}+ m" for k in range(len(edges) - 1)]
    if not summary.runs:
        return ""
    _, counts = rebin(summary.runs[0].error_by_distance, edges, None)
    _, dynamic_counts = rebin(summary.runs[0].error_by_distance, edges, True)
    rows = [["points (dynamic)"] + [f"{c:,} ({d:,})" for c, d in zip(counts, dynamic_counts)]]
    for entry in summary.runs:
        everything, _ = rebin(entry.error_by_distance, edges, None)
        dynamic, _ = rebin(entry.error_by_distance, edges, True)
        rows.append([f"**{entry.name}**"] + [f"{_number(a)} / {_number(d)}" for a, d in zip(everything, dynamic)])
    return markdown_table(["mean EPE (m): all / dynamic"] + names, rows)


def _markdown(summary: EvalSummary, runs: list[EvaluatedRun], figures: list[tuple[str, Path]], root: Path, notes: list[str]) -> str:
    entries = summary.runs
    paper_rows = [[f"**{e.name}**"] + [_number(e.official.get(key)) for key in HEADLINE] for e in entries]
    paper_rows += [[f"_{name}_"] + [_number(values.get(key)) for key in HEADLINE] for name, values in PUBLISHED.items()]
    breakdown_keys = [(cls, motion) for cls in ("Foreground", "Background") for motion in ("Dynamic", "Static")
                      if not (cls == "Background" and motion == "Dynamic")]
    breakdown_rows = []
    for e in entries:
        for cls, motion in breakdown_keys:
            o = e.official
            breakdown_rows.append([e.name, f"{cls} {motion}"] + [
                _number(o.get(f"EPE/{cls}/{motion}/{d}")) for d in ("Close", "Far")] + [
                _number(o.get(f"Accuracy Strict/{cls}/{motion}")), _number(o.get(f"Accuracy Relax/{cls}/{motion}")),
                _number(o.get(f"Angle Error/{cls}/{motion}"))])
    bucket_rows = []
    for e in entries:
        b = e.bucketed
        bucket_rows.append([f"**{e.name}**", _number(b.mean_dynamic_normalized_epe, 3)] + [
            f"{_number(b.classes[m].dynamic_normalized_epe, 3)} / {_number(b.classes[m].static_epe, 4)}"
            for m in META_CLASSES])
    points = [[m] + [f"{entries[0].bucketed.classes[m].dynamic_points:,} / "
                     f"{entries[0].bucketed.classes[m].static_points:,}"] for m in META_CLASSES] if entries else []
    lines = [
        "# Scene flow evaluation report",
        "",
        *([f"> **Warning: incomplete inputs** (read with `--allow-incomplete`): {'; '.join(summary.incomplete_inputs)}. "
           "These numbers are not those of the finished inputs.", ""] if summary.incomplete_inputs else []),
        f"Data: preprocess artifact `{summary.data_artifact}`, {summary.evaluated_pairs} frame pairs "
        f"({_SUBSETS.get(summary.subset, summary.subset)}), "
        f"{entries[0].evaluated_points if entries else 0:,} evaluated points (non-ground, |x|, |y| ≤ 50 m, valid label).",
        f"Metrics by av2 {summary.av2_version}'s own functions (`av2.evaluation.scene_flow.eval`), point-weighted over "
        "all frames, flows rounded to float16 as in the official files, on "
        f"{'the given annotation files' if summary.subset == 'annotations' else 'av2' + chr(39) + 's ground truth (its float32 convention)'}. "
        f"Eval artifact `{summary.eval_artifact}`, code {summary.code_version.get('git_commit', '?')}.",
        "",
        *([f"> {note}" for note in notes] + [""] if notes else []),
        "## AV2 2023 challenge metrics (the paper's table)",
        "",
        "EPE in metres (lower is better), Dynamic IoU and accuracies as fractions (higher is better). "
        "The published row is the paper's AV2 **test** result, for scale only: it is not this data.",
        "",
        markdown_table(["run"] + [f"{PAPER_COLUMNS[k]}" for k in HEADLINE], paper_rows),
        "",
        "### Close (|x|, |y| ≤ 35 m) and far",
        "",
        markdown_table(["run", "subset", "EPE close", "EPE far", "AccStrict", "AccRelax", "angle error (rad)"], breakdown_rows),
        "",
        "## AV2 2024 challenge metric: bucketed normalized EPE",
        "",
        "Per meta-class: dynamic normalized EPE / static EPE (m). Lower is better; the ego-motion baseline's dynamic "
        "score is 1 by construction. On the challenge's own point set (the `bucketed-scene-flow-eval` loader's "
        f"defaults): its ground rule ({CHALLENGE_GROUND_THRESHOLD_M:g} m, nearest raster cell), |x|, |y| < "
        f"{CHALLENGE_RANGE_XYZ_M[0]:g} m and |z| < {CHALLENGE_RANGE_XYZ_M[2]:g} m, then ||xy||∞ < 35 m, all in the ego "
        "frame of t1; residual flows (a submission's rigid part removed with av2's float32 ego motion, which made it).",
        "",
        markdown_table(["run", "mean dynamic"] + list(META_CLASSES), bucket_rows),
        "",
        markdown_table(["meta-class", "dynamic / static points"], points),
        "",
        "## Error against distance",
        "",
        "Every labelled non-ground point of t0, by x-y distance from the ego vehicle (ego frame t0), against this "
        "project's labels; beyond av2's 50 m box only models predict (a submission holds no rows there, so its "
        "residual is 0, like the baseline's).",
        "",
        _distance_table(summary),
        "",
        "## Runs",
        "",
        markdown_table(["run", "reference", "predictions", "trained by"],
               [[r.name, f"`{r.reference}`", r.source, f"`train/{r.train_artifact.name}`" if r.train_artifact else "–"]
                for r in runs]),
        "",
        "## Figures",
        "",
    ]
    for name, path in figures:
        lines += [f"### {name}", "", f"![{name}]({path.relative_to(root).as_posix()})", ""]
    return "\n".join(lines)


def _bev_pairs(data_path: Path, evaluated: dict[str, set[int]], count: int) -> list[tuple[str, str, int]]:
    """``count`` evaluated pairs spread over the split: (pairs file, log_id, t0)."""
    index = read_index(data_path)
    chosen = [(str(file), str(log_id), int(t0)) for file, log_id, t0 in zip(index["file"], index["log_id"], index["timestamp_ns_0"])
              if int(t0) in evaluated.get(str(log_id), ())]
    if not chosen or count == 0:
        return []
    picks = np.unique(np.linspace(0, len(chosen) - 1, min(count, len(chosen))).round().astype(int))
    return [chosen[i] for i in picks]


def _pair_time(data_path: Path, log_id: str, t0: int) -> str:
    """``pair 12 at 1.20 s``: the pair's place in its log and its time from the log's first sweep."""
    starts = [int(t) for t in sorted(pairs_by_log(read_index(data_path)).get(log_id, [t0]))]
    return f"pair {starts.index(t0)} at {(t0 - starts[0]) / 1e9:.2f} s" if t0 in starts else f"t0 = {t0}"


def _bev_figures(
    figures_dir: Path, runs: list[EvaluatedRun], data_path: Path, evaluated: dict[str, set[int]], count: int
) -> list[tuple[str, Path]]:
    """Per drawn pair: the labels and each run's prediction, the baseline's and each run's error, and the first two
    runs' error difference (:func:`bev_comparison_rows`); the points no metric scores drawn dim beneath."""
    figures = []
    shown = [run for run in runs if run.reference != EGO_MOTION]  # the baseline is the row of errors it heads
    for file, log_id, t0 in _bev_pairs(data_path, evaluated, count):
        pair = read_pair(data_path / file, str(t0), parts=LABELS_ONLY)
        labelled = pair.require_labels()
        points = evaluation_points_of(pair)
        use = points.evaluated & labelled.is_valid
        labels = labelled.flow_residual_m[use]
        predictions = []
        for run in shown:
            with log_predictions(run, log_id) as reader:
                predictions.append((run.name, reader.read(pair, points).residual_m[use], run.grid_xy_m))
        rows = bev_comparison_rows(labels, EGO_MOTION, predictions)
        out = figures_dir / f"bev_{log_id}_{t0}.png"
        when = _pair_time(data_path, log_id, t0)
        bev_flow_figure(out, points.points_ego0_m[use], rows, f"log {log_id[:8]}, {when} (bird's-eye view, ego frame t0)",
                        full_speed_m=scene_speed_scale(labels), focus_xy_m=moving_focus(points.points_ego0_m[use], labels),
                        unscored_ego0_m=points.points_ego0_m[~use])
        figures.append((f"Bird's-eye view: log {log_id[:8]}, {when}", out))
    return figures
