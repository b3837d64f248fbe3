"""Metrics: the official AV2 scene-flow metrics, computed by av2's own functions."""
