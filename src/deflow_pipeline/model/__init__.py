"""DeFlow and FastFlow3D in plain PyTorch: one module per building block.

    voxelize.py   dynamic pillar voxelization (no compiled extension)
    pillars.py    the pillar feature net and the scatter to a pseudo-image
    unet.py       the FastFlow3D U-Net backbone
    decoders.py   the GRU point decoder (DeFlow) and the linear decoder (FastFlow3D)
    deflow.py     the whole model and its config
    losses.py     DeFlow, FastFlow3D and ZeroFlow losses
    checkpoints.py  this project's checkpoint format, and import of the authors' checkpoints
"""

from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel

__all__ = ["ModelConfig", "SceneFlowModel"]
