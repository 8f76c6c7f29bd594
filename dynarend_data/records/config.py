"""Configuration of the records stage (frozen, validated at construction, touches no disk)."""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING, Any, Literal, cast

from pydantic import Field, field_validator, model_validator

from dynarend_data.formats.base import Frozen
from dynarend_data.geometry.workspace import PERACT_WORKSPACE, WorkspaceSetting

if TYPE_CHECKING:
    from pathlib import Path

    from dynarend_data.formats.common import ResolvedWorkspace

__all__ = ["FLOAT16_POINT_LIMIT_M", "RecordsConfig", "check_float16_workspace", "parse_frames", "parse_size",
           "resolve_records_workspace"]

#: Coordinates of at most this magnitude (metres) round to float16 with an error below 0.49 mm per axis (the
#: float16 spacing in [1, 2) is 2**-10 m), so below 0.85 mm as a 3D distance: float16 points are only allowed when
#: the workspace lies inside [-2, 2] m on every axis.
FLOAT16_POINT_LIMIT_M = 2.0
_PERACT = PERACT_WORKSPACE  # a half-given box takes the other corner from the PerAct box (one definition)
_PERACT_MIN = (_PERACT.x_min, _PERACT.y_min, _PERACT.z_min)
_PERACT_MAX = (_PERACT.x_max, _PERACT.y_max, _PERACT.z_max)

_UNITS = {
    "": 1,
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "k": 10**3,
    "m": 10**6,
    "g": 10**9,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}


def parse_size(value: int | str) -> int:
    """Parse a byte count: an integer, or a number with a unit (``"256MB"``, ``"1.5 GiB"``, ``"512k"``).

    Decimal units (kB, MB, GB, TB; k, M, G) are powers of 1000, binary ones (KiB, MiB, GiB, TiB) powers of 1024.

    Args:
        value: the size.

    Returns:
        The size in bytes.

    Raises:
        ValueError: when ``value`` is not a positive size.
    """
    if isinstance(value, bool):
        raise ValueError(f"expected a size in bytes such as 256MB, found {value!r}")
    if isinstance(value, int):
        n = value
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][0-9]+)?)\s*([A-Za-z]*)\s*", str(value))
        if not m or m.group(2).lower() not in _UNITS:
            raise ValueError(f"expected a size in bytes such as 256MB, 1GiB or 1000000, found {value!r}")
        n = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if n < 1:
        raise ValueError(f"expected a positive size in bytes, found {value!r}")
    return n


def parse_frames(value: str) -> tuple[str, int]:
    """Parse a frame selection: ``"all"``, ``"keyframes"`` or ``"every:K"``.

    Args:
        value: the selection.

    Returns:
        ``(kind, every)`` with ``kind`` one of ``"all"``, ``"keyframes"``, ``"every"`` (``every`` is 1 unless
        ``kind == "every"``).

    Raises:
        ValueError: on anything else.
    """
    text = str(value).strip().lower()
    if text in ("all", "keyframes"):
        return text, 1
    m = re.fullmatch(r"every[:=]?([0-9]+)", text)
    if m and int(m.group(1)) >= 1:
        return "every", int(m.group(1))
    raise ValueError(f"expected 'all', 'keyframes' or 'every:K' (K >= 1), found {value!r}")


class RecordsConfig(Frozen):
    """What ``dynarend records`` writes: frame selection, sample contents, resolution and encodings.

    Attributes:
        shard_size: largest shard in bytes (a shard holding a single larger sample is the only exception);
            strings with units are accepted (``"256MB"``).
        frames: which frames become samples: ``"all"``, ``"keyframes"`` or ``"every"`` (every ``every``-th frame,
            starting at frame 0). ``"every:K"`` is accepted and sets ``every``.
        every: the step of ``frames="every"``.
        input: the model input stored per sample: ``"points"`` (fused, cropped, voxelised cloud with colours) or
            ``"views"`` (the calibrated RGB-D views at t, which are then the ``t.*`` target arrays).
        input_cameras: cameras fused into the point cloud (default: every camera with depth).
        max_points: cap on the stored point count (a seeded random subset of the fused cloud when larger).
        voxel_size: voxel edge of the fused cloud in metres (0: no voxel downsampling).
        drop_flying: drop depth-edge "flying pixels" before fusing (GEN3C's window test).
        points_dtype: ``"float16"`` (rounding error < 1 mm inside the workspace, which must then lie within
            +-2 m) or ``"float32"``.
        workspace: the crop box of the input points and the model's voxel grid (geometry/workspace.py): None (the
            default) takes the box augment resolved and wrote into ``dataset.json``, or resolves ``auto`` when
            augment has not run; ``"auto"``, ``"peract"`` or bounds ``[[x0, y0, z0], [x1, y1, z1]]`` override it.
        workspace_min: lower corner of the crop box (base frame, metres): the resolved box (set by
            :func:`resolve_records_workspace`); given by hand it means explicit bounds (the other corner then
            defaults to the PerAct box's).
        workspace_max: upper corner of the crop box.
        resolution: side of the square target views: the short edge is resized to it, then centre-cropped, with
            the intrinsics updated (nearest-neighbour for depth and masks, area interpolation for colour).
        cameras: target cameras (default: all cameras of each episode, in episode order).
        undistort: remap distorted cameras to pinhole images before resizing, so every stored ``K`` is pinhole.
        generated_views: generated views of the next keyframe per sample, chosen from the augment folder
            deterministically from ``seed`` and the sample's key (fewer when fewer exist; 0 = none).
        generator: the novel-view generator whose RGB to use (default: the first one listed in ``poses.json``;
            warped views when none ran).
        depth_estimator: the depth estimator whose depth to use for generated views (default: the first listed;
            warped depth when none ran).
        seed: seed of every random choice (generated views, point subsets).
        depth_encoding: ``"uint16"`` (units of ``depth_scale`` metres, 0 = none) or ``"float16"`` (metres).
        depth_scale: metres per uint16 depth unit (0.001: millimetres).
        features: include teacher features from ``augment/<episode>/<keyframe>/features/*.npy`` when present.
        rgb_codec: how ``t.rgb`` / ``k.rgb`` are stored: ``"png"`` (lossless, the default), ``"jpeg"`` (lossy, at
            ``quality``) or ``"npy"`` (raw arrays, layout version 2's form). See :mod:`dynarend_data.records.codecs`.
        quality: JPEG quality 1-100 of ``rgb_codec = "jpeg"``.
        depth_codec: how depth and masks are stored: ``"png"`` (16-bit PNG of the uint16 units and 8-bit PNG
            masks, lossless) or ``"npy"``; None (the default) is ``"png"`` for uint16 depth and ``"npy"`` for float16
            depth, which has no PNG form (``"png"`` with float16 depth is refused).
    """

    shard_size: int = Field(256 * 10**6, ge=1)
    frames: Literal["all", "keyframes", "every"] = "all"
    every: int = Field(1, ge=1)
    input: Literal["points", "views"] = "points"
    input_cameras: tuple[str, ...] | None = None
    max_points: int = Field(16384, ge=1)
    voxel_size: float = Field(0.005, ge=0.0)
    drop_flying: bool = True
    points_dtype: Literal["float16", "float32"] = "float16"
    workspace: WorkspaceSetting | None = None
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    resolution: int = Field(256, ge=8, le=4096)
    cameras: tuple[str, ...] | None = None
    undistort: bool = True
    generated_views: int = Field(4, ge=0)
    generator: str | None = None
    depth_estimator: str | None = None
    seed: int = 0
    depth_encoding: Literal["uint16", "float16"] = "uint16"
    depth_scale: float = Field(0.001, gt=0.0)
    features: bool = True
    rgb_codec: Literal["png", "jpeg", "npy"] = "png"
    quality: int = Field(95, ge=1, le=100)
    depth_codec: Literal["png", "npy"] | None = None

    @model_validator(mode="before")
    @classmethod
    def _expand_frames(cls, data: Any) -> Any:
        """Accept ``frames="every:K"`` as ``frames="every", every=K``."""
        if isinstance(data, dict) and isinstance(data.get("frames"), str):
            kind, k = parse_frames(data["frames"])
            data = {**data, "frames": kind}
            if kind == "every":
                if "every" in data and data["every"] != k:
                    raise ValueError(f"frames={data['frames']!r}:{k} disagrees with every={data['every']}")
                data["every"] = k
        return data

    @field_validator("workspace", mode="before")
    @classmethod
    def _workspace(cls, v: Any) -> Any:
        from dynarend_data.geometry.workspace import parse_workspace

        return None if v is None else parse_workspace(v)

    @field_validator("shard_size", mode="before")
    @classmethod
    def _size(cls, v: Any) -> int:
        return parse_size(v)

    @field_validator("cameras", "input_cameras")
    @classmethod
    def _names(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if v is None:
            return v
        if not v:
            raise ValueError("expected at least one camera name (or null for all), found an empty list")
        if len(set(v)) != len(v):
            raise ValueError(f"expected distinct camera names, found {list(v)}")
        return v

    @model_validator(mode="after")
    def _check(self) -> RecordsConfig:
        if self.frames != "every" and self.every != 1:
            raise ValueError(f"every={self.every} needs frames='every', found frames={self.frames!r}")
        if self.workspace_min is not None or self.workspace_max is not None:
            lo = self.workspace_min or _PERACT_MIN
            hi = self.workspace_max or _PERACT_MAX
            if not all(math.isfinite(v) for v in (*lo, *hi)) or any(a >= b for a, b in zip(lo, hi)):
                raise ValueError(
                    f"workspace: expected finite workspace_min < workspace_max per axis, found {lo} / {hi}")
            check_float16_workspace(self.points_dtype, lo, hi)
        if self.depth_encoding == "uint16" and self.depth_scale * 65535 < 2.0:
            raise ValueError(f"depth_scale={self.depth_scale}: uint16 depth would end below 2 m; use at least 3.1e-5")
        if self.depth_codec == "png" and self.depth_encoding == "float16":
            raise ValueError("depth_codec='png' stores uint16 depth units; float16 depth has no PNG form: use "
                             "depth_encoding='uint16' or depth_codec='npy'")
        return self

    @property
    def depth_codec_used(self) -> Literal["png", "npy"]:
        """The depth and mask codec in effect: ``depth_codec``, or its default for the depth encoding."""
        if self.depth_codec is not None:
            return self.depth_codec
        return "png" if self.depth_encoding == "uint16" else "npy"

    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The resolved crop box ``(lower, upper)`` (ValueError before :func:`resolve_records_workspace`)."""
        if self.workspace_min is None and self.workspace_max is None:
            raise ValueError("records config: the workspace is not resolved yet (resolve_records_workspace)")
        return self.workspace_min or _PERACT_MIN, self.workspace_max or _PERACT_MAX

    @property
    def frames_spec(self) -> str:
        """The frame selection as the CLI spells it: ``all``, ``keyframes`` or ``every:K``."""
        return f"every:{self.every}" if self.frames == "every" else self.frames


def check_float16_workspace(points_dtype: str, lo: Any, hi: Any) -> None:
    """Refuse float16 points for a workspace reaching beyond +-:data:`FLOAT16_POINT_LIMIT_M` (ValueError)."""
    if points_dtype == "float16" and max(abs(float(v)) for v in (*lo, *hi)) > FLOAT16_POINT_LIMIT_M:
        raise ValueError(
            f"points_dtype='float16' keeps points within 1 mm only inside +-{FLOAT16_POINT_LIMIT_M:g} m; the "
            f"workspace {tuple(lo)} / {tuple(hi)} reaches beyond: use points_dtype='float32'"
        )


def resolve_records_workspace(cfg: RecordsConfig, dataset: Path) -> tuple[RecordsConfig, ResolvedWorkspace]:
    """Resolve the records workspace once for ``dataset``: the config with ``workspace_min/max`` set, and its record.

    Order: explicit ``workspace_min``/``workspace_max``; else ``cfg.workspace`` when set; else the box augment wrote
    into ``dataset.json``; else ``auto`` resolved here (geometry/workspace.py).

    Raises:
        RecordsError: an unreadable dataset, ``auto`` with nothing to fit, or float16 points for a box beyond +-2 m.
    """
    from dynarend_data.errors import DynarendError, RecordsError
    from dynarend_data.formats import DatasetManifest
    from dynarend_data.formats.common import ResolvedWorkspace
    from dynarend_data.geometry.workspace import resolve_workspace

    if cfg.workspace_min is not None or cfg.workspace_max is not None:
        lo, hi = cfg.bounds
        rec = ResolvedWorkspace(lower=lo, upper=hi, setting="bounds", resolved="bounds")
    else:
        found: ResolvedWorkspace | None = None
        if cfg.workspace is None:
            try:
                found = DatasetManifest.load(dataset / DatasetManifest.FILENAME).workspace
            except DynarendError as err:
                raise RecordsError(f"{dataset}: not a dataset: {err}") from err
        if found is not None:
            rec = found
        else:
            try:
                rec = cast("ResolvedWorkspace", resolve_workspace(cfg.workspace or "auto", dataset).record())
            except DynarendError as err:
                raise RecordsError(f"{dataset}: {err}") from err
    try:
        check_float16_workspace(cfg.points_dtype, rec.lower, rec.upper)
    except ValueError as err:
        raise RecordsError(f"{dataset}: {err} (or give --workspace)") from err
    return cfg.model_copy(update={"workspace_min": tuple(rec.lower), "workspace_max": tuple(rec.upper)}), rec
