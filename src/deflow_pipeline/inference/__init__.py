"""Predicting flow outside the stages' loops:

    predictor.py  a predictor a reference names: a trained checkpoint, or the ego-motion baseline
    api.py        the one-call API, ``deflow_pipeline.predict(pc0, pc1, ego1_SE3_ego0, checkpoint=...)``
"""
