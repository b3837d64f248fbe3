"""The metrics' names, as results, reports and configs spell them (av2 names its per-frame metrics by an enum,
``SceneFlowMetricType``; these are the summaries'): av2's result names for the 2023 challenge's metrics (the
keys of ``av2.evaluation.scene_flow.eval.results_to_dict``), ours for the 2024 challenge's mean. A ``StrEnum``:
each member is its string, so metrics.json, the CSV and the configs read the same as before there was one.

Imports nothing: best.pt's metric (settings/training.py), the metrics and the report read it.
"""

from __future__ import annotations

from enum import StrEnum


class MetricName(StrEnum):
    EPE_3WAY = "EPE 3-Way Average"
    EPE_FOREGROUND_DYNAMIC = "EPE/Foreground/Dynamic"
    EPE_FOREGROUND_STATIC = "EPE/Foreground/Static"
    EPE_BACKGROUND_STATIC = "EPE/Background/Static"
    DYNAMIC_IOU = "Dynamic IoU"
    ACCURACY_RELAX_FOREGROUND_DYNAMIC = "Accuracy Relax/Foreground/Dynamic"
    ACCURACY_STRICT_FOREGROUND_DYNAMIC = "Accuracy Strict/Foreground/Dynamic"
    #: The 2024 challenge's mean dynamic normalized EPE over its classes (lower is better).
    BUCKETED_DYNAMIC_NORMALIZED_EPE = "Bucketed Mean Dynamic Normalized EPE"


__all__ = ["MetricName"]
