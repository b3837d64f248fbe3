"""The round trip through the authors' layout, scored: the ego-motion baseline's av2 metrics on the original store and
on its export-osf files imported back, in each export frame, and on an up_lidar file without the lidar's mounting
(as their released files). Prints one JSON object.

    python bench/osf_round_trip.py [--dataset av2-sample] [--split val] [--manifest data_manifest.yaml]

The default is the real excerpt in this repository; any dataset of the manifest works (a synthetic one is generated).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import h5py
import yaml

from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.osf import export_osf
from deflow_pipeline.references import resolve_data
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.infer import InferConfig, infer
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

SHOWN = (MetricName.EPE_3WAY, MetricName.EPE_BACKGROUND_STATIC, MetricName.EPE_FOREGROUND_STATIC, MetricName.EPE_FOREGROUND_DYNAMIC)


def baseline(workspace: Workspace, data: str) -> dict[str, Any]:
    cpu = RunOptions(device="cpu")
    infer(InferConfig(data=data, checkpoint="ego-motion"), workspace, cpu)
    run = evaluate(EvalConfig(data=data, subset="all", bev_pairs=0), workspace, cpu)  # type: ignore[arg-type]
    scored = run.details["summary"].runs[0]
    return {"evaluated_points": scored.evaluated_points, **{str(name): scored.official[name] for name in SHOWN}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="av2-sample")
    parser.add_argument("--split", default="val")
    parser.add_argument("--manifest", type=Path, default=Path(__file__).resolve().parent.parent / "data_manifest.yaml")
    args = parser.parse_args()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        workspace = Workspace.at(Store(root / "store"), args.manifest)
        if workspace.dataset(args.dataset, must_exist=False).kind == "synthetic":
            synth(args.dataset, workspace)
        preprocess(PreprocessConfig(dataset=args.dataset, split=args.split), workspace)
        results["original"] = baseline(workspace, f"{args.dataset}/{args.split}")
        document = yaml.safe_load(args.manifest.read_text())
        for entry in document["datasets"].values():
            if "root" in entry:
                entry["root"] = str((args.manifest.parent / entry["root"]).resolve())
        for frame in ("ego", "up_lidar", "up_lidar without its mounting"):
            out = root / frame.replace(" ", "-")
            export_osf(resolve_data(f"{args.dataset}/{args.split}", workspace), out, frame.split()[0])  # type: ignore[arg-type]
            if frame != frame.split()[0]:
                for path in (out / args.split).glob("*.h5"):
                    with h5py.File(path, "r+") as handle:
                        del handle.attrs["ego_SE3_up_lidar"]
            document["datasets"]["round-trip"] = {"kind": "osf-h5", "root": str(out), "splits": [args.split]}
            manifest = root / f"{out.name}.yaml"
            manifest.write_text(yaml.safe_dump(document))
            imported = Workspace.at(Store(root / f"store-{out.name}"), manifest)
            made = preprocess(PreprocessConfig(dataset="round-trip", split=args.split), imported)
            results[f"import of the {frame} export"] = baseline(imported, f"round-trip/{args.split}") | {
                "points_frame": sorted({str(state.details.get("points_frame")) for state in made.manifest.items.values()}),
                "notes": list(made.notes)}
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
