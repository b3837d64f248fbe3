"""The files stages read and hand each other, each a contract with a schema version:

    av2log.py             AV2 sensor logs as they come (feather sweeps, poses, cuboids, map): read, validated
    logfile.py            the scaffold of every per-log HDF5 file: frame, codec, version check, clear errors
    pairs.py              preprocess -> every later stage: whole sweeps, read as frame pairs and N-frame windows
    predictions.py        infer -> eval: predicted flow per pair
    pseudolabels.py       pseudolabel -> train: SeFlow's per-point labels
    metrics_log.py        train -> report: metrics.jsonl, a run's logged curves
    checkpoint_header.py  a checkpoint's header (model settings, points frame), read without torch
    mask_archive.py       the official av2 mask archive (test split): its pairs and masks

The artifact store around them (manifests, atomic writes, locks) is ``deflow_pipeline.store``.
"""
