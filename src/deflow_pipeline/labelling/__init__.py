"""How labels are made (on the geometry of ``deflow_pipeline.geometry``):

    frame_pairs.py     a raw log's frame pairs, built in memory: the preprocess recipe without a store
    osf_pairs.py       the authors' per-log HDF5 files read as frame pairs (an import: their labels, as they are)
    labels.py          the official flow-label recipe: cuboids, residual flow, validity, categories
    dufomap_labels.py  SeFlow's pseudo-labels: DUFOMap's dynamic points and HDBSCAN clusters
"""
