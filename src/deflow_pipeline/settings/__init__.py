"""The settings layer: the sections every stage config is made of, and the versions and names artifacts record.

Importable without torch, av2 or h5py, so that a config is validated, an artifact id computed and the command
line's help, status and artifact listings shown without loading them. The modules that do the work read their
settings from here; nothing here imports them.

    formats.py       the per-log HDF5 files' schema versions and codecs, av2's label constants
    training.py      augmentation, validation subsets, the metrics best.pt is chosen by
    pseudolabels.py  DUFOMap's and HDBSCAN's settings
    extras.py        the optional installs (tracking, seflow, viewer) and the settings that need them
    metric_names.py  the metrics' names (an enum): results, reports and configs spell them alike
    (the network's settings live beside the network, in the model package)
"""
