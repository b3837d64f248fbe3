"""The pseudolabel stage's DUFOMap and HDBSCAN settings (their use: dufomap_labels.py)."""

from __future__ import annotations

from pydantic import Field

from deflow_pipeline.config import StrictModel


class DufomapSettings(StrictModel):
    """DUFOMap's settings as the SeFlow reference (v1) gives them."""

    resolution_m: float = Field(0.2, gt=0, le=2, description="voxel edge (m): 0.2 as the SeFlow paper, 0.15 as the authors' code since September 2025")
    inflate_hits_m: float = Field(0.2, ge=0, le=2, description="d_s: hit inflation distance")
    inflate_unknown_voxels: int = Field(1, ge=0, le=10, description="d_p: unknown inflation, in voxels")
    min_range_m: float = Field(2.0, ge=0, description="points nearer to the lidar are not integrated, and not labelled dynamic")
    max_range_m: float = Field(50.0, gt=0, description="points farther are not integrated, and not labelled dynamic")
    cluster_depth: int = Field(0, ge=0, le=10, description="DUFOMap's clustering depth (0: leaf voxels)")
    cluster_min_voxels: int = Field(20, ge=1, description="void clusters with fewer voxels are dropped")
    cluster_max_distance_m: float = Field(0.2, gt=0, description="linking distance of DUFOMap's clustering")


class ClusterSettings(StrictModel):
    """HDBSCAN (the ``hdbscan`` package) on each sweep's dynamic points, as the SeFlow reference sets it."""

    min_cluster_size: int = Field(20, ge=2)
    cluster_selection_epsilon_m: float = Field(0.7, ge=0)
    min_samples: int | None = Field(None, ge=1, description="None: min_cluster_size, as HDBSCAN's default")


__all__ = ["ClusterSettings", "DufomapSettings"]
