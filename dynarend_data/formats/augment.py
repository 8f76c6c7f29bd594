"""``DATASET/augment/<id>/<keyframe>/<trajectory>/poses.json``: one perturbed-pose trajectory."""

from __future__ import annotations

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen, Manifest
from dynarend_data.formats.common import CameraCalibration, Transform


class GeneratedOutput(Frozen):
    """Outputs of one generator or depth estimator on this trajectory."""

    plugin: str
    config_hash: str
    folder: str
    generated: bool = True


class AugmentTrajectory(Manifest):
    """F camera poses (and their intrinsics) between a base view and a perturbed target view, and what was made."""

    FORMAT = "dynarend.augment_trajectory"
    VERSION = 1
    FILENAME = "poses.json"

    episode: str
    keyframe: int = Field(ge=0)
    trajectory: int = Field(ge=0)
    seed: int
    base_camera: str
    orbit_center: tuple[float, float, float]
    radius_m: float = Field(gt=0)
    offset_azimuth_deg: float
    offset_elevation_deg: float
    calibration: CameraCalibration
    poses: list[Transform] = Field(description="F poses T_base_cam, the first the base camera's")
    outputs: list[GeneratedOutput] = Field(default_factory=list)
    config_hash: str = Field("", description="hash of the warp config; a rerun skips a trajectory whose hash matches")

    @model_validator(mode="after")
    def _non_empty(self) -> AugmentTrajectory:
        if not self.poses:
            raise ValueError("expected at least one pose, found none")
        return self
