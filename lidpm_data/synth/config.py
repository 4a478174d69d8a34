"""The synthetic world's settings (saved as ``synth/config.json`` beside every generated sequence)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator


class SynthConfig(BaseModel):
    """How to build and scan the procedural street (one independent world per sequence)."""

    model_config = ConfigDict(extra="forbid")

    sequences: list[str] = Field(default_factory=lambda: ["00"], description="two-digit sequence ids")
    n_scans: int = Field(20, ge=1, description="scans per sequence")
    sensor: str = Field("hdl64e", description="registered sensor name or a .yaml/.json sensor file")
    seed: int = Field(0, ge=0, description="the world and the noise are a function of (seed, sequence)")
    n_azimuth: int | None = Field(None, gt=0, description="columns per sweep; None = the sensor's own")
    step_m: float = Field(1.0, ge=0, description="ego travel per scan, metres")
    range_noise: float = Field(0.02, ge=0, description="std of the range noise along each ray, metres")
    drop_prob: float = Field(0.01, ge=0, lt=1, description="probability a return is dropped")
    turn_radius: float = Field(32.0, ge=20, description="radius of the left turn, metres")
    turn_deg: float = Field(90.0, ge=0, le=120, description="heading change of the turn, degrees")
    behind_m: float = Field(60.0, ge=10, description="street length behind the first pose, metres")
    ahead_m: float = Field(80.0, ge=10, description="street length beyond the last pose, metres")
    sweep: bool = Field(False, description="scan like a real spinning lidar: each column is measured at its own "
                                           "time while the car drives on (one turn per scan, starting behind the "
                                           "car, clockwise; poses.txt holds the pose at the middle of the sweep); "
                                           "moving objects stay where they are at the scan's time")

    @field_validator("sequences", mode="before")
    @classmethod
    def _seq_ids(cls, v):
        from ..formats.kitti import normalize_sequence_id

        if isinstance(v, (str, int)):
            v = [s for s in str(v).split(",") if s.strip()]
        ids = [normalize_sequence_id(s) for s in v]
        if not ids:
            raise ValueError("no sequences")
        if len(set(ids)) != len(ids):
            raise ValueError(f"repeated sequence ids in {ids}")
        return ids
