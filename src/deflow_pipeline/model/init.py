"""The weight initialisation a training starts from: the authors' or PyTorch's, for every network of the registry.

The authors' trainer applies one rule to whatever model it builds (OpenSceneFlow ``src/trainer.py``, ``weights_init``
in ``src/utils/mics.py``): every ``nn.Linear`` and ``nn.Conv2d`` weight xavier-uniform, every such bias zero (their
BatchNorm2d reset to 1 and 0 is PyTorch's default already). Layers of other types keep their own: their GRU gates
(1×1 Conv1d), DeltaFlow's sparse convolutions (spconv's kaiming-uniform, as ``model/sparse.py`` builds them).
"""

from __future__ import annotations

from torch import nn

from deflow_pipeline.model.config import WeightInit
from deflow_pipeline.model.decoders import ConvGRU


def initialize_weights(model: nn.Module, scheme: WeightInit) -> nn.Module:
    """``xavier_uniform``: the authors' rule above, in place. DeFlow's GRU gates are Linear layers here where theirs are
    Conv1d (PyTorch draws a Conv1d(192, 128, 1) and a Linear(192, 128) from the same distribution), so they are
    left as built, as theirs. ``pytorch``: the model as built."""
    if scheme == "pytorch":
        return model
    gates = {id(module) for module in model.modules() if isinstance(module, ConvGRU) for module in module.children()}
    for module in model.modules():
        if isinstance(module, (nn.Conv2d, nn.Linear)) and id(module) not in gates:
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    return model


__all__ = ["initialize_weights"]
