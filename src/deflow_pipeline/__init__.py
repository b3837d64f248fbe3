"""deflow-pipeline: raw Argoverse 2 lidar logs to DeFlow scene-flow models and official metric reports."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from deflow_pipeline.version import __version__

if TYPE_CHECKING:
    from deflow_pipeline.inference.api import FlowPrediction, predict


def __getattr__(name: str) -> Any:
    # ``deflow_pipeline.predict`` without importing torch for ``import deflow_pipeline`` alone.
    if name in ("predict", "FlowPrediction"):
        from deflow_pipeline.inference import api

        return getattr(api, name)
    raise AttributeError(f"module 'deflow_pipeline' has no attribute {name!r}")


__all__ = ["FlowPrediction", "__version__", "predict"]
