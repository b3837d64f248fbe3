"""Benchmark the pseudolabel stage against preprocess on the same synthetic logs; prints one JSON object.

Also measures DUFOMap's dynamic label against the synthetic truth (the labels the generator's motion gives),
per av2 class and per speed band: precision and recall of "dynamic" (‖residual‖ >= 0.05 m per pair).

    python bench/pseudolabel.py [--logs 3] [--sweeps 20] [--azimuth 600]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from av2.evaluation.scene_flow.constants import CATEGORY_TO_INDEX

from deflow_pipeline.contracts.pairs import iter_pairs
from deflow_pipeline.contracts.pseudolabels import open_pseudolabels_file
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.pseudolabel import PseudolabelConfig, pseudolabel
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

SPEED_BANDS_MPS = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, float("inf")))
NAMES = {index: name for name, index in CATEGORY_TO_INDEX.items()}


def _rates(dynamic: np.ndarray, truth: np.ndarray) -> dict[str, float | int]:
    hits = int((dynamic & truth).sum())
    return {"points": int(truth.sum()), "precision": round(hits / max(int(dynamic.sum()), 1), 3),
            "recall": round(hits / max(int(truth.sum()), 1), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logs", type=int, default=3)
    parser.add_argument("--sweeps", type=int, default=20)
    parser.add_argument("--azimuth", type=int, default=600)
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="bench-pseudolabel-"))
    generator = {"seed": 9, "logs": {"val": args.logs}, "sweeps_per_log": args.sweeps, "num_moving_agents": 24,
                 "lidar": {"azimuth_steps": args.azimuth}}
    (folder / "manifest.yaml").write_text(yaml.safe_dump({"schema_version": 1, "datasets": {"b": {"kind": "synthetic", "generator": generator}}}))
    workspace = Workspace.at(Store(folder / "store"), folder / "manifest.yaml")
    synth("b", workspace)
    started = time.perf_counter()
    data = preprocess(PreprocessConfig(dataset="b", split="val"), workspace)
    preprocess_s = time.perf_counter() - started
    started = time.perf_counter()
    labels = pseudolabel(PseudolabelConfig(data="b/val"), workspace)
    pseudolabel_s = time.perf_counter() - started
    records = [json.loads(path.read_text())["details"] for path in sorted((labels.artifact_path / "items").glob("*.json"))]
    pairs = sum(r["num_pairs"] for r in records)
    dynamic_all, truth_all, category_all, speed_all = [], [], [], []
    for path in sorted((data.artifact_path / "data").glob("*.h5")):
        with open_pseudolabels_file(labels.artifact_path / "data" / path.name) as handle:
            for pair in iter_pairs(path):
                assert pair.labels is not None
                valid = pair.labels.is_valid
                speed = np.linalg.norm(pair.labels.flow_residual_m, axis=1)[valid] * 10  # m/s
                dynamic_all.append(handle[pair.group_name]["pc0_dynamic"][()][valid] > 0)
                truth_all.append(speed >= 0.5)
                category_all.append(pair.labels.category[valid])
                speed_all.append(speed)
    dynamic, truth, category, speed = (np.concatenate(v) for v in (dynamic_all, truth_all, category_all, speed_all))
    by_class = {NAMES[int(c)]: _rates(dynamic[category == c], truth[category == c]) for c in np.unique(category[truth])}
    by_speed = {f"{low:g}-{high:g} m/s": {"points": int(((speed >= low) & (speed < high)).sum()),
                                         "recall": round(float(dynamic[(speed >= low) & (speed < high)].mean()), 3)}
                for low, high in SPEED_BANDS_MPS if ((speed >= low) & (speed < high)).any()}
    print(json.dumps({
        "benchmark": "pseudolabel",
        "logs": args.logs, "sweeps_per_log": args.sweeps, "pairs": pairs,
        "points_per_pc0": round(float(np.mean([len(d) for d in dynamic_all])), 0),
        "preprocess_s_per_pair": round(preprocess_s / pairs, 4),
        "pseudolabel_s_per_pair": round(pseudolabel_s / pairs, 4),
        "dufomap_s_per_pair": round(sum(r["dufomap_s"] for r in records) / pairs, 4),
        "hdbscan_s_per_pair": round(sum(r["cluster_s"] for r in records) / pairs, 4),
        "dynamic_label": {"all": _rates(dynamic, truth), "static_points_called_dynamic": round(float(dynamic[~truth].mean()), 4),
                          "by_class": by_class, "recall_by_speed": by_speed},
    }, indent=2))


if __name__ == "__main__":
    main()
