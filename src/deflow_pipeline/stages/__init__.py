"""The stages, each a :class:`deflow_pipeline.kernel.Stage` run by :func:`deflow_pipeline.kernel.run_stage`.

Importing a stage module loads what it needs (torch, av2); this registry imports them on first use, so the
command line stays quick for commands that need none.
"""

from __future__ import annotations

import importlib
from typing import Any

from deflow_pipeline.kernel import Stage

#: Stage name → (module, class): the order a pipeline runs them.
_STAGES = {
    "synth": ("deflow_pipeline.stages.synth", "SynthStage"),
    "preprocess": ("deflow_pipeline.stages.preprocess", "PreprocessStage"),
    "pseudolabel": ("deflow_pipeline.stages.pseudolabel", "PseudolabelStage"),
    "train": ("deflow_pipeline.stages.train", "TrainStage"),
    "infer": ("deflow_pipeline.stages.infer", "InferStage"),
    "eval": ("deflow_pipeline.stages.eval", "EvalStage"),
}
STAGE_NAMES = tuple(_STAGES)


def get_stage(name: str) -> Stage[Any, Any]:
    """The stage called ``name`` (one of :data:`STAGE_NAMES`)."""
    module, cls = _STAGES[name]
    stage: Stage[Any, Any] = getattr(importlib.import_module(module), cls)()
    return stage


__all__ = ["STAGE_NAMES", "get_stage"]
