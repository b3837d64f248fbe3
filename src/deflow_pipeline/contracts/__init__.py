"""The files stages read and hand each other, each a contract with a schema version:

    av2log.py        AV2 sensor logs as they come (feather sweeps, poses, cuboids, map): read, validated
    logfile.py       the scaffold of every per-log HDF5 file: frame, codec, version check, clear errors
    pairs.py         preprocess -> every later stage: ground-removed, ego-compensated frame pairs by part
    predictions.py   infer -> eval: predicted flow per pair
    pseudolabels.py  pseudolabel -> train: SeFlow's per-point labels

The artifact store around them (manifests, atomic writes, locks) is ``deflow_pipeline.store``.
"""
