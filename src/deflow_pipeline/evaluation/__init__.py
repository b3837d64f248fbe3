"""What an evaluation reads, writes and shows (the numbers themselves are ``deflow_pipeline.metrics``):

    run_predictions.py  a run's prediction of a pair, from an infer artifact or anyone's submission archive
    submission.py       av2's submission and annotation formats: written, packed, read, checked
    summary.py          metrics.json: per run the official metrics, the bucketed metric, error by distance
    report.py           report.md from metrics.json (it reads, never scores), with figures.py's pictures
    comparison.py       runs compared fairly: seeds as mean and spread, verdicts against the spread
    split_stats.py      what a labelled split is made of (the benchmark's data description)
"""
