"""DeFlow, FastFlow3D and DeltaFlow in plain PyTorch: one module per building block.

    voxelize.py   dynamic pillar voxelization (no compiled extension)
    pillars.py    the pillar feature net and the scatter to a pseudo-image
    unet.py       the FastFlow3D U-Net backbone
    decoders.py   the GRU point decoder (DeFlow) and the linear decoder (FastFlow3D)
    config.py     the model config, loss names and the pillar grid: torch-free, for configs and ids
    deflow.py     the whole model (DeFlow, FastFlow3D)
    sparse.py     sparse 3D convolutions (submanifold, strided, inverse) without spconv
    minkunet.py   DeltaFlow's sparse U-Net
    deltaflow.py  DeltaFlow: per-frame voxel features, the Δ input, the U-Net, the point or GRU head
    registry.py   the network a model config builds
    init.py       the authors' weight initialisation, one rule for every model
    losses.py     DeFlow, FastFlow3D, ZeroFlow and DeltaFlow losses
    seflow_loss.py  SeFlow's self-supervised loss
    checkpoints.py  this project's checkpoint format, and import of the authors' checkpoints
    lightning_checkpoint.py  an authors' Lightning checkpoint read with its config, no code run

Importing this package loads nothing: ``model.config`` is read by every config and the command line without
torch, the network modules load torch when imported.
"""
