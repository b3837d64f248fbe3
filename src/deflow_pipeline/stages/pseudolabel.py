"""The pseudolabel stage: SeFlow's self-supervision labels for every pair of a preprocess artifact, from the store
alone (whole sweeps, poses, the lidar's mounting; never a flow label). Per log: one DUFOMap map, each kept point
dynamic or static, HDBSCAN clusters of each sweep's dynamic points, ``data/<log_id>.h5``; a log that fails fails alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from deflow_pipeline.config import canonical_json
from deflow_pipeline.contracts.pairs import EGO_SE3_UP_LIDAR_ATTR, open_pairs_file, read_index, read_sweep
from deflow_pipeline.contracts.pseudolabels import PairPseudoLabels, write_log_pseudolabels
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.kernel import ItemResult, RunOptions, Stage, StageRun, Target, run_stage
from deflow_pipeline.labelling.dufomap_labels import label_log
from deflow_pipeline.references import Request, resolve_pseudolabel
from deflow_pipeline.settings.extras import installed
from deflow_pipeline.specs import PseudolabelConfig
from deflow_pipeline.store import InputArtifact, ItemStatus, Manifest, atomic_path, remove_temporaries
from deflow_pipeline.version import code_version, package_version
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class PseudolabelPlan:
    config: PseudolabelConfig
    data: InputArtifact
    index: pd.DataFrame
    file_attrs: dict[str, Any]


class PseudolabelStage(Stage[PseudolabelConfig, PseudolabelPlan]):
    name = "pseudolabel"
    config_type = PseudolabelConfig
    parallel = True

    resolve = staticmethod(resolve_pseudolabel)

    def open(self, request: Request, workspace: Workspace) -> Target[PseudolabelPlan]:
        _require_packages()
        config: PseudolabelConfig = request.config
        data = request.inputs["data"]
        index = read_index(data.path)
        artifact = workspace.store.open(request.spec)
        attrs = {"artifact_id": artifact.id, "data_artifact": data.id,
                 "config": canonical_json(config.identity()), "code_version": canonical_json(code_version()),
                 "dufomap_version": package_version("dufomap"), "hdbscan_version": package_version("hdbscan")}
        plan = PseudolabelPlan(config, data, index, attrs)
        return Target(artifact, tuple(sorted(set(index["log_id"]))), plan)

    def run_item(self, target: Target[PseudolabelPlan], item: str) -> ItemResult:
        plan, artifact = target.context, target.artifact
        output = artifact.path / "data" / f"{item}.h5"
        remove_temporaries([output, artifact.item_record_path(item)])
        file = plan.data.path / str(plan.index.loc[plan.index["log_id"] == item, "file"].iloc[0])
        with open_pairs_file(file) as handle:
            mounting = handle.attrs.get(EGO_SE3_UP_LIDAR_ATTR)
            if mounting is None:
                raise InputError(file, f"holds no lidar mounting ({EGO_SE3_UP_LIDAR_ATTR}: an import of the authors' files has "
                                       "none): DUFOMap casts its rays from the lidar")
            records = [read_sweep(file, int(name), handle)[0] for name in sorted(handle, key=int)]
        config = plan.config
        sweeps, timing = label_log(file, records, SE3.from_matrix(np.asarray(mounting, dtype=np.float64)), config.dufomap,
                                   config.clustering, config.min_sweeps, config.dufomap_threads)
        by_time = {labels.timestamp_ns: labels for labels in sweeps}
        rows = {record.timestamp_ns: record.row_index for record in records}
        log_pairs = plan.index[plan.index["log_id"] == item]
        results = [PairPseudoLabels(t0, by_time[t0].dynamic[rows[t0]], by_time[t0].cluster[rows[t0]],
                                    by_time[t1].dynamic[rows[t1]], by_time[t1].cluster[rows[t1]])
                   for t0, t1 in zip(log_pairs["timestamp_ns_0"].astype(int), log_pairs["timestamp_ns_1"].astype(int))]
        with atomic_path(output) as tmp:
            write_log_pseudolabels(tmp, {**plan.file_attrs, "log_id": item}, results)
        points = sum(len(r.pc0_dynamic) for r in results)
        details = {
            "num_pairs": len(results),
            "pc0_points": points,
            "pc0_dynamic_share": round(sum(int(r.pc0_dynamic.sum()) for r in results) / max(points, 1), 6),
            "pc0_clustered_share": round(sum(int((r.pc0_cluster > 0).sum()) for r in results) / max(points, 1), 6),
            "clusters_per_sweep": round(float(np.mean([len(np.unique(s.cluster[s.cluster > 0])) for s in sweeps])), 3),
            "dufomap_s": round(timing.dufomap_s, 3),
            "cluster_s": round(timing.cluster_s, 3),
        }
        return [output], details

    def summarize(self, target: Target[PseudolabelPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        done = [state.details for state in manifest.items.values() if state.status == ItemStatus.DONE]
        if not done:
            return "", [], {}
        pairs = sum(d.get("num_pairs", 0) for d in done)
        share = sum(d.get("pc0_dynamic_share", 0.0) * d.get("pc0_points", 0) for d in done) / max(sum(d.get("pc0_points", 0) for d in done), 1)
        seconds = sum(d.get("dufomap_s", 0.0) + d.get("cluster_s", 0.0) for d in done)
        return f"{pairs} pairs", [f"DUFOMap dynamic: {share:.2%} of the pc0 points; {seconds / max(pairs, 1):.3f} s/pair "
                                  f"(DUFOMap and HDBSCAN)"], {"pairs": pairs}


def _require_packages() -> None:
    # Found, not imported: DUFOMap's native logging is set as it loads (labelling/dufomap_labels.py), at first use.
    for module, package in (("dufomap", "dufomap"), ("hdbscan", "hdbscan")):
        if not installed(module):
            raise ConfigError(f"the pseudolabel stage needs the {package} package: pip install 'deflow-pipeline[seflow]' "
                              "(or `make pseudolabel`, which installs it)") from None


def pseudolabel(config: PseudolabelConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Pseudo-label this shard's logs of ``config.data``; skip logs already done unless ``force``."""
    return run_stage(PseudolabelStage(), config, workspace or Workspace.at(), options)


__all__ = ["PseudolabelConfig", "PseudolabelStage", "pseudolabel"]
