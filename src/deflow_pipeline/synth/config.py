"""Settings of the synthetic AV2 log generator. Every key is part of the generated dataset's identity."""

from __future__ import annotations

from pydantic import Field, field_validator

from deflow_pipeline.config import StrictModel

#: Bump when the generator's output changes for the same settings: it is part of the dataset identity.
SYNTH_VERSION = 1


class LidarConfig(StrictModel):
    """Two spinning units like AV2's: laser_number 0..B/2-1 upper unit, B/2..B-1 lower unit."""

    num_beams: int = Field(64, ge=2, le=128, description="total beams, split evenly over the two units")
    azimuth_steps: int = Field(1500, ge=90, le=7200, description="firings per revolution per beam")
    max_range_m: float = Field(100.0, gt=5, le=250)
    range_noise_m: float = Field(0.02, ge=0, le=0.5, description="std of Gaussian noise along each ray")

    @field_validator("num_beams")
    @classmethod
    def _even(cls, value: int) -> int:
        if value % 2:
            raise ValueError("must be even (two units of num_beams/2 beams)")
        return value


#: The most logs a generator makes per split.
MAX_LOGS_PER_SPLIT = 10_000


class SynthConfig(StrictModel):
    """How many logs of what kind. Deterministic: the same settings give byte-identical logs."""

    seed: int = Field(0, ge=0)
    logs: dict[str, int] = Field(default_factory=lambda: {"train": 4, "val": 1}, description="logs per split")
    sweeps_per_log: int = Field(20, ge=2, le=2000)
    num_moving_agents: int = Field(14, ge=0, le=200)
    num_parked_vehicles: int = Field(8, ge=0, le=200)
    num_structures: int = Field(16, ge=0, le=400, description="buildings, walls and poles (not annotated)")
    num_vegetation: int = Field(0, ge=0, le=1000, description="bushes and trees (not annotated)")
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    city: str = Field("SYN", pattern=r"^[A-Z]{3}$", description="city code in the map file names")

    @field_validator("logs")
    @classmethod
    def _splits(cls, value: dict[str, int]) -> dict[str, int]:
        for split, count in value.items():
            if count < 0:
                raise ValueError(f"split {split!r}: log count must be >= 0")
            if count > MAX_LOGS_PER_SPLIT:  # a billion was taken, and synth listed names for hours without a word
                raise ValueError(f"split {split!r}: {count:,} logs; at most {MAX_LOGS_PER_SPLIT:,} are generated per split "
                                 "(AV2's train split has 700)")
        return value
