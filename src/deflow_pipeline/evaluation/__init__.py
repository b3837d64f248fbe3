"""What an evaluation reads, writes and shows (the numbers themselves are ``deflow_pipeline.metrics``):

    run_predictions.py  a run's prediction of a pair, from an infer artifact or anyone's submission archive
    summary.py          metrics.json: per run the official metrics, the bucketed metric, error by distance
    report.py           report.md from metrics.json (it reads, never scores), with figures.py's pictures
    figures.py          the report's pictures: bird's-eye views, error by distance, training curves
    curves.py           a run's training curves, from its metrics.jsonl
    compare.py          evaluations side by side (the ``compare`` command's table)
    view.py             a rerun-sdk recording of evaluated pairs (the optional viewer)

av2's submission and annotation formats are ``deflow_pipeline.submission``.
"""
