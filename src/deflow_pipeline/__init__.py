"""deflow-pipeline: raw Argoverse 2 lidar logs to DeFlow scene-flow models and official metric reports."""

__version__ = "0.1.0"
