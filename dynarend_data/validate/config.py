"""The thresholds and limits of ``dynarend validate``'s checks: :class:`ValidateConfig`."""

from __future__ import annotations

from pydantic import Field

from dynarend_data.formats.base import Frozen
from dynarend_data.geometry.pointcloud import Workspace

__all__ = ["ValidateConfig"]


class ValidateConfig(Frozen):
    """Thresholds and limits of the checks (frozen; touches no disk).

    Attributes:
        rotation_tol: largest ``|R^T R - I|`` entry (and ``|det R - 1|``) of a rigid transform, as at manifest load.
        quaternion_tol: largest ``| |q| - 1 |`` of an end-effector quaternion (float64 state).
        sample_rotation_tol: the same two tolerances for the float32 poses and quaternions of records samples.
        cross_camera_frames: frames per episode compared across cameras (evenly spaced, first and last included).
        cross_camera_error: median relative depth disagreement of a pair above which a camera is named (error).
        cross_camera_warning: disagreement above which a pair is reported as a warning.
        cross_camera_min_points: fewest compared points for one direction of a pair at one frame to count.
        cross_camera_max_points: most back-projected points per camera and frame (a regular subset beyond).
        cross_camera_edge_ratio: largest ratio of the 4 depths a bilinear lookup blends (larger: a depth edge,
            skipped).
        cross_camera_visibility: a back-projected point is visible in the other camera when its depth is within
            this fraction of the z-buffer's nearest point at its pixel.
        max_depth_m: depth beyond this is implausible (records: error; cross-camera: ignored).
        workspace: bounds the end effector should stay in (default: the workspace augment recorded in
            ``dataset.json``, else the PerAct/RVT RLBench bounds).
        ee_min_inside: fewest fraction of frames with the end effector inside the workspace (below: warning).
        ee_min_visible: fewest fraction of frames whose end effector a fixed camera sees (below: warning).
        max_offset_period_fraction: largest sync offset of a stream as a fraction of the frame period.
        max_drop_fraction: largest fraction of a stream's messages dropped beyond those the frame rate leaves out.
        max_clock_offset_ms: largest ``|clock offset|`` of a stream.
        frame_period_tol: largest relative difference of the median frame period from ``1 / frame_rate_hz``.
        keyframes_min: fewest plausible keyframes per episode.
        keyframes_max: most plausible keyframes per episode.
        max_samples_per_shard: decode at most this many samples per shard (None: all; hashes always cover all).
        coverage_warning: median mask coverage of a dataset's augment views below which it warns.
        coverage_error: median mask coverage below which it fails.
    """

    rotation_tol: float = Field(1e-4, gt=0)
    quaternion_tol: float = Field(1e-3, gt=0)
    sample_rotation_tol: float = Field(1e-3, gt=0)
    cross_camera_frames: int = Field(3, ge=1)
    cross_camera_error: float = Field(0.01, gt=0)
    cross_camera_warning: float = Field(0.005, gt=0)
    cross_camera_min_points: int = Field(50, ge=1)
    cross_camera_max_points: int = Field(20000, ge=100)
    cross_camera_edge_ratio: float = Field(1.05, gt=1)
    cross_camera_visibility: float = Field(0.03, gt=0)
    max_depth_m: float = Field(10.0, gt=0)
    workspace: Workspace = Workspace()
    ee_min_inside: float = Field(0.9, ge=0, le=1)
    ee_min_visible: float = Field(0.8, ge=0, le=1)
    max_offset_period_fraction: float = Field(0.5, gt=0)
    max_drop_fraction: float = Field(0.1, ge=0, le=1)
    max_clock_offset_ms: float = Field(10.0, ge=0)
    frame_period_tol: float = Field(0.1, gt=0)
    keyframes_min: int = Field(2, ge=0)
    keyframes_max: int = Field(30, ge=1)
    max_samples_per_shard: int | None = Field(None, ge=1)
    coverage_warning: float = Field(0.3, ge=0, le=1)
    coverage_error: float = Field(0.1, ge=0, le=1)
