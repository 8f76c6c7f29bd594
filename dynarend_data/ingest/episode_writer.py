"""Write any log as a dataset episode: :class:`EpisodeWriter`, frame by frame, for recordings that are not bags.

A UR-RTDE ``.npy`` log, a CSV of joints and poses, a folder of RGB-D images: anything you can read in Python
becomes an episode of the same store and manifests ``dynarend ingest`` writes (``DATASET/episodes/<id>/`` with
``episode.zarr/`` and ``episode.json``, and ``DATASET/dataset.json``), so ``dynarend keyframe``, ``augment``,
``records`` and ``validate`` run on it unchanged. The API follows LeRobot's recording API
(``LeRobotDataset.create(...)``, ``dataset.add_frame(frame)``, ``dataset.save_episode()``): describe the cameras and
the robot once, add frames in time order, close::

    from dynarend_data import CameraSpec, EpisodeWriter, RobotSpec

    cam = CameraSpec(name="front", width=640, height=480, K=[[615, 0, 320], [0, 615, 240], [0, 0, 1]],
                     T_base_cam=T_base_front)               # a fixed camera; leave T_base_cam out for a moving one
    with EpisodeWriter("my_dataset", "pick_00", cameras=[cam], robot=RobotSpec(joint_names=names),
                       instruction="pick up the red block") as writer:
        for t_ns, rgb, depth_mm, q, ee_pose7, is_open in my_log:
            writer.add_frame(t_ns, rgb={"front": rgb}, depth={"front": depth_mm},   # uint16 * depth_scale metres
                             state={"joint_pos": q, "ee_pose": ee_pose7, "gripper_open": is_open})
    # leaving the ``with`` block calls close(); an exception inside it leaves nothing behind

Conventions (those of :mod:`dynarend_data.ingest.types`): ``T_base_cam`` maps OpenCV camera coordinates (x right,
y down, z forward) into the robot base frame; ``ee_pose`` is ``[x, y, z, qx, qy, qz, qw]`` in the base frame
(quaternion xyzw, normalised here); times are integer nanoseconds, strictly increasing; depth is z-depth.

**Atomic.** Nothing is visible in the dataset until :meth:`EpisodeWriter.close` returns. Frames are validated as
they are added (errors name the frame index, the camera and the field) and spooled, uncompressed, into a hidden
folder beside the dataset (``.<dataset>.<id>.XXXX.spool``): the store's arrays are sized up front and the frame
count is only known at the end, so memory stays bounded by one frame while the disk briefly holds the episode
twice. :meth:`~EpisodeWriter.close` streams the spool through :func:`~dynarend_data.ingest.store_writer.write_episode`
(which builds the episode in a temporary folder and renames it into place), then adds the episode to
``dataset.json`` (created when missing) with an atomic write under a lock file, and removes the spool. On any
error, or :meth:`~EpisodeWriter.abort`, the spool is removed and the dataset is left as it was.

Resampling: a robot logged at 100 Hz and cameras at 30 Hz meet on the camera stamps. :func:`resample` does
``nearest`` or ``linear`` interpolation of vectors, :func:`resample_pose7` interpolates poses (linear position,
slerp rotation); both refuse a target time outside the source's time span instead of extrapolating.
:func:`rotvec_to_quat_xyzw` converts UR's rotation vectors (``actual_TCP_pose[3:6]``).

Files: :func:`read_image` (RGB, not OpenCV's BGR; raw uint16 depth), :func:`read_intrinsics` (a camera_info YAML in
any spelling, or any calibration file with intrinsics), :func:`read_tum_poses` (a TUM RGB-D trajectory). Worked
examples (a UR-RTDE ``.npz`` log with cameras; a folder of RGB-D images with a poses file): ``examples/`` and
``docs/own_logs.md``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import decimal
import hashlib
import math
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from dynarend_data.errors import DynarendError, GeometryError, IngestError
from dynarend_data.formats.base import Frozen
from dynarend_data.geometry.cameras import CameraIntrinsics

__all__ = [
    "CameraSpec",
    "EpisodeWriter",
    "RobotSpec",
    "read_image",
    "read_intrinsics",
    "read_tum_poses",
    "resample",
    "resample_pose7",
    "rotvec_to_quat_xyzw",
]

STATE_KEYS = ("ee_pose", "gripper_open", "joint_pos", "joint_vel")
"""The keys :meth:`EpisodeWriter.add_frame` accepts in ``state``."""
_QUAT_NORM_TOL = 1e-3  # |‖q‖ - 1| beyond which an ee_pose quaternion is refused rather than normalised
_CALLS = {"closed": "close()", "aborted": "abort() (or an error)"}
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


# ------------------------------------------------------------------------------------------------------ specs


class CameraSpec(Frozen):
    """One camera of an episode written by :class:`EpisodeWriter`.

    Attributes:
        name: camera name (``front``, ``wrist``, ...): letters, digits, ``_ . -``.
        width: image width in pixels.
        height: image height in pixels.
        K: (3, 3) camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` of the images as given to ``add_frame``.
        distortion_model: ``none``, ``plumb_bob``, ``rational_polynomial``, ``equidistant`` (or an alias such as
            ``brown_conrady``); the images are stored as given (not undistorted).
        D: distortion coefficients in OpenCV order.
        T_base_cam: (4, 4) pose of a fixed camera in the base frame; None for a moving camera (a wrist camera, a
            hand-held camera), whose pose every ``add_frame`` call gives in ``T_base_cam={name: (4, 4)}``.
        has_depth: whether every frame carries a depth image registered to the RGB image (same pixels and K).
        depth_scale: metres per unit of integer depth images given to ``add_frame`` (0.001: millimetres, as most
            RGB-D drivers and PNG folders store it; TUM RGB-D uses 1 / 5000). Float depth is taken as metres.
    """

    name: str = Field(pattern=_NAME.pattern)
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    K: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    distortion_model: str = "none"
    D: tuple[float, ...] = ()
    T_base_cam: tuple[tuple[float, float, float, float], ...] | None = None
    has_depth: bool = True
    depth_scale: float = Field(0.001, gt=0)

    def __init__(self, **data: Any) -> None:
        """Validate the spec; IngestError naming the camera and the field on a bad value."""
        _init_spec(self, f"camera {data.get('name')!r}", data)

    @field_validator("K", "D", mode="before")
    @classmethod
    def _plain(cls, value: Any) -> Any:
        return np.asarray(value, dtype=np.float64).tolist() if isinstance(value, np.ndarray) else value

    @field_validator("T_base_cam", mode="before")
    @classmethod
    def _rigid(cls, value: Any) -> Any:
        if value is None:
            return None
        from dynarend_data.geometry.se3 import as_transform

        try:
            return as_transform(value, name="T_base_cam").tolist()
        except GeometryError as err:
            raise ValueError(str(err)) from None

    @model_validator(mode="after")
    def _intrinsics_valid(self) -> CameraSpec:
        self.intrinsics()  # CalibrationError -> reported by pydantic as a ValueError naming the camera
        return self

    @classmethod
    def from_intrinsics(
        cls,
        name: str,
        intrinsics: CameraIntrinsics,
        T_base_cam: Any = None,
        *,
        has_depth: bool = True,
        depth_scale: float = 0.001,
    ) -> CameraSpec:
        """Build a spec from :class:`~dynarend_data.geometry.cameras.CameraIntrinsics`."""
        return cls(
            name=name,
            width=intrinsics.width,
            height=intrinsics.height,
            K=intrinsics.K.tolist(),
            distortion_model=intrinsics.distortion_model,
            D=intrinsics.D,
            T_base_cam=None if T_base_cam is None else np.asarray(T_base_cam, dtype=np.float64).tolist(),
            has_depth=has_depth,
            depth_scale=depth_scale,
        )

    def intrinsics(self) -> CameraIntrinsics:
        """The camera's :class:`~dynarend_data.geometry.cameras.CameraIntrinsics`."""
        from dynarend_data.errors import CalibrationError

        try:
            return CameraIntrinsics.from_K(self.K, self.width, self.height, self.distortion_model, self.D)
        except CalibrationError as err:
            raise ValueError(f"camera {self.name!r}: {err}") from None

    @property
    def moving(self) -> bool:
        """True when the camera's pose comes with every frame."""
        return self.T_base_cam is None


class RobotSpec(Frozen):
    """The robot of an episode written by :class:`EpisodeWriter`.

    Attributes:
        joint_names: names of the values of ``state["joint_pos"]`` (and ``joint_vel``); empty for a recording
            without joint states (then ``joint_pos`` must not be given).
        base_frame: name of the frame poses are expressed in.
        ee_frame: name of the end-effector (TCP) frame ``state["ee_pose"]`` locates.
    """

    joint_names: tuple[str, ...] = ()
    base_frame: str = "base"
    ee_frame: str = "ee"

    def __init__(self, **data: Any) -> None:
        """Validate the spec; IngestError naming the field on a bad value."""
        _init_spec(self, "robot", data)

    @field_validator("joint_names")
    @classmethod
    def _unique(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(names)) != len(names):
            raise ValueError(f"expected unique joint names, found {list(names)}")
        return names


def _init_spec(model: Frozen, what: str, data: dict[str, Any]) -> None:
    from pydantic import ValidationError as PydanticValidationError

    from dynarend_data.formats.base import describe_validation_error

    try:
        Frozen.__init__(model, **data)
    except PydanticValidationError as err:
        raise IngestError(f"{what}: {describe_validation_error(err)}") from err


# --------------------------------------------------------------------------------------------------- helpers


def rotvec_to_quat_xyzw(rotvec: Any) -> np.ndarray:
    """Convert rotation vectors (axis * angle in radians, as UR's ``actual_TCP_pose[3:6]``) to quaternions xyzw.

    The quaternion is ``[sin(a / 2) * axis, cos(a / 2)]`` with ``a = |rotvec|`` (exact for ``a -> 0``, where the
    axis is undefined), sign-canonicalised to ``w >= 0``.

    Args:
        rotvec: (..., 3) rotation vectors.

    Returns:
        (..., 4) float64 unit quaternions ``[qx, qy, qz, qw]``.

    Raises:
        GeometryError: on a wrong shape or non-finite values.
    """
    r = np.asarray(rotvec, dtype=np.float64)
    if r.shape[-1:] != (3,):
        raise GeometryError(f"rotvec: expected shape (..., 3), found {r.shape}")
    if not np.all(np.isfinite(r)):
        raise GeometryError("rotvec: expected finite values, found NaN or infinity")
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 - a^2/48 as a -> 0
    scale = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 1e-8, angle, 1.0), 0.5 - angle**2 / 48.0)
    q = np.concatenate([r * scale, np.cos(half)], axis=-1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def _check_times(t_src_ns: Any, t_dst_ns: Any, n_values: int) -> tuple[np.ndarray, np.ndarray]:
    t_src = np.asarray(t_src_ns, dtype=np.int64).reshape(-1)
    t_dst = np.asarray(t_dst_ns, dtype=np.int64).reshape(-1)
    if len(t_src) != n_values:
        raise IngestError(f"resample: {len(t_src)} source times for {n_values} values")
    if len(t_src) == 0:
        raise IngestError("resample: expected at least one source sample, found none")
    if np.any(np.diff(t_src) <= 0):
        i = int(np.argmax(np.diff(t_src) <= 0))
        raise IngestError(f"resample: expected increasing source times, found {t_src[i + 1]} after {t_src[i]} "
                          f"(sample {i})")
    outside = (t_dst < t_src[0]) | (t_dst > t_src[-1])
    if np.any(outside):
        k = int(np.argmax(outside))
        raise IngestError(
            f"resample: target time {t_dst[k]} ns (target {k}) is outside the source's span [{t_src[0]}, "
            f"{t_src[-1]}] ns; trim the targets to the source (not extrapolated)"
        )
    return t_src, t_dst


def resample(
    t_src_ns: Any, values: Any, t_dst_ns: Any, method: Literal["linear", "nearest"] = "linear"
) -> np.ndarray:
    """Resample a time series onto other times, e.g. a 100 Hz robot stream onto 30 Hz camera stamps.

    ``linear`` interpolates each column between the two source samples around a target time; ``nearest`` takes the
    sample closest in time (ties go to the earlier one); use it for booleans (a gripper flag) and anything that
    must not be blended.

    Args:
        t_src_ns: (N,) increasing source times, ns.
        values: (N, ...) source values.
        t_dst_ns: (M,) target times, ns, within ``[t_src_ns[0], t_src_ns[-1]]``.
        method: ``linear`` or ``nearest``.

    Returns:
        (M, ...) values (float64 for ``linear``; the source dtype for ``nearest``).

    Raises:
        IngestError: when the times are not increasing, their count differs from the values', or a target lies
            outside the source span.
    """
    v = np.asarray(values)
    t_src, t_dst = _check_times(t_src_ns, t_dst_ns, len(v))
    if method == "nearest":
        j = np.searchsorted(t_src, t_dst)
        lo = np.clip(j - 1, 0, len(t_src) - 1)
        hi = np.clip(j, 0, len(t_src) - 1)
        pick = np.where(np.abs(t_src[hi] - t_dst) < np.abs(t_src[lo] - t_dst), hi, lo)
        return v[pick]
    if method != "linear":
        raise IngestError(f"resample: method expected 'linear' or 'nearest', found {method!r}")
    if len(t_src) == 1:
        return np.repeat(v[:1].astype(np.float64), len(t_dst), 0)
    j = np.clip(np.searchsorted(t_src, t_dst), 1, len(t_src) - 1)
    a = ((t_dst - t_src[j - 1]) / (t_src[j] - t_src[j - 1])).reshape((-1,) + (1,) * (v.ndim - 1))
    return np.asarray(v[j - 1] * (1.0 - a) + v[j] * a, dtype=np.float64)


def resample_pose7(t_src_ns: Any, pose7: Any, t_dst_ns: Any) -> np.ndarray:
    """Resample poses ``[x, y, z, qx, qy, qz, qw]``: linear in position, slerp in rotation (w >= 0 out).

    Args:
        t_src_ns: (N,) increasing source times, ns.
        pose7: (N, 7) source poses.
        t_dst_ns: (M,) target times, ns, within the source span.

    Returns:
        (M, 7) float64 poses.

    Raises:
        IngestError: as :func:`resample`, or on poses of the wrong shape.
    """
    from dynarend_data.ingest.rosbag import _interp_pose7

    p = np.asarray(pose7, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7:
        raise IngestError(f"resample_pose7: expected poses of shape (N, 7), found {p.shape}")
    t_src, t_dst = _check_times(t_src_ns, t_dst_ns, len(p))
    return _interp_pose7(t_src, p, t_dst)


def read_image(path: Path | str, *, depth: bool = False) -> np.ndarray:
    """Read an image file for :meth:`EpisodeWriter.add_frame`: RGB (not OpenCV's BGR) or raw integer depth.

    Args:
        path: a PNG (or any format OpenCV reads; depth needs a lossless 16-bit one such as PNG or TIFF).
        depth: read a single-channel depth image as stored (uint16 units, e.g. millimetres; no scaling here: give
            the units as ``CameraSpec.depth_scale``); else an 8-bit colour image.

    Returns:
        (H, W, 3) uint8 RGB, or (H, W) uint16 (or float32, for a float TIFF) depth.

    Raises:
        IngestError: naming the file when it is missing or unreadable, or when a depth image is not single-channel
            16-bit (an 8-bit PNG has lost the depth) or a colour image is not 8-bit.
    """
    import cv2

    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
    if img is None:
        raise IngestError(f"{p}: expected a readable image file, found {'nothing' if not p.exists() else 'no image'}")
    if depth:
        if img.ndim != 2 or img.dtype not in (np.uint16, np.float32):
            raise IngestError(f"{p}: depth: expected a single-channel uint16 (or float32) image, found "
                              f"{img.shape[2] if img.ndim == 3 else 1} channel(s) of {img.dtype}")
        return img
    if img.dtype != np.uint8:
        raise IngestError(f"{p}: rgb: expected an 8-bit colour image, found {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.ascontiguousarray(cv2.cvtColor(img, code))


def read_intrinsics(path: Path | str) -> CameraIntrinsics:
    """Read one camera's intrinsics from a calibration file, recognised by its content.

    Any layout :func:`~dynarend_data.ingest.calibration.load_calibration_file` accepts that holds intrinsics: a ROS
    camera_info YAML in any of its spellings (``image_width``/``width``, ``camera_matrix: {data: [...]}``, flat
    ``K``, ...), a kalibr camchain, a COLMAP model.

    Raises:
        IngestError: naming the file when it cannot be read, holds no intrinsics, or holds several cameras'.
    """
    from dynarend_data.errors import CalibrationError
    from dynarend_data.ingest.calibration import load_calibration_file

    try:
        cal = load_calibration_file(path)
    except CalibrationError as err:
        raise IngestError(str(err)) from err
    found = [c for c in cal.cameras.values() if c.intrinsics is not None]
    if len(found) != 1:
        raise IngestError(f"{path}: expected the intrinsics of one camera, found {len(found)} "
                          f"({[c.name for c in found]})")
    assert found[0].intrinsics is not None
    return found[0].intrinsics


def read_tum_poses(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM RGB-D trajectory file: one line ``timestamp tx ty tz qx qy qz qw`` per pose, ``#`` comments.

    As the TUM RGB-D benchmark defines it: the timestamp is in seconds, ``t`` the position of the camera's optical
    centre in the world and ``q`` its orientation (unit quaternion, scalar last), so each line is ``T_world_cam``
    (mapping camera coordinates into the world).

    Args:
        path: the file.

    Returns:
        ``(t_ns, T_world_cam)``: (N,) int64 nanoseconds (from the decimal text, exactly) and (N, 4, 4) float64
        poses.

    Raises:
        IngestError: naming the file and line on a line without 8 numbers, a quaternion that is not unit length
            (beyond 1e-3), or times that do not increase.
    """
    from dynarend_data.geometry.se3 import pose7_to_matrix

    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise IngestError(f"{p}: reading the poses file: {err}") from err
    rows: list[list[float]] = []
    stamps: list[int] = []
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            row = [float(x) for x in text]
            # from the text, exactly: epoch seconds in float64 resolve only ~0.2 us
            stamp = int((decimal.Decimal(text[0]) * 1_000_000_000).to_integral_value())
        except (ValueError, ArithmeticError):
            row = []
        if len(row) != 8 or not all(math.isfinite(x) for x in row):
            raise IngestError(f"{p}:{n}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', found {line.strip()!r}")
        norm = math.sqrt(sum(x * x for x in row[4:]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise IngestError(f"{p}:{n}: expected a unit quaternion qx qy qz qw, found norm {norm:.6g}")
        if stamps and stamp <= stamps[-1]:
            raise IngestError(f"{p}:{n}: expected increasing timestamps, found {text[0]} after "
                              f"{stamps[-1] / 1e9:.9f}")
        rows.append(row)
        stamps.append(stamp)
    if not rows:
        raise IngestError(f"{p}: expected at least one pose line, found none")
    a = np.asarray(rows, dtype=np.float64)
    t_ns = np.asarray(stamps, dtype=np.int64)
    q = a[:, 4:] / np.linalg.norm(a[:, 4:], axis=1, keepdims=True)
    return t_ns, pose7_to_matrix(np.concatenate([a[:, 1:4], q], axis=1))


# ---------------------------------------------------------------------------------------------------- writer


class EpisodeWriter:
    """Write one episode of ``dataset`` frame by frame; nothing is visible until :meth:`close`.

    Use it as a context manager (``close()`` on a clean exit, ``abort()`` on an exception) or call
    :meth:`close` / :meth:`abort` yourself. See the module docstring for the conventions and the atomicity.

    Args:
        dataset: the dataset folder (created with its ``dataset.json`` when missing; an existing one, e.g. from
            ``dynarend ingest``, gets the episode added).
        episode_id: the episode's id: letters, digits, ``_ . -``, not starting with ``.``.
        cameras: the cameras (:class:`CameraSpec`), at least one.
        robot: the robot (:class:`RobotSpec`); default: no joints, frames ``base`` / ``ee``.
        instruction: the language instruction of the episode.
        frame_rate_hz: the nominal frame rate; default the median of the frames' stamp intervals (required for a
            one-frame episode, which has none).
        overwrite: replace an episode of the same id (default: an error at construction).
        depth_scale: metres per uint16 unit of the stored depth (the store's, not the input's; 0.001 = mm).
        source: the log this episode comes from (recorded in the manifests; hashed when it is a file or folder).
        source_kind: what kind of log it is (``ur_rtde``, ``rgbd_folder``, ...; default ``custom``).
        keyframe_markers_ns: manual keyframe markers, on the frames' clock.

    Raises:
        IngestError: on a bad id, bad cameras or robot, an existing episode without ``overwrite``, or a
            ``dataset`` that is a file or holds an unreadable ``dataset.json``.
    """

    def __init__(
        self,
        dataset: Path | str,
        episode_id: str,
        *,
        cameras: Sequence[CameraSpec],
        robot: RobotSpec | None = None,
        instruction: str = "",
        frame_rate_hz: float | None = None,
        overwrite: bool = False,
        depth_scale: float = 0.001,
        source: Path | str = "",
        source_kind: str = "custom",
        keyframe_markers_ns: Sequence[int] = (),
    ) -> None:
        from dynarend_data.ingest.store_writer import _check_id

        self.dataset = Path(dataset)
        _check_id(episode_id)
        if not _NAME.match(episode_id):
            raise IngestError(f"episode_id: expected letters, digits, '_', '.', '-' only, found {episode_id!r}")
        self.episode_id = episode_id
        cams = list(cameras)
        if not cams:
            raise IngestError(f"episode {episode_id!r}: expected at least one camera, found none")
        bad = [c for c in cams if not isinstance(c, CameraSpec)]
        if bad:
            raise IngestError(f"episode {episode_id!r}: cameras: expected CameraSpec, found {type(bad[0]).__name__}")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise IngestError(f"episode {episode_id!r}: expected unique camera names, found {names}")
        self.cameras: dict[str, CameraSpec] = {c.name: c for c in cams}
        self.robot = robot if robot is not None else RobotSpec()
        self.instruction = str(instruction)
        if frame_rate_hz is not None and not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
            raise IngestError(f"frame_rate_hz: expected a positive number, found {frame_rate_hz!r}")
        self.frame_rate_hz = frame_rate_hz
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise IngestError(f"depth_scale: expected a positive number, found {depth_scale!r}")
        self.depth_scale = float(depth_scale)
        self.overwrite = overwrite
        self.source = str(source)
        self.source_kind = source_kind
        self.keyframe_markers_ns = [int(m) for m in keyframe_markers_ns]
        self.warnings: list[str] = []
        self._check_target()

        self._t_ns: list[int] = []
        self._ee: list[np.ndarray | None] = []
        self._gripper: list[bool | None] = []
        self._joint_pos: list[np.ndarray | None] = []
        self._joint_vel: list[np.ndarray | None] = []
        self._state: str = "open"  # open | closed | aborted
        self.dataset.parent.mkdir(parents=True, exist_ok=True)
        self._spool = Path(
            tempfile.mkdtemp(prefix=f".{self.dataset.name}.{episode_id}.", suffix=".spool", dir=self.dataset.parent)
        )

    # ------------------------------------------------------------------------------------------------ context
    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __len__(self) -> int:
        """Number of frames added so far."""
        return len(self._t_ns)

    def __repr__(self) -> str:
        return (f"EpisodeWriter({str(self.dataset)!r}, {self.episode_id!r}, cameras={list(self.cameras)}, "
                f"frames={len(self)}, {self._state})")

    # ---------------------------------------------------------------------------------------------- checks
    def _check_target(self) -> None:
        from dynarend_data.formats import DatasetManifest

        if self.dataset.exists() and not self.dataset.is_dir():
            raise IngestError(f"{self.dataset}: expected a dataset folder, found a file")
        manifest = self.dataset / DatasetManifest.FILENAME
        if manifest.exists():
            try:
                DatasetManifest.load(manifest)
            except DynarendError as err:
                raise IngestError(f"{manifest}: cannot add an episode to it: {err}") from err
        if (self.dataset / "episodes" / self.episode_id).exists() and not self.overwrite:
            raise IngestError(
                f"{self.dataset / 'episodes' / self.episode_id} exists (pass overwrite=True to replace it)"
            )

    def _error(self, what: str) -> IngestError:
        return IngestError(f"episode {self.episode_id!r}: frame {len(self._t_ns)}: {what}")

    def _image(self, images: Mapping[str, Any] | None, kind: str, expected: list[str]) -> dict[str, np.ndarray]:
        got = dict(images or {})
        extra = sorted(set(got) - set(self.cameras))
        if extra:
            raise self._error(f"{kind} for unknown camera(s) {extra}; the cameras are {list(self.cameras)}")
        missing = [c for c in expected if c not in got]
        if missing:
            raise self._error(f"camera {missing[0]!r}: expected a {kind} image, found none (given: {sorted(got)})")
        out: dict[str, np.ndarray] = {}
        for name in expected:
            cam = self.cameras[name]
            a = np.asarray(got[name])
            if kind == "rgb":
                if a.dtype != np.uint8:
                    raise self._error(f"camera {name!r}: rgb: expected dtype uint8, found {a.dtype}")
                if a.shape != (cam.height, cam.width, 3):
                    raise self._error(f"camera {name!r}: rgb: expected shape ({cam.height}, {cam.width}, 3) "
                                      f"(H, W, RGB), found {a.shape}")
                out[name] = a
                continue
            if a.shape != (cam.height, cam.width):
                raise self._error(f"camera {name!r}: depth: expected shape ({cam.height}, {cam.width}), "
                                  f"found {a.shape}")
            if np.issubdtype(a.dtype, np.floating):
                d = a.astype(np.float32)
            elif a.dtype in (np.uint16, np.uint8, np.uint32, np.int32):
                if a.dtype == np.int32 and np.any(a < 0):
                    raise self._error(f"camera {name!r}: depth: found negative integer depth")
                d = (a.astype(np.float64) * cam.depth_scale).astype(np.float32)
            else:
                raise self._error(f"camera {name!r}: depth: expected float metres or uint16 units of depth_scale "
                                  f"({cam.depth_scale:g} m), found dtype {a.dtype}")
            n_neg = int(np.count_nonzero(d < 0))
            if n_neg:
                raise self._error(f"camera {name!r}: depth: expected metres >= 0 (0 or NaN = no measurement), "
                                  f"found {n_neg} negative pixels")
            out[name] = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
        return out

    def _state_values(self, state: Mapping[str, Any] | None) -> tuple[Any, Any, Any, Any]:
        st = dict(state or {})
        unknown = sorted(set(st) - set(STATE_KEYS))
        if unknown:
            raise self._error(f"state: unknown key(s) {unknown}; expected some of {list(STATE_KEYS)}")
        ee = st.get("ee_pose")
        if ee is not None:
            ee = np.asarray(ee, dtype=np.float64)
            if ee.shape != (7,):
                raise self._error(f"state['ee_pose']: expected shape (7,) [x, y, z, qx, qy, qz, qw], found "
                                  f"{ee.shape}")
            if not np.all(np.isfinite(ee)):
                raise self._error(f"state['ee_pose']: expected finite values, found {ee.tolist()}")
            norm = float(np.linalg.norm(ee[3:]))
            if abs(norm - 1.0) > _QUAT_NORM_TOL:
                raise self._error(f"state['ee_pose']: expected a unit quaternion xyzw in [3:7], found norm "
                                  f"{norm:.6g} (is it a rotation vector or Euler angles? convert it first)")
            ee = ee.copy()
            ee[3:] /= norm
        g = st.get("gripper_open")
        if g is not None:
            if not isinstance(g, bool | np.bool_) and not (isinstance(g, int | np.integer) and int(g) in (0, 1)):
                raise self._error(f"state['gripper_open']: expected True, False or None, found {g!r}")
            g = bool(g)
        J = len(self.robot.joint_names)
        vectors: list[np.ndarray | None] = []
        for key in ("joint_pos", "joint_vel"):
            v = st.get(key)
            if v is None:
                if key == "joint_pos" and J:
                    raise self._error(f"state['joint_pos']: expected {J} values ({', '.join(self.robot.joint_names)})"
                                      f", found none")
                vectors.append(None)
                continue
            if not J:
                raise self._error(f"state[{key!r}]: given, but the robot has no joint_names (RobotSpec)")
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (J,):
                raise self._error(f"state[{key!r}]: expected shape ({J},) for joints "
                                  f"{list(self.robot.joint_names)}, found {v.shape}")
            if not np.all(np.isfinite(v)):
                raise self._error(f"state[{key!r}]: expected finite values, found {v.tolist()}")
            vectors.append(v.copy())
        return ee, g, vectors[0], vectors[1]

    def _poses(self, T_base_cam: Mapping[str, Any] | None) -> dict[str, np.ndarray]:
        from dynarend_data.geometry.se3 import as_transform

        got = dict(T_base_cam or {})
        moving = [n for n, c in self.cameras.items() if c.moving]
        extra = sorted(set(got) - set(moving))
        if extra:
            raise self._error(f"T_base_cam for camera(s) {extra}, which are not moving cameras (moving: {moving}; "
                              f"a fixed camera's pose is its CameraSpec.T_base_cam)")
        out = {}
        for name in moving:
            if name not in got:
                raise self._error(f"camera {name!r} moves: expected its T_base_cam (4, 4), found none")
            try:
                out[name] = as_transform(got[name], name=f"camera {name!r}: T_base_cam")
            except GeometryError as err:
                raise self._error(str(err)) from err
        return out

    # ------------------------------------------------------------------------------------------------- frames
    def add_frame(
        self,
        t_ns: int,
        *,
        rgb: Mapping[str, Any],
        depth: Mapping[str, Any] | None = None,
        state: Mapping[str, Any] | None = None,
        T_base_cam: Mapping[str, Any] | None = None,
    ) -> None:
        """Validate one frame and spool it.

        Args:
            t_ns: the frame's time, integer nanoseconds, greater than the previous frame's.
            rgb: camera name -> (H, W, 3) uint8 RGB (not BGR), for every camera.
            depth: camera name -> (H, W) depth, for every camera with ``has_depth``: float metres, or integer units
                of the camera's ``depth_scale``; 0 and NaN mean no measurement.
            state: any of ``ee_pose`` (7,) xyz + quat xyzw in the base frame, ``gripper_open`` (bool or None for
                unknown), ``joint_pos`` (J,) and ``joint_vel`` (J,) in the order of ``RobotSpec.joint_names``
                (``joint_pos`` is required when the robot has joints). Missing keys are stored as unknown.
            T_base_cam: camera name -> (4, 4) pose, for every moving camera (and only those).

        Raises:
            IngestError: naming the frame index, the camera and the field, on anything malformed; the writer stays
                usable (the bad frame is not added).
        """
        if self._state != "open":
            raise IngestError(f"episode {self.episode_id!r}: add_frame after {_CALLS[self._state]}")
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
            raise self._error(f"t_ns: expected integer nanoseconds, found {type(t_ns).__name__} {t_ns!r} (seconds? "
                              f"pass round(t_s * 1e9))")
        t = int(t_ns)
        if self._t_ns and t <= self._t_ns[-1]:
            raise self._error(f"t_ns: expected times increasing, found {t} after {self._t_ns[-1]} at frame "
                              f"{len(self._t_ns) - 1}")
        rgbs = self._image(rgb, "rgb", list(self.cameras))
        depths = self._image(depth, "depth", [n for n, c in self.cameras.items() if c.has_depth])
        ee, g, jp, jv = self._state_values(state)
        poses = self._poses(T_base_cam)
        arrays = {f"rgb/{n}": a for n, a in rgbs.items()}
        arrays |= {f"depth/{n}": a for n, a in depths.items()}
        arrays |= {f"pose/{n}": a for n, a in poses.items()}
        path = self._spool / f"{len(self._t_ns):08d}.npz"
        try:
            with path.open("wb") as fh:
                np.savez(fh, **arrays)  # type: ignore[arg-type]
        except OSError as err:
            raise self._error(f"spooling the frame to {path} failed: {err}") from err
        self._t_ns.append(t)
        self._ee.append(ee)
        self._gripper.append(g)
        self._joint_pos.append(jp)
        self._joint_vel.append(jv)

    def _frames(self) -> Iterator[Any]:
        from dynarend_data.ingest.types import SyncedFrame

        for i, t in enumerate(self._t_ns):
            with np.load(self._spool / f"{i:08d}.npz") as z:
                arrays = {k: z[k] for k in z.files}
            yield SyncedFrame(
                t_ns=t,
                rgb={k[4:]: v for k, v in arrays.items() if k.startswith("rgb/")},
                depth_m={k[6:]: v for k, v in arrays.items() if k.startswith("depth/")},
                T_base_cam={k[5:]: v for k, v in arrays.items() if k.startswith("pose/")},
                joint_pos=self._joint_pos[i],
                joint_vel=self._joint_vel[i],
                ee_pose=self._ee[i],
                gripper_open=self._gripper[i],
            )

    def _rate(self) -> float:
        if self.frame_rate_hz is not None:
            return float(self.frame_rate_hz)
        if len(self._t_ns) < 2:
            raise IngestError(f"episode {self.episode_id!r}: one frame has no frame rate: pass frame_rate_hz")
        return 1e9 / float(np.median(np.diff(np.asarray(self._t_ns, dtype=np.int64)).astype(np.float64)))

    # -------------------------------------------------------------------------------------------------- close
    def close(self) -> Path:
        """Write the episode into the dataset and add it to ``dataset.json``; return the episode folder.

        Raises:
            IngestError: with no frames, or when writing fails (the dataset is then left as it was).
        """
        if self._state != "open":
            raise IngestError(f"episode {self.episode_id!r}: close after {_CALLS[self._state]}")
        try:
            if not self._t_ns:
                raise IngestError(f"episode {self.episode_id!r}: expected at least one frame, found none")
            target = self._write()
        except BaseException:
            self.abort()
            raise
        self._state = "closed"
        shutil.rmtree(self._spool, ignore_errors=True)
        return target

    def abort(self) -> None:
        """Drop every frame added; the dataset is left as it was. Safe to call more than once."""
        if self._state == "open":
            self._state = "aborted"
        shutil.rmtree(self._spool, ignore_errors=True)

    def _write(self) -> Path:
        from dynarend_data.dataset.hashes import sha256_of
        from dynarend_data.ingest.store_writer import write_episode
        from dynarend_data.ingest.types import CameraInfo, DepthRegistration, SourceEpisode

        registered = DepthRegistration(  # what episode.json records as the depth_to_color of a camera with depth
            "driver", "EpisodeWriter: the caller gives depth on the colour pixels (CameraSpec: one K, one size)",
            np.eye(4))

        cams = [
            CameraInfo(c.name, c.intrinsics(), None if c.T_base_cam is None else np.asarray(c.T_base_cam),
                       c.has_depth, registered if c.has_depth else None)
            for c in self.cameras.values()
        ]
        src_path = Path(self.source) if self.source else None
        sha = sha256_of(src_path) if src_path is not None and src_path.exists() else ""
        src = SourceEpisode(
            episode_id=self.episode_id,
            source_path=self.source,
            source_kind=self.source_kind,
            cameras=cams,
            joint_names=list(self.robot.joint_names),
            frame_count=len(self._t_ns),
            frame_rate_hz=self._rate(),
            frames=self._frames(),
            instruction=self.instruction,
            base_frame=self.robot.base_frame,
            ee_frame=self.robot.ee_frame,
            keyframe_markers_ns=self.keyframe_markers_ns,
        )
        episodes_dir = self.dataset / "episodes"
        target = episodes_dir / self.episode_id
        with _dataset_lock(self.dataset):
            self._check_target()
            created = not self.dataset.exists()
            try:
                manifest = write_episode(src, episodes_dir, overwrite=self.overwrite, depth_scale=self.depth_scale,
                                         source_sha256=sha)
                self.warnings += src.warnings
                try:
                    self._update_dataset(manifest.frame_count, sha, list(manifest.cameras))
                except BaseException:
                    shutil.rmtree(target, ignore_errors=True)
                    raise
            except BaseException:
                if created:  # write_episode made DATASET/episodes/: take it away again
                    shutil.rmtree(self.dataset, ignore_errors=True)
                raise
        return target

    def _update_dataset(self, frame_count: int, sha: str, cameras: list[str]) -> None:
        from dynarend_data import __version__
        from dynarend_data.formats import DatasetEpisode, DatasetManifest, StageRecord, config_hash

        path = self.dataset / DatasetManifest.FILENAME
        old = DatasetManifest.load(path) if path.exists() else None
        episodes = [e for e in (old.episodes if old else []) if e.id != self.episode_id]
        episodes.append(DatasetEpisode(id=self.episode_id, source=self.source or "<EpisodeWriter>",
                                       source_sha256=sha, frame_count=frame_count))
        episodes.sort(key=lambda e: e.id)
        all_cams = list(old.cameras) if old else []
        all_cams += [c for c in cameras if c not in all_cams]
        now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        writer_cfg = {
            "writer": "EpisodeWriter",
            "depth_scale": self.depth_scale,
            "cameras": {n: c.model_dump(mode="json") for n, c in self.cameras.items()},
            "robot": self.robot.model_dump(mode="json"),
        }
        input_hash = hashlib.sha256("".join(sorted(e.source_sha256 for e in episodes)).encode()).hexdigest()
        stages = dict(old.stages) if old else {}
        stages["ingest"] = StageRecord(config_hash=config_hash(writer_cfg), input_hash=input_hash, finished_at=now,
                                       version=__version__)
        DatasetManifest(
            created_by=old.created_by if old else __version__,
            episodes=episodes,
            cameras=all_cams,
            stages=stages,
        ).save(path)


@contextlib.contextmanager
def _dataset_lock(dataset: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the folder holding ``dataset`` while its manifest is read, changed and written.

    The lock is on the parent directory itself, so no lock file is left behind; writers of other datasets in the
    same folder wait for each other, which costs little (the lock is held while one episode is written).
    """
    import fcntl
    import os

    fd = os.open(dataset.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock
