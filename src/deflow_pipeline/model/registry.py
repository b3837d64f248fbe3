"""The models by name: the network a model config builds (``name`` absent: DeFlow or FastFlow3D; ``deltaflow``). Every
model takes ``(pc0, pc0_batch, pc1, pc1_batch, batch_size, history)`` in the ego frame of t1 (``history``: the frames
before pc0, oldest first) and returns a ``ModelOutput``, each pc0 point's residual flow.
"""

from __future__ import annotations

from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig
from deflow_pipeline.model.deflow import SceneFlowModel
from deflow_pipeline.model.deltaflow import DeltaFlow

FlowModel = SceneFlowModel | DeltaFlow


def build_model(config: ModelConfig | DeltaFlowConfig) -> FlowModel:
    if isinstance(config, DeltaFlowConfig):
        return DeltaFlow(config)
    return SceneFlowModel(config)


__all__ = ["FlowModel", "build_model"]
