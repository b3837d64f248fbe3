"""How labels are made (on the geometry of ``deflow_pipeline.geometry``):

    frame_pairs.py     a raw log's frame pairs, built in memory: the preprocess recipe without a store
    osf_pairs.py       the authors' per-log HDF5 files read as frame pairs (an import: their labels, as they are)
    av2_rigid.py       av2's own float32 arithmetic (its annotation files' convention), called, not re-written
    labels.py          the official flow-label recipe: cuboids, residual flow, validity, categories
    dufomap_labels.py  SeFlow's pseudo-labels: DUFOMap's dynamic points and HDBSCAN clusters
"""
