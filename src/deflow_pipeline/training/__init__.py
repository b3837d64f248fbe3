"""Training: the loop and its parts, each one concern (the train stage wires them):

    loop.py         the training loop: one function over an explicit setup; the objective chosen once
    augment.py      the authors' augmentation (height, flips, jitter), reproducible per step
    schedule.py     learning-rate schedules as pure functions of the step
    checkpointer.py TrainState (where a run is) and the Checkpointer (last.pt to resume, best.pt to keep)
    validator.py    validation during training, its log rows and the best-checkpoint rule
    validation.py   the validation pass itself: every pair scored as the eval stage scores it
    run_log.py      metrics.jsonl rows and the tracker's curves
    tracking.py     the optional trackers (TensorBoard, Weights & Biases)
    host_memory.py  heap memory handed back to the system, and the peak so far

What training shares with other stages lives beside them: batches (ragged pair batches, read by infer too),
devices (the device and the DDP rank, read by infer and predict), contracts.metrics_log (metrics.jsonl, read
by the report), settings.training (the schedule's and tracking's settings, read by the configs without torch).
Importing this package imports nothing.
"""
