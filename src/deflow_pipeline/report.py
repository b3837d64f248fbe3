"""The eval artifact's readable outputs: metrics.json, metrics.csv, report.md and its figures."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from deflow_pipeline.errors import PipelineError
from deflow_pipeline.figures import bev_flow_figure, error_by_distance_figure, flow_colours, training_curves_figure
from deflow_pipeline.metrics.bucketed import META_CLASSES
from deflow_pipeline.metrics.official import HEADLINE, evaluation_points
from deflow_pipeline.metrics_log import read_metrics
from deflow_pipeline.pairs import read_index, read_pair
from deflow_pipeline.predictions import open_predictions_file, read_prediction
from deflow_pipeline.specs import EGO_MOTION, EvalConfig
from deflow_pipeline.store import atomic_path, atomic_write_text
from deflow_pipeline.summary import METRICS_FILE, EvalSummary, EvaluatedRun

#: The paper's column names for av2's results.
PAPER_COLUMNS = {
    "EPE 3-Way Average": "EPE 3-way", "EPE/Foreground/Dynamic": "EPE FD", "EPE/Background/Static": "EPE BS",
    "EPE/Foreground/Static": "EPE FS", "Dynamic IoU": "Dynamic IoU",
    "Accuracy Relax/Foreground/Dynamic": "AccRelax FD", "Accuracy Strict/Foreground/Dynamic": "AccStrict FD",
}  # fmt: skip
PUBLISHED = {"DeFlow (paper, AV2 test)": {"EPE 3-Way Average": 0.0534, "EPE/Foreground/Dynamic": 0.1340,
                                          "EPE/Background/Static": 0.0029, "EPE/Foreground/Static": 0.0232,
                                          "Dynamic IoU": 0.6289}}  # fmt: skip


def _number(value: Any, digits: int = 4) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def metrics_frame(summary: EvalSummary) -> pd.DataFrame:
    """One row per run: every av2 result and the bucketed summary (metrics.csv)."""
    rows = []
    for run in summary.runs:
        row = {"run": run.name, "infer_artifact": run.infer_artifact, **run.official,
               "Bucketed mean dynamic normalized EPE": run.bucketed.mean_dynamic_normalized_epe,
               "Bucketed mean static EPE": run.bucketed.mean_static_epe}
        for meta, values in run.bucketed.classes.items():
            row[f"Bucketed/{meta}/static EPE"] = values.static_epe
            row[f"Bucketed/{meta}/dynamic normalized EPE"] = values.dynamic_normalized_epe
        rows.append(row)
    return pd.DataFrame(rows)


def write_report(
    artifact_path: Path, summary: EvalSummary, runs: list[EvaluatedRun], config: EvalConfig, data_path: Path,
    evaluated: dict[str, set[int]],
) -> list[Path]:
    """Write the summary files and figures into the eval artifact; return their paths."""
    figures_dir = artifact_path / "figures"
    written = [artifact_path / METRICS_FILE, artifact_path / "metrics.csv"]
    summary.write(written[0])
    frame = metrics_frame(summary)
    atomic_write_text(written[1], frame.to_csv(index=False))

    figures: list[tuple[str, Path]] = []
    for name, path in _bev_figures(figures_dir, runs, data_path, evaluated, config.bev_pairs):
        figures.append((name, path))
    figures.append(("Error against distance", error_by_distance_figure(figures_dir / "error_by_distance.png",
                                                                        list(summary.runs), config.distance_bin_m)))
    curves = {run.name: read_metrics(run.train_artifact) for run in runs if run.train_artifact is not None}
    curves = {name: entries for name, entries in curves.items() if entries}
    if curves:
        figures.append(("Training curves", training_curves_figure(figures_dir / "training_curves.png", curves)))
    written += [path for _, path in figures]
    if config.rerun:
        written.append(_rerun_recording(artifact_path / "recording.rrd", runs, data_path, evaluated))

    report = artifact_path / "report.md"
    atomic_write_text(report, _markdown(summary, runs, figures, artifact_path))
    written.append(report)
    return written


def _markdown(summary: EvalSummary, runs: list[EvaluatedRun], figures: list[tuple[str, Path]], root: Path) -> str:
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
        f"({'av2 official subset: every 5th pair of the split' if summary.subset == 'official' else 'every pair'}), "
        f"{entries[0].evaluated_points if entries else 0:,} evaluated points (non-ground, |x|, |y| ≤ 50 m, valid label).",
        f"Metrics by av2 {summary.av2_version}'s own functions (`av2.evaluation.scene_flow.eval`), point-weighted over "
        "all frames, flows rounded to float16 as in the official files. Eval artifact "
        f"`{summary.eval_artifact}`, code {summary.code_version.get('git_commit', '?')}.",
        "",
        "## AV2 2023 challenge metrics (the paper's table)",
        "",
        "EPE in metres (lower is better), Dynamic IoU and accuracies as fractions (higher is better). "
        "The published row is the paper's AV2 **test** result, for scale only: it is not this data.",
        "",
        _table(["run"] + [f"{PAPER_COLUMNS[k]}" for k in HEADLINE], paper_rows),
        "",
        "### Close (|x|, |y| ≤ 35 m) and far",
        "",
        _table(["run", "subset", "EPE close", "EPE far", "AccStrict", "AccRelax", "angle error (rad)"], breakdown_rows),
        "",
        "## AV2 2024 challenge metric: bucketed normalized EPE",
        "",
        "Per meta-class: dynamic normalized EPE / static EPE (m). Points within ||xy||∞ < 35 m. "
        "Lower is better; the ego-motion baseline's dynamic score is 1 by construction.",
        "",
        _table(["run", "mean dynamic"] + list(META_CLASSES), bucket_rows),
        "",
        _table(["meta-class", "dynamic / static points"], points),
        "",
        "## Runs",
        "",
        _table(["run", "reference", "predictions", "trained by"],
               [[r.name, f"`{r.reference}`", f"`infer/{r.infer_path.name}`", f"`train/{r.train_artifact.name}`" if r.train_artifact else "–"]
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
    chosen = [(row.file, row.log_id, int(row.timestamp_ns_0)) for row in index.itertuples()
              if int(row.timestamp_ns_0) in evaluated.get(row.log_id, ())]
    if not chosen or count == 0:
        return []
    picks = np.unique(np.linspace(0, len(chosen) - 1, min(count, len(chosen))).round().astype(int))
    return [chosen[i] for i in picks]


def _bev_figures(
    figures_dir: Path, runs: list[EvaluatedRun], data_path: Path, evaluated: dict[str, set[int]], count: int
) -> list[tuple[str, Path]]:
    figures = []
    models = [run for run in runs if run.reference != EGO_MOTION] or runs[:1]
    for file, log_id, t0 in _bev_pairs(data_path, evaluated, count):
        pair = read_pair(data_path / file, str(t0))
        assert pair.flow_residual_m is not None and pair.flow_is_valid is not None
        assert pair.pc0_ego0_m is not None and pair.ego1_SE3_ego0_av2 is not None
        points = evaluation_points(pair.pc0_ego0_m, pair.ego1_SE3_ego0_av2)
        use = points.evaluated & pair.flow_is_valid
        panels: list[tuple[str, Any, str]] = [("labels (residual flow)", pair.flow_residual_m[use], "flow")]
        for run in models:
            path = run.infer_path / "data" / f"{log_id}.h5"
            with open_predictions_file(path) as handle:
                predicted = read_prediction(path, str(t0), handle).flow_residual_m[use]
            panels.append((f"{run.name}: prediction", predicted, "flow"))
            panels.append((f"{run.name}: error", np.linalg.norm(predicted - pair.flow_residual_m[use], axis=1), "error"))
        out = figures_dir / f"bev_{log_id}_{t0}.png"
        bev_flow_figure(out, points.points_ego0_m[use], panels, f"log {log_id}, t0 = {t0} (bird's-eye view, ego frame t0)")
        figures.append((f"Bird's-eye view: {log_id} at {t0}", out))
    return figures


def rerun_entity(name: str) -> str:
    """A run name as one rerun entity-path part (rerun reserves '/', '@', '.' and more)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name)


def _rerun_recording(path: Path, runs: list[EvaluatedRun], data_path: Path, evaluated: dict[str, set[int]]) -> Path:
    """A rerun-sdk recording of the evaluated pairs: points, labelled and predicted flow as arrows."""
    try:
        import rerun as rr  # optional: the 'viewer' extra
    except ImportError:
        raise PipelineError("eval rerun: true needs the rerun-sdk package: pip install rerun-sdk") from None

    recording = rr.RecordingStream("deflow-pipeline-eval")
    for frame, (file, log_id, t0) in enumerate(_bev_pairs(data_path, evaluated, 10**9)):
        pair = read_pair(data_path / file, str(t0))
        assert pair.flow_residual_m is not None
        recording.set_time("pair", sequence=frame)
        recording.log("pc0", rr.Points3D(pair.pc0_ego1_m, colors=flow_colours(pair.flow_residual_m)))
        recording.log("pc1", rr.Points3D(pair.pc1_ego1_m, colors=[120, 120, 120]))
        recording.log("flow/labels", rr.Arrows3D(origins=pair.pc0_ego1_m, vectors=pair.flow_residual_m))
        for run in runs:
            prediction_path = run.infer_path / "data" / f"{log_id}.h5"
            with open_predictions_file(prediction_path) as handle:
                predicted = read_prediction(prediction_path, str(t0), handle).flow_residual_m
            recording.log(f"flow/{rerun_entity(run.name)}", rr.Arrows3D(origins=pair.pc0_ego1_m, vectors=predicted))
    with atomic_path(path) as tmp:
        recording.save(str(tmp))
    return path
