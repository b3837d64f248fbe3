"""Metrics: the official AV2 scene-flow metrics, computed by av2's own functions.

    official.py   av2's 2023 metrics: the evaluated points, the submission rows, the every-5th-pair subset
    bucketed.py   the 2024 challenge's bucketed metric and its point set
    scoring.py    one pair scored as eval and validation score it, and a split's metrics summed
    selection.py  the metric best.pt is chosen by, and the best row of a validation log
"""
