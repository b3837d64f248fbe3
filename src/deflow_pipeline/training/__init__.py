"""The parts of the training loop (stages/train.py runs them), each one concern:

    checkpointer.py  TrainState (where a run is) and the Checkpointer (last.pt to resume, best.pt to keep)
    run_log.py       metrics.jsonl rows and the tracker's curves
    validator.py     validation during training, its log rows and the best-checkpoint rule
"""
