"""The network's settings, torch-free: what a model config, a loss name and the weight initialisation may be,
and the pillar grid they define. A config file, the command line and the artifact ids read these without
loading torch; the modules beside this one build the network from them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal, cast

from pydantic import Discriminator, Field, Tag, TypeAdapter, model_validator

from deflow_pipeline.config import UNION_TAG_PREFIX, StrictModel

#: seflow: self-supervised (model/seflow_loss.py), from points and pseudo-labels, never the labelled flow.
#: deltaflow: DeFlow's plus DeltaFlow's category and instance terms (model/losses.py).
LossName = Literal["deflow", "fastflow3d", "zeroflow", "seflow", "deltaflow"]
#: Points whose track is absent at t1 in a supervised loss: the authors' residual 0, or left out (model/losses.py).
InvalidPoints = Literal["zero_residual", "exclude"]
#: The authors' initialisation or PyTorch's (model/init.py: initialize_weights).
WeightInit = Literal["xavier_uniform", "pytorch"]
#: DeltaFlow's head in training: BatchNorm statistics of each sample alone (the authors' head loops over the batch)
#: or of the whole micro-batch at once. In evaluation both use the running statistics: the outputs are the same.
HeadNorm = Literal["per_sample", "pooled"]


@dataclass(frozen=True)
class PillarGrid:
    """Grid geometry in the ego frame of t1 (metres)."""

    range_min_m: tuple[float, float, float]
    range_max_m: tuple[float, float, float]
    voxel_size_m: tuple[float, float, float]

    @property
    def width(self) -> int:  # cells along x
        return int(round((self.range_max_m[0] - self.range_min_m[0]) / self.voxel_size_m[0]))

    @property
    def height(self) -> int:  # cells along y
        return int(round((self.range_max_m[1] - self.range_min_m[1]) / self.voxel_size_m[1]))


#: Bounds a config is refused beyond, at validation (a dry run), not by an allocation that fails an hour in.
MAX_RANGE_M = 1000.0
MAX_GRID_CELLS = 2048


def _grid_cells(range_m: tuple[float, ...], voxel_m: float, axes: str, unit: str) -> list[int]:
    """The cells along each of ``axes`` of a range ``[x_min, y_min, z_min, x_max, y_max, z_max]``; a ValueError for a
    range that is empty, beyond any lidar's reach, or not a whole number of cells."""
    low, high = range_m[:3], range_m[3:]
    if any(hi <= lo for lo, hi in zip(low, high)):
        raise ValueError("point_cloud_range_m needs max > min on every axis")
    if any(abs(value) > MAX_RANGE_M for value in range_m):
        raise ValueError(f"point_cloud_range_m reaches beyond ±{MAX_RANGE_M:g} m: no lidar sees that far")
    cells = [(hi - lo) / voxel_m for lo, hi in zip(low, high)][: len(axes)]
    for axis, count, lo, hi in zip(axes, cells, low, high):
        if abs(count - round(count)) > 1e-6:
            raise ValueError(f"the {axis} range {hi - lo:g} m is not a whole number of {voxel_m:g} m {unit}")
    return [round(count) for count in cells]


class ModelConfig(StrictModel):
    """DeFlow or FastFlow3D. Defaults are the paper's configuration (0.2 m pillars, ±51.2 m, 512 × 512, 4 GRU steps)."""

    #: The registry's name (``name: deltaflow`` picks :class:`DeltaFlowConfig`); implied, so not part of any id.
    name: Literal["deflow"] | None = Field(None, exclude=True, description="deflow (or absent); FastFlow3D is deflow with "
                                                                      "decoder: linear, DeltaFlow is name: deltaflow")

    decoder: Literal["gru", "linear"] = Field("gru", description="gru: DeFlow; linear: FastFlow3D's decoder")
    gru_iterations: int = Field(4, ge=1, le=64)
    voxel_size_m: float = Field(0.2, gt=0, le=10, description="pillar side (x and y)")
    #: [x_min, y_min, z_min, x_max, y_max, z_max] in metres, ego frame of t1.
    point_cloud_range_m: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)

    @model_validator(mode="after")
    def _grid_divisible_by_8(self) -> ModelConfig:
        for axis, cells in zip("xy", _grid_cells(self.point_cloud_range_m, self.voxel_size_m, "xy", "pillars")):
            if cells > MAX_GRID_CELLS:
                raise ValueError(f"the grid has {cells} cells along {axis} ({self.voxel_size_m:g} m pillars); at most "
                                 f"{MAX_GRID_CELLS} (a 2048 x 2048 grid's activations already take tens of GB)")
            if cells % 8:
                raise ValueError(f"the grid has {cells} cells along {axis}; it must be divisible by 8 (the U-Net has three "
                                 "stride-2 stages)")
        return self

    @property
    def grid(self) -> PillarGrid:
        low, high = self.point_cloud_range_m[:3], self.point_cloud_range_m[3:]
        return PillarGrid(low, high, (self.voxel_size_m, self.voxel_size_m, high[2] - low[2]))

    @property
    def num_frames(self) -> int:
        return 2

    @property
    def label(self) -> str:
        return "deflow" if self.decoder == "gru" else "fastflow3d"


#: The authors' DeltaFlow backbones (``conf/model/deltaflow.yaml``): MinkUNet-18, -34 and the one-layer one.
Backbone = Literal["minkunet18", "minkunet34", "minkunet-1layer"]


class DeltaFlowConfig(StrictModel):
    """DeltaFlow (model/deltaflow.py). Defaults are the authors' leaderboard model: 0.15 m voxels over ±38.4 m and
    z ±3 m (512 × 512 × 40), 5 frames, decay 0.4, MinkUNet-18, the point head."""

    name: Literal["deltaflow"]
    voxel_size_m: float = Field(0.15, gt=0, le=10, description="voxel side (x, y and z)")
    #: [x_min, y_min, z_min, x_max, y_max, z_max] in metres, ego frame of t1.
    point_cloud_range_m: tuple[float, float, float, float, float, float] = (-38.4, -38.4, -3.0, 38.4, 38.4, 3.0)
    num_frames: int = Field(5, ge=2, le=16, description="frames read: the pair and num_frames - 2 sweeps before it")
    decay_factor: float = Field(0.4, gt=0, le=1, description="λ: frame i before t1 weighs λ^i in the Δ input")
    backbone: Backbone = "minkunet18"
    decoder: Literal["point", "gru"] = Field("point", description="point: the authors' default head; gru: their DeFlow-style head")
    head_norm: HeadNorm = Field("per_sample", description="training only: the head's BatchNorm over each sample (the "
                                "authors') or over the micro-batch at once")

    @model_validator(mode="after")
    def _whole_grid(self) -> DeltaFlowConfig:
        for axis, cells in zip("xyz", _grid_cells(self.point_cloud_range_m, self.voxel_size_m, "xyz", "voxels")):
            if cells > MAX_GRID_CELLS or cells < 16:
                raise ValueError(f"the grid has {cells} voxels along {axis}: between 16 (four stride-2 levels) and {MAX_GRID_CELLS}")
        return self

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        low, high = self.point_cloud_range_m[:3], self.point_cloud_range_m[3:]
        return tuple(int(round((h - lo) / self.voxel_size_m)) for lo, h in zip(low, high))  # type: ignore[return-value]

    @property
    def grid(self) -> PillarGrid:
        """The grid's bounds (a point is in range when inside them, as for DeFlow's pillars)."""
        low, high = self.point_cloud_range_m[:3], self.point_cloud_range_m[3:]
        return PillarGrid(low, high, (self.voxel_size_m,) * 3)

    @property
    def label(self) -> str:
        return "deltaflow"


def _model_name(value: Any) -> str:
    """The union's tag: ``name`` (absent: deflow); a name of no model is a tag of none, refused listing every model."""
    name = value.get("name") if isinstance(value, dict) else getattr(value, "name", None)
    return f"{UNION_TAG_PREFIX}{'deflow' if name is None else name}"


#: Any model's config, told apart by ``name`` (absent: DeFlow or FastFlow3D, as every config before DeltaFlow).
AnyModelConfig = Annotated[Annotated[ModelConfig, Tag(f"{UNION_TAG_PREFIX}deflow")]
                           | Annotated[DeltaFlowConfig, Tag(f"{UNION_TAG_PREFIX}deltaflow")], Discriminator(_model_name)]
# Through Any: mypy versions differ on whether an Annotated union is a type it may be given.
_ANY_MODEL: TypeAdapter[ModelConfig | DeltaFlowConfig] = TypeAdapter(cast(Any, AnyModelConfig))


def parse_model_config(value: Any) -> ModelConfig | DeltaFlowConfig:
    """A model config from plain data (a checkpoint's header, a pipeline file's ``model:``)."""
    return _ANY_MODEL.validate_python(value)


__all__ = ["AnyModelConfig", "Backbone", "DeltaFlowConfig", "HeadNorm", "InvalidPoints", "LossName", "ModelConfig", "PillarGrid", "WeightInit",
           "parse_model_config"]
