"""Training: the loop's parts (``stages/train.py`` runs them), each one concern:

    data.py         pairs as ragged batches by part, in a seeded order split over devices and micro-batches
    augment.py      the authors' augmentation (height, flips, jitter), reproducible per step
    schedule.py     learning-rate schedules as pure functions of the step
    distributed.py  where a process runs: device, DDP rank and world
    checkpointer.py TrainState (where a run is) and the Checkpointer (last.pt to resume, best.pt to keep)
    validator.py    validation during training, its log rows and the best-checkpoint rule
    validation.py   the validation pass itself: every pair scored as the eval stage scores it
    run_log.py      metrics.jsonl rows and the tracker's curves (metrics_log.py, tracking.py)
    host_memory.py  heap memory handed back to the system, and the peak so far

Importing this package imports nothing: the settings layer reads ``schedule`` and ``tracking`` without torch.
"""
