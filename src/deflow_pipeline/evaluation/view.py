"""``deflow-pipeline view``: an evaluation's pairs in the rerun 3-D viewer, the labels beside every run's flow, written
under ``<eval artifact>/view/`` (about 6 MB a pair) from what the eval artifact names; it prints the command that
opens it (a display is needed for that).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from deflow_pipeline.contracts.pairs import LABELS_ONLY, pairs_by_log, read_index, read_pair
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.evaluation.figures import ERROR_COLOURS, MAX_ERROR_M, flow_colours, scene_speed_scale
from deflow_pipeline.evaluation.run_predictions import log_predictions
from deflow_pipeline.evaluation.summary import METRICS_FILE, EvalSummary, EvaluatedRun, PredictedRun, SubmittedRun
from deflow_pipeline.metrics.official import evaluated_pairs
from deflow_pipeline.metrics.scoring import evaluation_points_of
from deflow_pipeline.settings.training import Subset
from deflow_pipeline.store import Store, atomic_path

VIEW_DIR = "view"


def evaluated_runs(summary: EvalSummary, store: Store) -> list[EvaluatedRun]:
    """The runs of an evaluation as its metrics.json names them: infer artifacts, or submission archives."""
    runs: list[EvaluatedRun] = []
    for run in summary.runs:
        if run.is_submission:
            runs.append(SubmittedRun(run.name, run.reference, Path(run.reference)))
        else:
            train = store.root / "train" / run.train_artifact if run.train_artifact else None
            runs.append(PredictedRun(run.name, run.reference, store.find("infer", run.infer_artifact), train))
    return runs


def write_view(store: Store, eval_id: str, pair: int | None = None, max_pairs: int = 10) -> tuple[Path, int]:
    """A recording of pair ``pair`` (its place in the data's index, from 0) or of ``max_pairs`` pairs spread over
    the split; returns its path and how many pairs it holds."""
    artifact = store.find("eval", eval_id)
    summary = EvalSummary.read(artifact / METRICS_FILE)
    data_path = store.find("preprocess", summary.data_artifact)
    index = read_index(data_path)
    rows = list(zip(index["file"].astype(str), index["log_id"].astype(str), index["timestamp_ns_0"].astype(int)))
    # The pairs it scored, which are those predicted for it (an official-subset eval's predictions hold no other).
    scored = evaluated_pairs(pairs_by_log(index), Subset.OFFICIAL) if summary.subset == Subset.OFFICIAL else None
    if pair is not None:
        if not 0 <= pair < len(rows):
            raise ConfigError(f"--pair {pair}: the data {summary.data_artifact} has pairs 0 to {len(rows) - 1}")
        if scored is not None and rows[pair][2] not in scored.get(rows[pair][1], set()):
            raise ConfigError(f"--pair {pair}: eval {eval_id} scored the official subset, and pair {pair} is not in it: "
                              f"give one of {[k for k, row in enumerate(rows) if row[2] in scored.get(row[1], set())][:10]}")
        chosen, name = [rows[pair]], f"pair-{pair}.rrd"
    else:
        if scored is not None:
            rows = [row for row in rows if row[2] in scored.get(row[1], set())]
        picks = np.unique(np.linspace(0, len(rows) - 1, min(max_pairs, len(rows))).round().astype(int))
        chosen, name = [rows[k] for k in picks], f"pairs-{len(picks)}.rrd"
    (artifact / VIEW_DIR).mkdir(exist_ok=True)
    return rerun_recording(artifact / VIEW_DIR / name, evaluated_runs(summary, store), data_path, chosen)


def rerun_entity(name: str) -> str:
    """A run name as one rerun entity-path part (rerun reserves '/', '@', '.' and more)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name)


def rerun_recording(path: Path, runs: list[EvaluatedRun], data_path: Path, chosen: list[tuple[str, str, int]]) -> tuple[Path, int]:
    """A rerun-sdk recording of the ``chosen`` pairs (pairs file, log_id, t0): pc0 coloured by its labels, pc1,
    the labelled and every run's predicted flow as arrows, and each run's end-point error on the scored points
    (``error/<run>``, the report's error colours), a time step per pair."""
    import rerun as rr  # the 'viewer' extra: the command checks it is installed

    recording = rr.RecordingStream("deflow-pipeline-eval")
    for frame, (file, log_id, t0) in enumerate(chosen):
        pair = read_pair(data_path / file, str(t0), parts=LABELS_ONLY)
        labelled = pair.require_labels()
        labels = labelled.flow_residual_m
        points = evaluation_points_of(pair)
        scored = points.evaluated & labelled.is_valid
        recording.set_time("pair", sequence=frame)
        recording.log("pc0", rr.Points3D(pair.pc0_ego1_m, colors=flow_colours(labels, scene_speed_scale(labels))))
        recording.log("pc1", rr.Points3D(pair.pc1_ego1_m, colors=[120, 120, 120]))
        recording.log("flow/labels", rr.Arrows3D(origins=pair.pc0_ego1_m, vectors=labels))
        for run in runs:
            with log_predictions(run, log_id) as reader:
                predicted = reader.read(pair, points).residual_m
            recording.log(f"flow/{rerun_entity(run.name)}", rr.Arrows3D(origins=pair.pc0_ego1_m, vectors=predicted))
            error = np.clip(np.linalg.norm(predicted[scored] - labels[scored], axis=1) / MAX_ERROR_M, 0, 1)
            recording.log(f"error/{rerun_entity(run.name)}", rr.Points3D(pair.pc0_ego1_m[scored], colors=ERROR_COLOURS(error)[:, :3]))
    with atomic_path(path) as tmp:
        recording.save(str(tmp))
    return path, len(chosen)


__all__ = ["VIEW_DIR", "evaluated_runs", "rerun_entity", "write_view"]
