"""How labels are made, and the geometry they rest on:

    geometry.py        SE3 poses and sweep rows (float64, exact)
    av2_rigid.py       av2's own float32 arithmetic (its annotation files' convention), called, not re-written
    labels.py          the official flow-label recipe: cuboids, residual flow, validity, categories
    dufomap_labels.py  SeFlow's pseudo-labels: DUFOMap's dynamic points and HDBSCAN clusters
"""
