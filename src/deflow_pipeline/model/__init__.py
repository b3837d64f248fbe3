"""DeFlow and FastFlow3D in plain PyTorch: one module per building block.

    voxelize.py   dynamic pillar voxelization (no compiled extension)
    pillars.py    the pillar feature net and the scatter to a pseudo-image
    unet.py       the FastFlow3D U-Net backbone
    decoders.py   the GRU point decoder (DeFlow) and the linear decoder (FastFlow3D)
    config.py     the model config, loss names and the pillar grid: torch-free, for configs and ids
    deflow.py     the whole model
    losses.py     DeFlow, FastFlow3D and ZeroFlow losses
    checkpoints.py  this project's checkpoint format, and import of the authors' checkpoints

Importing this package loads nothing: ``model.config`` is read by every config and the command line without
torch, the network modules load torch when imported.
"""
