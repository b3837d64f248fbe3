"""Runs of several evaluations side by side (an ablation's runs, evaluated one by one): one row per run and
evaluation, from each eval artifact's metrics.json; nothing is evaluated again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from deflow_pipeline.evaluation.report import markdown_table
from deflow_pipeline.evaluation.summary import METRICS_FILE, EvalSummary
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.specs import EGO_MOTION
from deflow_pipeline.store import Store, readable_name

#: The columns compared: the paper's table, and the 2024 challenge's metric.
COMPARED = (MetricName.EPE_3WAY, MetricName.EPE_FOREGROUND_DYNAMIC, MetricName.EPE_FOREGROUND_STATIC,
            MetricName.EPE_BACKGROUND_STATIC, MetricName.DYNAMIC_IOU, MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE)


def compare_evaluations(eval_ids: Sequence[str], store: Store) -> pd.DataFrame:
    """One row per run of each evaluation, in the order given; the ego-motion baseline once per data and subset (its
    numbers are the same in every evaluation of them). An evaluation that read incomplete inputs says so in each row."""
    rows, baselines = [], set()
    for eval_id in eval_ids:
        path = store.find("eval", eval_id)
        summary = EvalSummary.read(path / METRICS_FILE)
        for run in summary.runs:
            if run.reference == EGO_MOTION:
                if (summary.data_artifact, summary.subset) in baselines:
                    continue
                baselines.add((summary.data_artifact, summary.subset))
            values = {**run.official, MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE: run.bucketed.mean_dynamic_normalized_epe}
            rows.append({"run": run.name, "eval": summary.eval_artifact, "eval_name": readable_name(path),
                         "incomplete_inputs": "; ".join(summary.incomplete_inputs), "data": summary.data_artifact,
                         "subset": summary.subset, "pairs": summary.evaluated_pairs, "train_artifact": run.train_artifact or "",
                         **{str(metric): values.get(metric, math.nan) for metric in COMPARED}})
    return pd.DataFrame(rows)


def comparison_markdown(frame: pd.DataFrame) -> str:
    """The table; an evaluation by its name and id, marked where it read incomplete inputs (``--allow-incomplete``)."""
    header = ["run", "train", "eval", "data", "subset", "pairs", *[str(metric) for metric in COMPARED]]
    table = markdown_table(header, [[
        str(row["run"]), f"`{row['train_artifact']}`" if row["train_artifact"] else "–",
        (f"{row['eval_name']} " if row["eval_name"] else "") + f"`{row['eval']}`" + (" ⚠ incomplete inputs" if row["incomplete_inputs"] else ""),
        f"`{row['data']}`", str(row["subset"]), str(row["pairs"]), *[f"{row[str(metric)]:.4f}" for metric in COMPARED]]
        for _, row in frame.iterrows()])
    warnings = sorted({f"- `{row['eval']}` read incomplete inputs (`--allow-incomplete`): {row['incomplete_inputs']}"
                       for _, row in frame.iterrows() if row["incomplete_inputs"]})
    return "\n".join([table, *(["", *warnings] if warnings else [])])


def write_comparison(frame: pd.DataFrame, csv_path: Path) -> Path:
    """The table as CSV at ``csv_path``; a path that cannot be written is a ConfigError naming it."""
    from deflow_pipeline.errors import ConfigError
    from deflow_pipeline.store import atomic_path

    try:
        with atomic_path(Path(csv_path)) as tmp:
            frame.to_csv(tmp, index=False)
    except OSError as error:
        raise ConfigError(f"--csv {csv_path}: cannot write there ({error.strerror or error})") from None
    return Path(csv_path)


__all__ = ["COMPARED", "compare_evaluations", "comparison_markdown", "write_comparison"]
