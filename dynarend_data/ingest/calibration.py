"""Camera calibration for ingest: CameraInfo intrinsics, the tf tree, and calibration files.

Three sources, combined by the ingest runner into ``T_base_cam`` per camera (per frame for a moving camera):

* :func:`intrinsics_from_camera_info`: a ``sensor_msgs/CameraInfo`` (ROS1 ``K/D`` or ROS2 ``k/d`` fields) ->
  :class:`~dynarend_data.geometry.cameras.CameraIntrinsics`.
* :class:`TfBuffer`: the ``/tf`` and ``/tf_static`` tree, interpolated in time (linear translation, slerp rotation)
  and vectorised over many frame times.
* :func:`load_calibration_file`: kalibr ``camchain.yaml``, easy_handeye(2) YAML, a ROS ``camera_info`` YAML, a plain
  4x4 matrix (YAML / JSON / text / ``.npy``) or a COLMAP model folder -> :class:`CalibrationFile`.

Frame conventions (the package's): ``T_a_b`` maps coordinates in frame ``b`` into frame ``a``. A tf message from
``header.frame_id`` (parent) to ``child_frame_id`` is ``T_parent_child``. Conventions of the file formats, as their
sources define them:

* kalibr ``T_cn_cnm1`` of camera ``n`` maps camera ``n-1`` coordinates into camera ``n`` (kalibr wiki, "yaml
  formats": ``cam1: T_cn_cnm1 = T_c1_c0``), so ``T_cam0_camN = T_cam0_cam(N-1) @ inv(T_cn_cnm1[N])``. kalibr
  ``radtan`` coefficients ``[k1, k2, r1, r2]`` are OpenCV's ``(k1, k2, p1, p2)`` (same formula in aslam_cv);
  ``equidistant`` ``[k1, k2, k3, k4]`` is OpenCV fisheye.
* easy_handeye publishes its result as a tf from ``robot_base_frame`` (eye-on-base) or ``robot_effector_frame``
  (eye-on-hand) to ``tracking_base_frame`` (the camera frame the marker tracker reports in), so ``transformation``
  is ``T_base_camera`` or ``T_effector_camera``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dynarend_data.errors import CalibrationError, GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics, normalize_distortion_model
from dynarend_data.geometry.se3 import (
    compose,
    invert,
    make_transform,
    matrix_to_quat_xyzw,
    orthonormalize,
    orthonormalize_transform,
    quat_xyzw_to_matrix,
    rotation_angle,
    slerp,
)

__all__ = [
    "ACCEPTED_LAYOUTS",
    "CalibrationEntry",
    "CalibrationFile",
    "CalibrationKind",
    "RecordingCamera",
    "TfBuffer",
    "apply_calibration",
    "intrinsics_from_camera_info",
    "load_calibration_file",
    "normalize_frame_id",
]

DEFAULT_MAX_EXTRAPOLATION_NS = 100_000_000  # 100 ms

_QUAT_NORM2_TOL = 1e-2  # tf2's tolerance on |q|^2 - 1 for a quaternion read from a message or file


# ------------------------------------------------------------------------------------------------- CameraInfo


def _field(msg: Any, *names: str) -> Any:
    """Return the first attribute of ``msg`` among ``names`` (ROS2 lower-case, ROS1 upper-case), else None."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    return None


def intrinsics_from_camera_info(msg: Any, *, topic: str) -> CameraIntrinsics:
    """Build intrinsics from a deserialised ``sensor_msgs/CameraInfo`` (ROS1 or ROS2).

    Uses ``K`` (3x3 row-major) and ``D`` with ``distortion_model``; ``R`` and ``P`` (rectification of stereo pairs)
    are not used. An all-zero (or empty) ``D`` means no distortion whatever the model name says; the model name is
    still checked, so an unknown name is an error even then. An empty model name with non-zero ``D`` is an error
    too (the coefficients cannot be interpreted without a model).

    Args:
        msg: the message (fields ``K, D`` in ROS1, ``k, d`` in ROS2; ``width``, ``height``, ``distortion_model``).
        topic: the topic it came from, for error messages.

    Returns:
        The intrinsics.

    Raises:
        CalibrationError: naming the topic and field, for a zero size, a zero focal length in ``K`` (an uncalibrated
            camera publishes all zeros), an unknown distortion model (the message lists the accepted names) or
            coefficients that do not fit the model.
    """
    width = int(_field(msg, "width") or 0)
    height = int(_field(msg, "height") or 0)
    if width <= 0 or height <= 0:
        raise CalibrationError(
            f"{topic}: CameraInfo width/height: expected a positive image size, found {width}x{height}"
        )
    K_raw = _field(msg, "k", "K")
    D_raw = _field(msg, "d", "D")
    try:
        K = np.asarray(K_raw if K_raw is not None else (), dtype=np.float64).reshape(-1)
        D = np.asarray(D_raw if D_raw is not None else (), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"{topic}: CameraInfo K/D: expected numeric arrays ({err})") from err
    if K.size != 9:
        raise CalibrationError(f"{topic}: CameraInfo field K: expected 9 values (3x3 row-major), found {K.size}")
    if not np.all(np.isfinite(K)) or K[0] == 0.0 or K[4] == 0.0:
        raise CalibrationError(
            f"{topic}: CameraInfo field K: expected non-zero focal lengths, found fx={K[0]:g}, fy={K[4]:g} "
            f"(K = {K.tolist()}; an uncalibrated camera publishes all zeros)"
        )
    model_name = str(_field(msg, "distortion_model") or "")
    try:
        model = normalize_distortion_model(model_name)
    except CalibrationError as err:
        raise CalibrationError(f"{topic}: CameraInfo {err}") from err
    if not np.any(D != 0.0):
        model, D = "none", np.zeros(0)
    elif model == "none":
        raise CalibrationError(
            f"{topic}: CameraInfo distortion_model {model_name!r} means no distortion, but D has non-zero "
            f"coefficients {D.tolist()}: expected a model name for them (e.g. 'plumb_bob')"
        )
    try:
        return CameraIntrinsics.from_K(K.reshape(3, 3), width, height, distortion_model=model, D=D)
    except CalibrationError as err:
        raise CalibrationError(f"{topic}: CameraInfo {err}") from err


# --------------------------------------------------------------------------------------------------------- tf


def normalize_frame_id(frame_id: str) -> str:
    """Return a tf frame id without the leading ``/`` of ROS1's tf_prefix habit (``"/base"`` -> ``"base"``)."""
    return str(frame_id).lstrip("/")


def _stamp_ns(stamp: Any) -> int:
    """Return a ROS time (``sec`` + ``nanosec`` in ROS2 / rosbags, ``sec`` + ``nsec`` in ROS1) in nanoseconds."""
    nsec: Any = getattr(stamp, "nanosec", None)
    if nsec is None:
        nsec = getattr(stamp, "nsec", 0)
    return int(stamp.sec) * 1_000_000_000 + int(nsec)


@dataclass
class _DynamicEdge:
    """Time-stamped samples of one dynamic transform, kept sorted by time once finalised."""

    pending_t: list[int] = field(default_factory=list)
    pending_v: list[tuple[float, float, float, float, float, float, float]] = field(default_factory=list)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    trans: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    quat: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def finalize(self) -> None:
        """Merge pending samples into the sorted arrays (stable sort; a repeated stamp keeps the last sample)."""
        if not self.pending_t:
            return
        t = np.concatenate([self.t, np.asarray(self.pending_t, dtype=np.int64)])
        v = np.concatenate([np.concatenate([self.trans, self.quat], axis=1), np.asarray(self.pending_v)])
        self.pending_t.clear()
        self.pending_v.clear()
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        keep = np.ones(t.size, dtype=bool)
        keep[:-1] = t[1:] != t[:-1]  # of equal stamps keep the last one added
        self.t = t[keep]
        self.trans = np.ascontiguousarray(v[keep, :3])
        self.quat = np.ascontiguousarray(v[keep, 3:])

    def sample(self, t_ns: np.ndarray, tol_ns: int, what: str) -> np.ndarray:
        """Return ``(N, 4, 4)`` transforms at ``t_ns``, interpolated; clamped within ``tol_ns`` outside the range."""
        self.finalize()
        ts = self.t
        m = ts.size
        lo, hi = int(ts[0]), int(ts[-1])
        early = lo - t_ns
        late = t_ns - hi
        bad = (early > tol_ns) | (late > tol_ns)
        if np.any(bad):
            tb = int(t_ns[int(np.argmax(bad))])
            off = max(lo - tb, tb - hi)
            raise CalibrationError(
                f"{what}: no sample near t = {tb} ns: recorded from {lo} to {hi} ns ({m} samples), "
                f"the time is {off / 1e6:.3f} ms outside, beyond the extrapolation tolerance {tol_ns / 1e6:g} ms"
            )
        if m == 1:
            R = quat_xyzw_to_matrix(self.quat[0])
            return np.broadcast_to(make_transform(R, self.trans[0]), (t_ns.size, 4, 4)).copy()
        i1 = np.clip(np.searchsorted(ts, t_ns, side="right"), 1, m - 1)
        i0 = i1 - 1
        alpha = (t_ns - ts[i0]).astype(np.float64) / (ts[i1] - ts[i0]).astype(np.float64)
        alpha = np.clip(alpha, 0.0, 1.0)
        q = slerp(self.quat[i0], self.quat[i1], alpha)
        trans = self.trans[i0] + alpha[:, None] * (self.trans[i1] - self.trans[i0])
        return make_transform(quat_xyzw_to_matrix(q), trans)


class TfBuffer:
    """The tf tree of a recording: static and time-stamped transforms, looked up between any two frames.

    Each frame has at most one parent. A dynamic edge keeps its samples in arrays sorted by time (sorted once, on
    the first lookup after new samples arrived, so out-of-order arrival is fine); a lookup interpolates between the
    two samples bracketing the time (linear translation, slerp rotation). Outside an edge's recorded range the
    nearest sample is used if it is within ``max_extrapolation_ns``, otherwise the lookup fails. Static transforms
    hold at all times (the latest one published for a frame wins). Frame ids lose a leading ``/``.

    Args:
        max_extrapolation_ns: how far outside the recorded range of a dynamic transform a lookup may clamp to its
            first or last sample, nanoseconds (default 100 ms).
    """

    def __init__(self, max_extrapolation_ns: int = DEFAULT_MAX_EXTRAPOLATION_NS) -> None:
        if max_extrapolation_ns < 0:
            raise CalibrationError(f"max_extrapolation_ns: expected >= 0, found {max_extrapolation_ns}")
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self._parent: dict[str, str] = {}
        self._static: dict[str, np.ndarray] = {}
        self._dynamic: dict[str, _DynamicEdge] = {}
        self._frames: set[str] = set()
        self._deviation: dict[str, float] = {}  # child -> max |R^T R - I| of the matrix it was given as

    # ----------------------------------------------------------------------------------------------- adding

    def add_message(self, msg: Any, *, static: bool) -> int:
        """Add every transform of a deserialised ``tf2_msgs/TFMessage`` (ROS1 or ROS2).

        Args:
            msg: the message (``msg.transforms`` of ``geometry_msgs/TransformStamped``).
            static: True for ``/tf_static`` (time-independent), False for ``/tf``.

        Returns:
            The number of transforms added.

        Raises:
            CalibrationError: on a frame with two parents, an invalid quaternion, or a frame published both static
                and dynamic.
        """
        n = 0
        for ts in msg.transforms:
            tr = ts.transform.translation
            rot = ts.transform.rotation
            self._add_tq(
                ts.header.frame_id,
                ts.child_frame_id,
                None if static else _stamp_ns(ts.header.stamp),
                (float(tr.x), float(tr.y), float(tr.z)),
                (float(rot.x), float(rot.y), float(rot.z), float(rot.w)),
                static,
            )
            n += 1
        return n

    def add(
        self,
        parent: str,
        child: str,
        t_ns: int | None,
        T_parent_child: Any,
        static: bool = False,
        *,
        deviation: float = 0.0,
    ) -> None:
        """Add one transform ``T_parent_child`` (maps child coordinates into the parent frame).

        A rotation within :data:`~dynarend_data.geometry.se3.ORTHONORMAL_TOL` of orthonormal is re-orthonormalised
        (``se3.orthonormalize``); the larger of its deviation and ``deviation`` is kept for
        :meth:`rotation_deviation`.

        Args:
            parent: parent frame id.
            child: child frame id.
            t_ns: its time, nanoseconds (ignored, and may be None, for a static transform).
            T_parent_child: ``(4, 4)`` rigid transform.
            static: whether it holds at all times.
            deviation: the ``max |R^T R - I|`` the matrix had before an earlier re-orthonormalisation (a calibration
                file's, for instance), to be reported with it.

        Raises:
            CalibrationError: on a transform that is not rigid, a frame with two parents, or a frame published both
                static and dynamic.
        """
        try:
            T, measured = orthonormalize_transform(T_parent_child, name=f"tf {parent} -> {child}")
        except GeometryError as err:
            raise CalibrationError(str(err)) from err
        q = matrix_to_quat_xyzw(T[:3, :3])
        self._add_tq(
            parent,
            child,
            t_ns,
            (float(T[0, 3]), float(T[1, 3]), float(T[2, 3])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            static,
        )
        key = normalize_frame_id(child)
        self._deviation[key] = max(self._deviation.get(key, 0.0), measured, float(deviation))

    def _add_tq(
        self,
        parent_id: str,
        child_id: str,
        t_ns: int | None,
        trans: tuple[float, float, float],
        quat: tuple[float, float, float, float],
        static: bool,
    ) -> None:
        """Add one transform given as translation + quaternion xyzw."""
        parent, child = normalize_frame_id(parent_id), normalize_frame_id(child_id)
        if not parent or not child:
            raise CalibrationError(f"tf: expected non-empty frame ids, found parent {parent_id!r}, child {child_id!r}")
        if parent == child:
            raise CalibrationError(f"tf: frame {child!r} given as its own parent")
        n2 = quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]
        if not math.isfinite(n2) or abs(n2 - 1.0) > _QUAT_NORM2_TOL or not all(map(math.isfinite, trans)):
            raise CalibrationError(
                f"tf {parent} -> {child}: expected a unit quaternion and a finite translation, found rotation "
                f"xyzw {list(quat)} (norm {math.sqrt(n2) if math.isfinite(n2) else n2:.6g}), translation {list(trans)}"
            )
        inv_n = 1.0 / math.sqrt(n2)
        quat = (quat[0] * inv_n, quat[1] * inv_n, quat[2] * inv_n, quat[3] * inv_n)
        old = self._parent.get(child)
        if old is None:
            # A new edge must not close a cycle: walk up from the parent.
            f: str | None = parent
            while f is not None:
                if f == child:
                    raise CalibrationError(f"tf {parent} -> {child}: would make a cycle in the tf tree")
                f = self._parent.get(f)
            self._parent[child] = parent
        elif old != parent:
            raise CalibrationError(
                f"tf: frame {child!r} has two parents, {old!r} and {parent!r} (tf frames form a tree: one parent each)"
            )
        if static:
            if child in self._dynamic:
                raise CalibrationError(f"tf {parent} -> {child}: published both on /tf (dynamic) and as static")
            self._static[child] = make_transform(quat_xyzw_to_matrix(np.asarray(quat)), trans)
        else:
            if child in self._static:
                raise CalibrationError(f"tf {parent} -> {child}: published both as static and on /tf (dynamic)")
            if t_ns is None:
                raise CalibrationError(f"tf {parent} -> {child}: a dynamic transform needs a time, found None")
            edge = self._dynamic.get(child)
            if edge is None:
                edge = self._dynamic[child] = _DynamicEdge()
            edge.pending_t.append(int(t_ns))
            edge.pending_v.append((*trans, *quat))
        self._frames.add(parent)
        self._frames.add(child)

    # ---------------------------------------------------------------------------------------------- queries

    def frames(self) -> list[str]:
        """Return all frame ids seen, sorted."""
        return sorted(self._frames)

    def parent(self, frame: str) -> str | None:
        """Return the parent of ``frame``, or None for a root or unknown frame."""
        return self._parent.get(normalize_frame_id(frame))

    def static_transform(self, frame: str) -> np.ndarray | None:
        """Return the static ``T_parent_frame`` of ``frame``, or None when its edge is dynamic or it has none."""
        T = self._static.get(normalize_frame_id(frame))
        return None if T is None else T.copy()

    def is_dynamic_edge(self, frame: str) -> bool:
        """Return whether ``frame`` is the child of a dynamic (``/tf``) transform."""
        return normalize_frame_id(frame) in self._dynamic

    def rotation_deviation(self, target_frame: str, source_frame: str) -> float:
        """Return the largest ``max |R^T R - I|`` re-orthonormalised away on the edges between two frames.

        Transforms added as matrices (:meth:`add`: calibration files, a caller's poses) were projected onto SO(3)
        if they were within tolerance; transforms from tf messages are quaternions and count 0.

        Raises:
            CalibrationError: when the frames are unknown or not connected.
        """
        ps, pt = self._paths(normalize_frame_id(target_frame), normalize_frame_id(source_frame))
        return max((self._deviation.get(f, 0.0) for f in (*ps, *pt)), default=0.0)

    def _root_path(self, frame: str) -> list[str]:
        """Return ``[frame, parent, grandparent, ..., root]``."""
        path = [frame]
        while path[-1] in self._parent:
            path.append(self._parent[path[-1]])
        return path

    def _known_message(self) -> str:
        """List the known frames for an error message (at most 50)."""
        names = self.frames()
        more = f" ... and {len(names) - 50} more" if len(names) > 50 else ""
        return f"known frames: {names[:50]}{more}" if names else "no frames are known (no tf messages added)"

    def _paths(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """Return the frames from ``source`` and from ``target`` up to (excluding) their common ancestor."""
        for f in (target, source):
            if f not in self._frames:
                raise CalibrationError(
                    f"tf lookup {target!r} <- {source!r}: frame {f!r} is unknown; {self._known_message()}"
                )
        up_s, up_t = self._root_path(source), self._root_path(target)
        in_t = {f: i for i, f in enumerate(up_t)}
        for i, f in enumerate(up_s):
            if f in in_t:
                return up_s[:i], up_t[: in_t[f]]
        raise CalibrationError(
            f"tf lookup {target!r} <- {source!r}: the frames are not connected (their tree roots are {up_t[-1]!r} "
            f"and {up_s[-1]!r}); {self._known_message()}"
        )

    def can_transform(self, target_frame: str, source_frame: str) -> bool:
        """Return whether both frames are known and connected in the tree (times are not checked)."""
        try:
            self._paths(normalize_frame_id(target_frame), normalize_frame_id(source_frame))
        except CalibrationError:
            return False
        return True

    def is_static(self, target_frame: str, source_frame: str) -> bool:
        """Return whether every transform between the two frames is static (a fixed camera, for instance).

        Raises:
            CalibrationError: when the frames are unknown or not connected.
        """
        ps, pt = self._paths(normalize_frame_id(target_frame), normalize_frame_id(source_frame))
        return all(f not in self._dynamic for f in (*ps, *pt))

    def time_range(self, target_frame: str, source_frame: str) -> tuple[int, int] | None:
        """Return the time span ``(t_first_ns, t_last_ns)`` covered by every dynamic transform between two frames.

        Returns:
            None when the path is all static; otherwise the intersection of the dynamic edges' recorded ranges
            (``t_first > t_last`` when they do not overlap).

        Raises:
            CalibrationError: when the frames are unknown or not connected.
        """
        ps, pt = self._paths(normalize_frame_id(target_frame), normalize_frame_id(source_frame))
        lo, hi, dynamic = -(2**63), 2**63 - 1, False
        for f in (*ps, *pt):
            edge = self._dynamic.get(f)
            if edge is not None:
                edge.finalize()
                lo, hi, dynamic = max(lo, int(edge.t[0])), min(hi, int(edge.t[-1])), True
        return (lo, hi) if dynamic else None

    def _chain(self, frames: list[str], t: np.ndarray | None, what: str) -> np.ndarray:
        """Compose ``T_ancestor_frames[0]`` along ``frames`` (child first): ``(4, 4)`` or ``(N, 4, 4)``."""
        T: np.ndarray = np.eye(4)
        for f in frames:
            if f in self._static:
                E = self._static[f]
            else:
                if t is None:
                    raise CalibrationError(
                        f"{what}: transform {self._parent[f]} -> {f} is dynamic (on /tf): expected a time, found None"
                    )
                E = self._dynamic[f].sample(t, self.max_extrapolation_ns, f"{what}: tf {self._parent[f]} -> {f}")
            T = E @ T
        return T

    def _lookup(self, target_frame: str, source_frame: str, t: np.ndarray | None) -> np.ndarray:
        """Return ``T_target_source`` for times ``t`` (``(N,)`` or None for static-only paths)."""
        target, source = normalize_frame_id(target_frame), normalize_frame_id(source_frame)
        ps, pt = self._paths(target, source)
        what = f"tf lookup {target!r} <- {source!r}"
        T_anc_source = self._chain(ps, t, what)
        T_anc_target = self._chain(pt, t, what)
        return compose(invert(T_anc_target), T_anc_source)

    def lookup(self, target_frame: str, source_frame: str, t_ns: int | None = None) -> np.ndarray:
        """Return ``T_target_source`` (maps source coordinates into the target frame) at time ``t_ns``.

        Args:
            target_frame: frame to express coordinates in (e.g. the robot base).
            source_frame: frame the coordinates are in (e.g. a camera's optical frame).
            t_ns: time in nanoseconds; may be None when every transform between the frames is static.

        Returns:
            ``(4, 4) float64``.

        Raises:
            CalibrationError: for an unknown frame or disconnected frames (the message lists the known frames), or a
                time outside a dynamic transform's recorded range by more than ``max_extrapolation_ns``.
        """
        t = None if t_ns is None else np.array([int(t_ns)], dtype=np.int64)
        T = self._lookup(target_frame, source_frame, t)
        return np.ascontiguousarray(T[0] if T.ndim == 3 else T)

    def lookup_many(self, target_frame: str, source_frame: str, t_ns: Any) -> np.ndarray:
        """Return ``T_target_source`` at many times at once (vectorised; for every frame of a moving camera).

        Args:
            target_frame: frame to express coordinates in.
            source_frame: frame the coordinates are in.
            t_ns: ``(N,)`` integer times, nanoseconds (any order).

        Returns:
            ``(N, 4, 4) float64``, equal to ``[lookup(target, source, t) for t in t_ns]``.

        Raises:
            CalibrationError: as :meth:`lookup`.
        """
        t = np.asarray(t_ns)
        if t.ndim != 1 or (t.size and not np.issubdtype(t.dtype, np.integer)):
            raise CalibrationError(f"t_ns: expected a 1-D array of integer nanoseconds, found {t.dtype} {t.shape}")
        t = t.astype(np.int64)
        T = self._lookup(target_frame, source_frame, t)
        if T.ndim == 2:
            T = np.broadcast_to(T, (t.size, 4, 4))
        return np.ascontiguousarray(T)


# -------------------------------------------------------------------------------------------- calibration files

CalibrationKind = Literal["kalibr", "easy_handeye", "camera_info_yaml", "matrix", "colmap"]

#: The calibration file layouts :func:`load_calibration_file` recognises, for error messages.
ACCEPTED_LAYOUTS = (
    "kalibr camchain.yaml (cam0, cam1, ... with camera_model, intrinsics, distortion_model, distortion_coeffs, "
    "resolution, T_cn_cnm1)",
    "easy_handeye / easy_handeye2 YAML (eye_on_hand, robot_base_frame, robot_effector_frame, tracking_base_frame, "
    "at the top or under 'parameters'; transformation: {x, y, z, qx, qy, qz, qw})",
    "camera_info YAML in any spelling: camera_calibration_parsers (image_width, image_height, camera_matrix: "
    "{rows, cols, data}, distortion_model, distortion_coefficients), a sensor_msgs/CameraInfo as rostopic echo / "
    "ros2 topic echo print it (width, height, K or k, D or d), OpenCV FileStorage '%YAML:1.0' (!!opencv-matrix), "
    "rtabmap's with local_transform = T_base_cam",
    "a transform with its frames: parent, child and a 4x4 / 3x4 matrix (or translation + rotation {x, y, z, w}); "
    "a geometry_msgs/TransformStamped (header.frame_id, child_frame_id, transform) or a tf2_msgs/TFMessage "
    "(transforms: [...]); one or a list of them",
    "a 4x4 (or 3x4) matrix under a key T_<parent>_<child> (frame names may hold underscores: the split is resolved "
    "against the recording's frames), or a bare matrix (YAML/JSON list of rows, whitespace-separated text, .npy) "
    "in a file named T_<parent>_<child>.<ext>",
    "a COLMAP model folder (cameras, images, points3D as .bin or .txt)",
)


@dataclass(frozen=True)
class CalibrationEntry:
    """What a calibration file knows about one camera (or one transform between two frames).

    Attributes:
        name: the camera's key in the file (kalibr ``cam0``, an easy_handeye ``tracking_base_frame``, a COLMAP image
            name, a matrix's child frame, ...).
        frame: the camera frame this entry's pose is of (kalibr: the camera key; easy_handeye: the
            ``tracking_base_frame``; which may be a ``camera_link`` rather than an optical frame: if so, compose it
            with the tf from there to the optical frame).
        intrinsics: intrinsics, when the file has them.
        parent_frame: the frame ``T_parent_cam`` is relative to (kalibr: ``cam0``; easy_handeye: the robot base or
            effector frame; COLMAP: ``world`` or the frame the caller named), when known.
        T_parent_cam: ``(4, 4)`` pose of the camera in ``parent_frame`` (maps camera coordinates into it), when known;
            always a rotation to rounding (re-orthonormalised on reading).
        rostopic: the image topic the file associates with the camera (kalibr ``rostopic``), when known.
        rotation_deviation: ``max |R^T R - I|`` of the rotation as the file wrote it (re-orthonormalised away when
            within ``se3.ORTHONORMAL_TOL``); 0 for quaternions and for entries without a pose.
        field: where in the file the entry is (a key such as ``T_panda_link0_front``, ``cam1``, ``transforms[0]``).
        splits: for a ``T_<parent>_<child>`` key that splits more than one way (frame names with underscores), the
            possible ``(parent, child)`` pairs; ``parent_frame`` is None until :meth:`CalibrationFile.resolve`
            picks the one the recording has.
    """

    name: str
    frame: str
    intrinsics: CameraIntrinsics | None = None
    parent_frame: str | None = None
    T_parent_cam: np.ndarray | None = None
    rostopic: str | None = None
    rotation_deviation: float = 0.0
    field: str = ""
    splits: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class CalibrationFile:
    """A parsed calibration file.

    Attributes:
        path: the file or folder read.
        kind: which layout it was.
        cameras: camera name -> calibration, in file order.
        eye_on_hand: for easy_handeye files, whether the camera is on the effector (else on the base); else None.
    """

    path: Path
    kind: CalibrationKind
    cameras: dict[str, CalibrationEntry]
    eye_on_hand: bool | None = None

    @property
    def rotation_deviation(self) -> float:
        """The largest ``max |R^T R - I|`` of the file's rotations before re-orthonormalisation."""
        return max((c.rotation_deviation for c in self.cameras.values()), default=0.0)

    def frames(self) -> list[str]:
        """Return the frames the file names (cameras' frames and their parents), in file order."""
        out: list[str] = []
        for c in self.cameras.values():
            for f in (c.parent_frame, c.frame) if not c.splits else (s for pair in c.splits for s in pair):
                if f and f not in out:
                    out.append(f)
        return out

    def camera(self, key: str) -> CalibrationEntry:
        """Find a camera by name, frame, image topic (leading ``/`` ignored) or, uniquely, file-name stem.

        Args:
            key: e.g. ``"cam1"``, ``"/cam1/image_raw"``, ``"camera_color_optical_frame"``, ``"front"`` for a COLMAP
                image ``front.png``.

        Returns:
            The camera's calibration.

        Raises:
            CalibrationError: when nothing or more than one camera matches; the message lists the cameras.
        """
        if key in self.cameras:
            return self.cameras[key]
        k = key.strip("/")
        for attr in ("frame", "rostopic"):
            hits = [c for c in self.cameras.values() if (getattr(c, attr) or "").strip("/") == k]
            if len(hits) == 1:
                return hits[0]
        stems = [c for c in self.cameras.values() if Path(c.name).stem == k]
        if len(stems) == 1:
            return stems[0]
        listing = [f"{c.name} (frame {c.frame}, topic {c.rostopic})" for c in self.cameras.values()]
        what = "several cameras match" if len(stems) > 1 else "no camera matches"
        raise CalibrationError(f"{self.path}: {what} {key!r}; cameras: {listing}")

    def resolve(self, known_frames: Collection[str]) -> CalibrationFile:
        """Pick, for every ``T_<parent>_<child>`` key that splits more than one way, the split the recording has.

        A split whose two frames are both known wins; failing that, one with exactly one known frame (a new parent
        such as ``base`` above a camera frame of the recording). More than one winner, or none, is an error.

        Args:
            known_frames: the recording's frames: its tf frames, camera frames and camera names.

        Returns:
            The file with every entry's frames set (itself when nothing was ambiguous).

        Raises:
            CalibrationError: naming the file and key, listing the possible splits and the recording's frames, and
                asking for explicit ``parent`` / ``child`` keys.
        """
        if not any(c.splits for c in self.cameras.values()):
            return self
        known = set(known_frames)
        cameras: dict[str, CalibrationEntry] = {}
        for cam in self.cameras.values():
            if cam.splits:
                both = [s for s in cam.splits if s[0] in known and s[1] in known]
                one = [s for s in cam.splits if (s[0] in known) != (s[1] in known)]
                pick = both or one
                splits = ", ".join(f"parent {a!r} / child {b!r}" for a, b in cam.splits)
                fix = (
                    f"write the frames explicitly instead: parent: <frame>, child: <frame>, matrix: [...] "
                    f"(matrix = T_parent_child); the recording's frames: {_listing(known)}"
                )
                if len(pick) > 1:
                    found = ", ".join(f"parent {a!r} / child {b!r}" for a, b in pick)
                    raise CalibrationError(
                        f"{self.path}: {cam.field}: the key splits into frames of the recording in more than one "
                        f"way ({found}); {fix}"
                    )
                if not pick:
                    raise CalibrationError(
                        f"{self.path}: {cam.field}: no way of reading the key as T_<parent>_<child> ({splits}) "
                        f"names a frame of the recording; {fix}"
                    )
                parent, child = pick[0]
                cam = replace(cam, name=child, frame=child, parent_frame=parent, splits=())
            if cam.name in cameras:
                raise CalibrationError(f"{self.path}: {cam.field}: a second transform for frame {cam.name!r}")
            cameras[cam.name] = cam
        return replace(self, cameras=cameras)

    def add_to(self, tf: TfBuffer) -> int:
        """Add every known camera pose to a tf buffer as a static transform ``parent_frame -> frame``.

        Ambiguous ``T_<parent>_<child>`` keys are first resolved against the buffer's frames (:meth:`resolve`).
        A static transform already recorded for the same edge is replaced (the file wins; :func:`apply_calibration`
        says so); every error names this file and the entry.

        Returns:
            The number of transforms added (cameras without a pose, or posed relative to themselves, are skipped).

        Raises:
            CalibrationError: naming the file: an ambiguous key, a frame the tree already gives another parent, an
                edge recorded on ``/tf`` (dynamic), or a cycle.
        """
        n = 0
        for cam in self.resolve(tf.frames()).cameras.values():
            if cam.T_parent_cam is None or cam.parent_frame is None or cam.parent_frame == cam.frame:
                continue
            try:
                tf.add(cam.parent_frame, cam.frame, None, cam.T_parent_cam, static=True,
                       deviation=cam.rotation_deviation)
            except CalibrationError as err:
                raise CalibrationError(f"{self.path}: {cam.field or cam.name}: {_tf_conflict(tf, cam, err)}") from err
            n += 1
        return n


def _listing(names: Collection[str], limit: int = 40) -> str:
    """``['a', 'b', ...]`` sorted, at most ``limit`` names, for error messages."""
    items = sorted(names)
    more = f" ... and {len(items) - limit} more" if len(items) > limit else ""
    return f"{items[:limit]}{more}" if items else "none"


def _tf_conflict(tf: TfBuffer, cam: CalibrationEntry, err: CalibrationError) -> str:
    """Explain a tf error raised while adding a calibration entry: what the recording has for that frame."""
    old = tf.parent(cam.frame)
    if old is not None and old != cam.parent_frame:
        return (
            f"the file gives frame {cam.frame!r} the parent {cam.parent_frame!r}, but the recording's tf already "
            f"has {old!r} -> {cam.frame!r} (a frame has one parent): calibrate against {old!r}, or name the camera "
            f"frame the file is about ({err})"
        )
    if old is not None and tf.is_dynamic_edge(cam.frame):
        return (
            f"the recording publishes {old!r} -> {cam.frame!r} on /tf (moving); a calibration file gives fixed "
            f"transforms only ({err})"
        )
    return str(err)


@dataclass(frozen=True)
class RecordingCamera:
    """A camera of the recording, as :func:`apply_calibration` matches calibration entries to it.

    Attributes:
        name: the camera's name in the topic map (``front``).
        topic: its image topic.
        frame: its frame (the topic map's ``frame_id`` or the images' ``header.frame_id``).
    """

    name: str
    topic: str
    frame: str


def _match_camera(entry: CalibrationEntry, cameras: Sequence[RecordingCamera], tf_frames: set[str]) -> str | None:
    """The frame of the recording camera a calibration entry is about (by frame, name or image topic), or None."""
    for cam in cameras:
        if entry.frame == cam.frame:
            return cam.frame
    if entry.frame in tf_frames:
        return None  # a frame of the tree that is no camera's: it stays what it is
    for cam in cameras:
        names = {cam.name, cam.topic.strip("/")}
        if entry.frame in names or entry.name in names or (entry.rostopic or "").strip("/") == cam.topic.strip("/"):
            return cam.frame
    return None


def apply_calibration(
    calib: CalibrationFile, tf: TfBuffer, cameras: Sequence[RecordingCamera]
) -> tuple[CalibrationFile, list[str]]:
    """Join a calibration file to one recording: resolve its frames, check it is about the recording, add its poses.

    1. ``T_<parent>_<child>`` keys that split several ways are resolved against the recording's frames (tf frames,
       camera frames and camera names; :meth:`CalibrationFile.resolve`).
    2. An entry about a camera of the recording by name or image topic (``T_panda_link0_front`` for camera
       ``front``, kalibr ``rostopic``), rather than by frame, is renamed to that camera's frame, and so is any
       parent that named it (kalibr's ``cam0``).
    3. The file must reach a camera: the frame of one of its entries (the child of a transform, the camera of an
       intrinsics entry) is a camera's frame, or a tf frame connected to one. Otherwise it is an error (a file
       about another robot or another camera would be ignored without a word).
    4. Its poses join the tree as static transforms. A static transform the recording already has for the same
       edge is replaced (the file wins, as a later ``/tf_static`` message does) and said in the returned notes,
       with how much the two differ.

    Args:
        calib: the parsed file.
        tf: the recording's tf tree (changed in place).
        cameras: the recording's cameras.

    Returns:
        ``(resolved file, notes)``: the file with its frames as they joined the tree; one line per replaced edge.

    Raises:
        CalibrationError: naming the file: an ambiguous or unknown key split, no frame reaching a camera (with the
            file's frames and the recording's), or a conflict with the recording's tf (two parents, a moving edge).
    """
    tf_frames = set(tf.frames())
    known = tf_frames | {c.frame for c in cameras} | {c.name for c in cameras}
    calib = calib.resolve(known)
    rename: dict[str, str] = {}
    for entry in calib.cameras.values():
        target = _match_camera(entry, cameras, tf_frames)
        if target is not None and target != entry.frame:
            rename[entry.frame] = target
    if rename:
        calib = replace(calib, cameras={
            k: replace(c, frame=rename.get(c.frame, c.frame),
                       parent_frame=None if c.parent_frame is None else rename.get(c.parent_frame, c.parent_frame))
            for k, c in calib.cameras.items()
        })
    cam_frames = {c.frame for c in cameras}
    file_frames = calib.frames()
    children = [c.frame for c in calib.cameras.values()]  # a parent alone (the robot base) changes no camera
    reached = any(f in cam_frames for f in children) or any(
        f in tf_frames and tf.can_transform(f, c) for f in children for c in cam_frames if c in tf_frames
    )
    if not reached:
        listing = ", ".join(f"{c.name} (frame {c.frame!r}, topic {c.topic})" for c in cameras) or "none"
        raise CalibrationError(
            f"{calib.path}: none of its frames {file_frames} reaches a camera of the recording (cameras: {listing}; "
            f"tf frames: {_listing(tf_frames)}); expected a camera's frame, or a tf frame connected to one "
            "(rename the frames in the file, or set the camera's frame_id in the topic map)"
        )
    notes: list[str] = []
    for entry in calib.cameras.values():
        if entry.T_parent_cam is None or entry.parent_frame is None or entry.parent_frame == entry.frame:
            continue
        old = tf.static_transform(entry.frame) if tf.parent(entry.frame) == entry.parent_frame else None
        if old is not None:
            dt_mm = 1e3 * float(np.linalg.norm(old[:3, 3] - entry.T_parent_cam[:3, 3]))
            ddeg = math.degrees(float(rotation_angle(old[:3, :3].T @ entry.T_parent_cam[:3, :3])))
            notes.append(
                f"{calib.path}: {entry.field or entry.name} replaces the recording's /tf_static transform "
                f"{entry.parent_frame} -> {entry.frame} (the file wins; they differ by {dt_mm:.1f} mm and "
                f"{ddeg:.2f} deg)"
            )
    calib.add_to(tf)
    return calib, notes


def _unrecognised(path: Path, found: str) -> CalibrationError:
    """Build the error for a file of no known layout."""
    layouts = "; ".join(f"({i + 1}) {s}" for i, s in enumerate(ACCEPTED_LAYOUTS))
    return CalibrationError(f"{path}: unrecognised calibration file layout ({found}); accepted layouts: {layouts}")


def _rotation(path: Path, R: Any, fieldname: str) -> tuple[np.ndarray, float]:
    """Re-orthonormalise a rotation read from ``path`` (``se3.orthonormalize``): ``(R, deviation)``."""
    try:
        return orthonormalize(R, name=f"{path}: {fieldname}")
    except GeometryError as err:
        raise CalibrationError(str(err)) from err


def _transform(path: Path, value: Any, fieldname: str) -> tuple[np.ndarray, float]:
    """Validate a 4x4 (or 3x4) rigid transform read from ``path``: ``(T, rotation deviation)``.

    The rotation is re-orthonormalised when within ``se3.ORTHONORMAL_TOL`` (float32 values, 4-decimal prints);
    errors name the file and field.
    """
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"{path}: {fieldname}: expected a 4x4 numeric matrix, found {value!r}") from err
    if M.shape == (16,):
        M = M.reshape(4, 4)
    if M.shape == (12,):
        M = M.reshape(3, 4)
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if M.shape != (4, 4):
        raise CalibrationError(f"{path}: {fieldname}: expected a 4x4 (or 3x4) matrix, found shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise CalibrationError(f"{path}: {fieldname}: expected finite values, found NaN or inf")
    if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise CalibrationError(f"{path}: {fieldname}: expected last row [0, 0, 0, 1], found {M[3].tolist()}")
    R, deviation = _rotation(path, M[:3, :3], f"{fieldname} rotation")
    return make_transform(R, M[:3, 3]), deviation


def _quat_transform(path: Path, tr: Mapping[str, Any], fieldname: str) -> np.ndarray:
    """Build a transform from ``{x, y, z, qx, qy, qz, qw}``; the quaternion must be of unit norm."""
    keys = ("x", "y", "z", "qx", "qy", "qz", "qw")
    missing = [k for k in keys if k not in tr]
    if missing:
        raise CalibrationError(f"{path}: {fieldname}: expected keys {list(keys)}, missing {missing}")
    try:
        v = np.array([float(tr[k]) for k in keys])
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"{path}: {fieldname}: expected numbers, found {dict(tr)!r}") from err
    return _tq_transform(path, v[:3], v[3:], fieldname)


def _tq_transform(path: Path, t: np.ndarray, q: np.ndarray, fieldname: str) -> np.ndarray:
    """Build a transform from a translation and a quaternion ``xyzw``, which must be of unit norm (tf2's 1e-2)."""
    v = np.concatenate([t, q])
    n2 = float(q @ q)
    if not np.all(np.isfinite(v)) or abs(n2 - 1.0) > _QUAT_NORM2_TOL:
        raise CalibrationError(
            f"{path}: {fieldname}: expected a finite translation and a unit quaternion (qx, qy, qz, qw), found "
            f"{v.tolist()} (quaternion norm {math.sqrt(n2) if math.isfinite(n2) else n2:.6g})"
        )
    R, _ = _rotation(path, quat_xyzw_to_matrix(q), f"{fieldname} (qx, qy, qz, qw)")
    return make_transform(R, t)


def _as_str(value: Any) -> str | None:
    """Return ``value`` as a frame name (leading ``/`` removed), or None when absent/empty."""
    if value is None:
        return None
    s = normalize_frame_id(str(value)).strip()
    return s or None


# ---------------------------------------------------------------------------------------------------- kalibr


_KALIBR_CAM = re.compile(r"^cam(\d+)$")


def _is_kalibr(data: Any) -> bool:
    """Whether a parsed YAML document looks like a kalibr camchain."""
    return isinstance(data, Mapping) and any(
        isinstance(k, str) and _KALIBR_CAM.match(k) and isinstance(v, Mapping) and "intrinsics" in v
        for k, v in data.items()
    )


def _load_kalibr(path: Path, data: Mapping[str, Any]) -> CalibrationFile:
    """Parse a kalibr camchain: intrinsics per camera and ``T_cam0_camN`` from the ``T_cn_cnm1`` chain."""
    keys = sorted((k for k in data if isinstance(k, str) and _KALIBR_CAM.match(k)), key=lambda k: int(k[3:]))
    cameras: dict[str, CalibrationEntry] = {}
    ref = keys[0]
    T_ref_prev = np.eye(4)
    chain_deviation = 0.0  # camera n's pose composes the chain's transforms up to n
    for idx, key in enumerate(keys):
        c = data[key]
        if not isinstance(c, Mapping):
            raise CalibrationError(f"{path}: {key}: expected a mapping of camera parameters, found {c!r}")
        model = str(c.get("camera_model", "pinhole"))
        if model != "pinhole":
            raise CalibrationError(
                f"{path}: {key}.camera_model: expected 'pinhole' (supported kalibr projection), found {model!r}"
            )
        intr_vals = c.get("intrinsics")
        res = c.get("resolution")
        if not isinstance(intr_vals, Sequence) or len(intr_vals) != 4:
            raise CalibrationError(f"{path}: {key}.intrinsics: expected [fu, fv, pu, pv], found {intr_vals!r}")
        if not isinstance(res, Sequence) or len(res) != 2:
            raise CalibrationError(f"{path}: {key}.resolution: expected [width, height], found {res!r}")
        dist_name = str(c.get("distortion_model", "none"))
        try:
            dist = normalize_distortion_model(dist_name)
            fu, fv, pu, pv = (float(x) for x in intr_vals)
            intrinsics = CameraIntrinsics(
                width=res[0],
                height=res[1],
                fx=fu,
                fy=fv,
                cx=pu,
                cy=pv,
                distortion_model=dist,
                D=tuple(float(x) for x in (c.get("distortion_coeffs") or ())),
            )
        except (CalibrationError, TypeError, ValueError) as err:
            raise CalibrationError(f"{path}: {key}: {err}") from err
        if idx == 0:
            T_ref_cam = np.eye(4)
        else:
            if "T_cn_cnm1" not in c:
                raise CalibrationError(
                    f"{path}: {key}.T_cn_cnm1: expected the transform from {keys[idx - 1]} to {key} "
                    "(every camera after the first has one), found none"
                )
            T_cn_cnm1, dev = _transform(path, c["T_cn_cnm1"], f"{key}.T_cn_cnm1")
            chain_deviation = max(chain_deviation, dev)
            T_ref_cam = T_ref_prev @ invert(T_cn_cnm1)  # T_cnm1_cn = inv(T_cn_cnm1)
        T_ref_prev = T_ref_cam
        topic = c.get("rostopic")
        cameras[key] = CalibrationEntry(
            name=key,
            frame=key,
            intrinsics=intrinsics,
            parent_frame=ref,
            T_parent_cam=T_ref_cam,
            rostopic=str(topic) if topic else None,
            rotation_deviation=chain_deviation,
            field=key,
        )
    return CalibrationFile(path=path, kind="kalibr", cameras=cameras)


# ----------------------------------------------------------------------------------------------- easy_handeye


def _is_easy_handeye(data: Any) -> bool:
    """Whether a parsed YAML document looks like an easy_handeye result."""
    if not isinstance(data, Mapping) or not isinstance(data.get("transformation"), Mapping):
        return False
    params = data.get("parameters")
    holder = params if isinstance(params, Mapping) else data
    return "eye_on_hand" in holder


def _load_easy_handeye(
    path: Path, data: Mapping[str, Any], parent_frame: str | None, camera_frame: str | None
) -> CalibrationFile:
    """Parse an easy_handeye(2) result: ``T_base_camera`` (eye-on-base) or ``T_effector_camera`` (eye-on-hand)."""
    params = data.get("parameters")
    holder: Mapping[str, Any] = params if isinstance(params, Mapping) else data
    prefix = "parameters." if isinstance(params, Mapping) else ""
    eoh = holder["eye_on_hand"]
    if isinstance(eoh, str) and eoh.strip().lower() in ("true", "false"):
        eoh = eoh.strip().lower() == "true"
    if not isinstance(eoh, bool):
        raise CalibrationError(f"{path}: {prefix}eye_on_hand: expected true or false, found {eoh!r}")
    parent_keys = ("robot_effector_frame", "tool_frame") if eoh else ("robot_base_frame", "base_link_frame")
    child_keys = ("tracking_base_frame", "optical_origin_frame")
    parent = parent_frame or next((_as_str(holder.get(k)) for k in parent_keys if _as_str(holder.get(k))), None)
    child = camera_frame or next((_as_str(holder.get(k)) for k in child_keys if _as_str(holder.get(k))), None)
    if parent is None:
        raise CalibrationError(
            f"{path}: {prefix}{parent_keys[0]}: expected the frame the camera is calibrated against "
            f"({'eye-on-hand' if eoh else 'eye-on-base'}), found none"
        )
    if child is None:
        raise CalibrationError(f"{path}: {prefix}{child_keys[0]}: expected the camera's frame, found none")
    T = _quat_transform(path, data["transformation"], "transformation")
    cam = CalibrationEntry(name=child, frame=child, parent_frame=parent, T_parent_cam=T, field="transformation")
    return CalibrationFile(path=path, kind="easy_handeye", cameras={child: cam}, eye_on_hand=eoh)


# ------------------------------------------------------------------------------------- ROS camera_info YAML

# The spellings of one camera_info, by field: camera_calibration_parsers' parse_yml.cpp (image_width,
# image_height, camera_name, camera_matrix, distortion_model, distortion_coefficients, rectification_matrix,
# projection_matrix; each matrix {rows, cols, data}), which OpenCV FileStorage writes as '%YAML:1.0' with
# !!opencv-matrix {rows, cols, dt, data}; and sensor_msgs/CameraInfo printed by `rostopic echo` (ROS1: height,
# width, distortion_model, D, K, R, P, flat lists) or `ros2 topic echo` (ROS2: d, k, r, p).
_CI_WIDTH = ("image_width", "width")
_CI_HEIGHT = ("image_height", "height")
_CI_K = ("camera_matrix", "K", "k")
_CI_D = ("distortion_coefficients", "D", "d")


def _first_key(data: Mapping[str, Any], keys: Sequence[str]) -> str | None:
    """The first of ``keys`` that ``data`` has, or None."""
    return next((k for k in keys if k in data), None)


def _is_camera_info_yaml(data: Any) -> bool:
    """Whether a parsed YAML document is a camera_info in one of its spellings (an image size and a K matrix)."""
    return isinstance(data, Mapping) and all(_first_key(data, keys) for keys in (_CI_WIDTH, _CI_HEIGHT, _CI_K))


def _yaml_matrix_data(path: Path, value: Any, fieldname: str) -> list[float]:
    """Return the ``data`` list of a ``{rows, cols, data}`` matrix (or a plain list, flat or nested)."""
    if isinstance(value, Mapping):
        value = value.get("data")
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise CalibrationError(f"{path}: {fieldname}: expected {{rows, cols, data: [...]}} or a list, found {value!r}")
    try:
        return [float(x) for x in np.asarray(value, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"{path}: {fieldname}: expected numbers, found {value!r}") from err


def _load_camera_info_yaml(
    path: Path, data: Mapping[str, Any], parent_frame: str | None, camera_frame: str | None
) -> CalibrationFile:
    """Parse a camera_info YAML in any of its spellings (:data:`ACCEPTED_LAYOUTS`) into intrinsics.

    As camera_calibration_parsers reads them (``readCalibrationYml`` in ``parse_yml.cpp``): without
    ``distortion_model`` the coefficients are ``plumb_bob``; ``R`` and ``P`` (stereo rectification) are not used.
    All-zero coefficients mean no distortion. The camera is named by ``camera_frame``, else ``camera_name``, else
    the ``header.frame_id`` of an echoed message, else the file's stem.

    rtabmap's calibration files add ``local_transform`` (3x4), the camera's optical frame in the robot base frame
    (``T_base_cam``); its parent is ``parent_frame``, by default rtabmap's default base frame ``base_link``.
    """
    wkey, hkey, kkey = (_first_key(data, keys) for keys in (_CI_WIDTH, _CI_HEIGHT, _CI_K))
    assert wkey is not None and hkey is not None and kkey is not None  # _is_camera_info_yaml
    dkey = _first_key(data, _CI_D)
    K = _yaml_matrix_data(path, data[kkey], kkey)
    D = _yaml_matrix_data(path, data[dkey], dkey) if dkey else []
    model_name = str(data.get("distortion_model") or ("plumb_bob" if any(D) else ""))
    try:
        width, height = int(data[wkey]), int(data[hkey])
    except (TypeError, ValueError) as err:
        raise CalibrationError(
            f"{path}: {wkey}/{hkey}: expected integers, found {data[wkey]!r} x {data[hkey]!r}"
        ) from err
    if width <= 0 or height <= 0 or len(K) != 9 or K[0] == 0.0 or K[4] == 0.0:
        raise CalibrationError(
            f"{path}: {wkey}/{hkey}/{kkey}: expected a positive image size and a 3x3 K with non-zero focal "
            f"lengths, found {width}x{height} and K = {K} (an uncalibrated camera publishes all zeros)"
        )
    try:
        model = normalize_distortion_model(model_name)
        if not any(D):
            model, D = "none", []
        intrinsics = CameraIntrinsics.from_K(
            np.asarray(K).reshape(3, 3), width, height, distortion_model=model, D=D
        )
    except (CalibrationError, TypeError, ValueError) as err:
        raise CalibrationError(f"{path}: {err}") from err
    header = data.get("header")
    frame_id = _as_str(header.get("frame_id")) if isinstance(header, Mapping) else None
    name = camera_frame or _as_str(data.get("camera_name")) or frame_id or path.stem
    frame = camera_frame or frame_id or name
    T: np.ndarray | None = None
    parent: str | None = None
    deviation = 0.0
    if "local_transform" in data:
        lt = data["local_transform"]
        T, deviation = _transform(path, _matrix_value(lt) if _looks_like_matrix(lt) else lt, "local_transform")
        parent = parent_frame or "base_link"
    cam = CalibrationEntry(name=name, frame=frame, intrinsics=intrinsics, parent_frame=parent, T_parent_cam=T,
                            rotation_deviation=deviation, field=kkey)
    return CalibrationFile(path=path, kind="camera_info_yaml", cameras={name: cam})


# ---------------------------------------------------------------------------------------------------- matrix


_T_KEY = re.compile(r"^T_([A-Za-z0-9][A-Za-z0-9_.\-]*)$")


def _key_splits(key: str | None) -> list[tuple[str, str]]:
    """Every ``(parent, child)`` a ``T_<parent>_<child>`` key can mean (one per underscore), in order."""
    m = _T_KEY.match(key or "")
    if m is None:
        return []
    parts = m.group(1).split("_")
    pairs = [("_".join(parts[:i]), "_".join(parts[i:])) for i in range(1, len(parts))]
    return [(a, b) for a, b in pairs if a and b and not a.endswith("_") and not b.startswith("_")]


def _looks_like_matrix(value: Any) -> bool:
    """Whether ``value`` is a 4x4 / 3x4 nested list, a flat list of 16 numbers, or ``{rows, cols, data}``."""
    if isinstance(value, Mapping):
        return {"rows", "cols", "data"} <= set(value) and value.get("rows") in (3, 4) and value.get("cols") == 4
    if not isinstance(value, list) or not value:
        return False
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return arr.shape in ((4, 4), (3, 4), (16,))


def _matrix_value(value: Any) -> Any:
    """Return the matrix of a value accepted by :func:`_looks_like_matrix` as nested lists or an array."""
    if isinstance(value, Mapping):
        return np.asarray(value["data"], dtype=np.float64).reshape(int(value["rows"]), int(value["cols"]))
    return value


def _no_frames(path: Path, fieldname: str) -> CalibrationError:
    """The error for a matrix whose frames nothing names."""
    ext = path.suffix or ".yaml"
    return CalibrationError(
        f"{path}: {fieldname}: a matrix without frames: expected its frames, found none; name the file "
        f"T_<parent>_<child>{ext} (the matrix maps <child> coordinates into <parent>, e.g. T_base_front{ext}), put "
        "it under a key T_<parent>_<child>, or write parent: <frame>, child: <frame>, matrix: [...]"
    )


def _matrix_camera(
    path: Path,
    key: str | None,
    value: Any,
    parent_frame: str | None,
    camera_frame: str | None,
    *,
    frames_from: str | None = None,
) -> CalibrationEntry:
    """Turn one matrix into a camera pose, its frames from a ``T_<parent>_<child>`` key (or file stem).

    Caller frames pin the split of the key; when ``camera_frame`` is the key's first frame the matrix is inverted
    (the file holds ``T_cam_parent``). A key that still splits several ways is left for
    :meth:`CalibrationFile.resolve`.
    """
    fieldname = key if key is not None else "matrix"
    T, deviation = _transform(path, _matrix_value(value), fieldname)
    splits = _key_splits(key if key is not None else frames_from)
    if splits and (parent_frame or camera_frame):
        pinned = [s for s in splits if parent_frame in (None, s[0]) and camera_frame in (None, s[1])]
        flipped = [(b, a) for a, b in splits if camera_frame == a and parent_frame in (None, b)]
        if not pinned and flipped:
            T, pinned = invert(T), flipped
        splits = pinned or list(dict.fromkeys((parent_frame or a, camera_frame or b) for a, b in splits))
    if not splits:
        if parent_frame is None or camera_frame is None:
            raise _no_frames(path, fieldname)
        splits = [(parent_frame, camera_frame)]
    where = fieldname if key is not None else (path.name if frames_from else fieldname)
    if len(splits) > 1:
        return CalibrationEntry(name=where, frame=where, T_parent_cam=T, rotation_deviation=deviation,
                                 field=where, splits=tuple(splits))
    parent, child = splits[0]
    return CalibrationEntry(name=child, frame=child, parent_frame=parent, T_parent_cam=T,
                             rotation_deviation=deviation, field=where)


_PARENT_KEYS = ("parent", "parent_frame", "frame_id")
_CHILD_KEYS = ("child", "child_frame", "child_frame_id")
_MATRIX_KEYS = ("matrix", "T", "T_parent_child", "transform", "pose")
_QUAT_KEYS = {"quat_xyzw": "xyzw", "quaternion_xyzw": "xyzw", "rotation_xyzw": "xyzw",
              "quat_wxyz": "wxyz", "quaternion_wxyz": "wxyz", "rotation_wxyz": "wxyz"}


def _frame_of(entry: Mapping[str, Any], keys: Sequence[str]) -> str | None:
    """The first frame name among ``keys`` (``frame_id`` also inside a ``header``)."""
    header = entry.get("header")
    holder = {**entry, **({"frame_id": header.get("frame_id")} if isinstance(header, Mapping) else {})}
    return next((_as_str(holder.get(k)) for k in keys if _as_str(holder.get(k))), None)


def _is_framed_entry(value: Any) -> bool:
    """Whether a mapping names a parent and a child frame (an explicit transform, a TransformStamped)."""
    return isinstance(value, Mapping) and _frame_of(value, _PARENT_KEYS) is not None and _frame_of(
        value, _CHILD_KEYS
    ) is not None


def _xyz(path: Path, value: Any, fieldname: str, names: str) -> np.ndarray:
    """A vector from ``{x, y, z[, w]}`` (in ``names`` order) or a list of ``len(names)`` numbers."""
    try:
        if isinstance(value, Mapping):
            return np.array([float(value[c]) for c in names])
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as err:
        raise CalibrationError(
            f"{path}: {fieldname}: expected {{{', '.join(names)}}} or {len(names)} numbers, found {value!r}"
        ) from err
    if arr.size != len(names):
        raise CalibrationError(f"{path}: {fieldname}: expected {len(names)} numbers, found {arr.size}")
    return arr


def _framed_transform(path: Path, entry: Mapping[str, Any], fieldname: str) -> tuple[np.ndarray, float]:
    """The ``T_parent_child`` of an explicit entry: a matrix, ``translation`` + rotation, or ROS ``transform``."""
    for k in _MATRIX_KEYS:
        if k in entry and _looks_like_matrix(entry[k]):
            return _transform(path, _matrix_value(entry[k]), f"{fieldname}.{k}")
    inner = entry.get("transform")
    holder: Mapping[str, Any] = inner if isinstance(inner, Mapping) else entry
    prefix = f"{fieldname}.transform" if holder is not entry else fieldname
    if "translation" in holder:
        t = _xyz(path, holder["translation"], f"{prefix}.translation", "xyz")
        for k in ("rotation", "quaternion", "orientation"):
            if k in holder:
                if not isinstance(holder[k], Mapping):
                    raise CalibrationError(
                        f"{path}: {prefix}.{k}: expected {{x, y, z, w}} (a list does not say its order: name the key "
                        f"quat_xyzw or quat_wxyz), found {holder[k]!r}"
                    )
                q = _xyz(path, holder[k], f"{prefix}.{k}", "xyzw")
                return _tq_transform(path, t, q, f"{prefix}.{k}"), 0.0
        for k, order in _QUAT_KEYS.items():
            if k in holder:
                q = _xyz(path, holder[k], f"{prefix}.{k}", "xyzw")
                q = q if order == "xyzw" else np.roll(q, -1)
                return _tq_transform(path, t, q, f"{prefix}.{k}"), 0.0
        raise CalibrationError(f"{path}: {prefix}: expected a rotation with the translation "
                               "(rotation: {x, y, z, w}, or quat_xyzw / quat_wxyz: [...]), found none")
    raise CalibrationError(
        f"{path}: {fieldname}: expected the transform from {_frame_of(entry, _CHILD_KEYS)!r} into "
        f"{_frame_of(entry, _PARENT_KEYS)!r}: a 4x4 / 3x4 matrix under one of {list(_MATRIX_KEYS)}, or translation "
        f"+ rotation, found keys {sorted(str(k) for k in entry)}"
    )


def _framed_entries(data: Any) -> list[tuple[str, Mapping[str, Any]]] | None:
    """The explicit transforms of a document (one, a list, or a TFMessage's ``transforms``), or None."""
    if _is_framed_entry(data):
        return [("transform", data)]
    items = data.get("transforms") if isinstance(data, Mapping) else data
    prefix = "transforms" if isinstance(data, Mapping) else ""
    if isinstance(items, list) and items and all(_is_framed_entry(x) for x in items):
        return [(f"{prefix}[{i}]", x) for i, x in enumerate(items)]
    return None


def _load_framed(path: Path, entries: list[tuple[str, Mapping[str, Any]]]) -> CalibrationFile:
    """Parse explicit transforms: ``parent`` / ``child`` (or ROS ``header.frame_id`` / ``child_frame_id``) + pose."""
    cameras: dict[str, CalibrationEntry] = {}
    for where, entry in entries:
        parent, child = _frame_of(entry, _PARENT_KEYS), _frame_of(entry, _CHILD_KEYS)
        assert parent is not None and child is not None  # _is_framed_entry
        T, deviation = _framed_transform(path, entry, where)
        if child in cameras:
            raise CalibrationError(f"{path}: {where}: a second transform for frame {child!r}")
        cameras[child] = CalibrationEntry(name=child, frame=child, parent_frame=parent, T_parent_cam=T,
                                           rotation_deviation=deviation, field=where)
    return CalibrationFile(path=path, kind="matrix", cameras=cameras)


def _load_matrix_doc(
    path: Path, data: Any, parent_frame: str | None, camera_frame: str | None
) -> CalibrationFile | None:
    """Parse a YAML/JSON document holding one or more matrices or explicit transforms; None when it holds none."""
    framed = _framed_entries(data)
    if framed is not None:
        return _load_framed(path, framed)
    if _looks_like_matrix(data):
        cam = _matrix_camera(path, None, data, parent_frame, camera_frame, frames_from=path.stem)
        return CalibrationFile(path=path, kind="matrix", cameras={cam.name: cam})
    if not isinstance(data, Mapping):
        return None
    entries = [(str(k), v) for k, v in data.items() if _looks_like_matrix(v)]
    if not entries:
        return None
    cameras: dict[str, CalibrationEntry] = {}
    for key, value in entries:
        one = len(entries) == 1
        cam = _matrix_camera(path, key, value, parent_frame, camera_frame if one else None)
        if cam.name in cameras:
            raise CalibrationError(f"{path}: {key}: a second matrix for camera {cam.name!r}")
        cameras[cam.name] = cam
    return CalibrationFile(path=path, kind="matrix", cameras=cameras)


# ---------------------------------------------------------------------------------------------------- COLMAP


def _load_colmap(path: Path, parent_frame: str | None) -> CalibrationFile:
    """Read a COLMAP model: per image its camera's intrinsics and ``T_world_cam``."""
    from dynarend_data.colmap_io import read_model

    model = read_model(path)
    world = parent_frame or "world"
    cameras: dict[str, CalibrationEntry] = {}
    for im in model.images.values():
        cam = model.cameras.get(im.camera_id)
        cameras[im.name] = CalibrationEntry(
            name=im.name,
            frame=im.name,
            intrinsics=cam.intrinsics if cam is not None else None,
            parent_frame=world if im.T_world_cam is not None else None,
            T_parent_cam=im.T_world_cam,
        )
    return CalibrationFile(path=path, kind="colmap", cameras=cameras)


# ------------------------------------------------------------------------------------------------- dispatch


def _load_structured(
    path: Path, data: Any, parent_frame: str | None, camera_frame: str | None
) -> CalibrationFile | None:
    """Dispatch a parsed YAML/JSON document to the layout it has; None when it has none."""
    if _is_easy_handeye(data):
        return _load_easy_handeye(path, data, parent_frame, camera_frame)
    if _is_kalibr(data):
        return _load_kalibr(path, data)
    if _is_camera_info_yaml(data):
        return _load_camera_info_yaml(path, data, parent_frame, camera_frame)
    return _load_matrix_doc(path, data, parent_frame, camera_frame)


def _yaml_load(path: Path, text: str) -> Any:
    """Parse YAML safely, also OpenCV FileStorage YAML (``%YAML:1.0`` header, ``!!opencv-matrix`` mappings).

    A stream of several documents (``rostopic echo`` without ``-n 1`` prints one message per ``---``) is accepted
    when its documents are the same message (headers aside), as a camera's repeated camera_info is.
    """
    import yaml

    class _Loader(yaml.SafeLoader):
        """SafeLoader that reads ``!!opencv-matrix`` as a plain ``{rows, cols, dt, data}`` mapping."""

    def _mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
        return loader.construct_mapping(node, deep=True)

    _Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", _mapping)
    stripped = text.lstrip()
    if stripped.startswith("%YAML:1."):  # OpenCV's directive is not valid YAML ("%YAML 1.x" is)
        text = stripped.split("\n", 1)[1] if "\n" in stripped else ""
    docs = [d for d in yaml.load_all(text, Loader=_Loader) if d is not None]  # a SafeLoader: no arbitrary objects
    from dynarend_data.formats.base import check_expansion

    check_expansion(docs, str(path))  # an alias bomb is refused before anything walks it
    if len(docs) > 1:
        bare = [{k: v for k, v in d.items() if k != "header"} if isinstance(d, Mapping) else d for d in docs]
        if any(b != bare[0] for b in bare[1:]):
            raise CalibrationError(
                f"{path}: expected one calibration, found {len(docs)} YAML documents that differ (a topic echoed "
                "without -n 1 while it changed?): keep one"
            )
    return docs[0] if docs else None


def _describe(data: Any) -> str:
    """Say briefly what a parsed document holds, for the unrecognised-layout error."""
    if isinstance(data, Mapping):
        return f"top-level keys {sorted(str(k) for k in data)[:20]}"
    if isinstance(data, list):
        return f"a list of {len(data)} items"
    return f"a {type(data).__name__}"


def load_calibration_file(
    path: str | Path, *, parent_frame: str | None = None, camera_frame: str | None = None
) -> CalibrationFile:
    """Read a calibration file of any accepted layout (see :data:`ACCEPTED_LAYOUTS`), chosen by its content.

    Every rotation is re-orthonormalised when within ``se3.ORTHONORMAL_TOL`` (1e-3) of orthonormal, and its
    deviation kept (:attr:`CalibrationEntry.rotation_deviation`); beyond that it is an error.

    Args:
        path: a ``.yaml``/``.yml``/``.json``/``.txt``/``.npy`` file, or a COLMAP model folder.
        parent_frame: the frame a plain matrix maps into (e.g. ``"base"``); overrides the frame named in an
            easy_handeye file; names the COLMAP world frame (default ``"world"``). Unused for kalibr.
        camera_frame: the camera frame of a plain matrix (or of an easy_handeye file, overriding
            ``tracking_base_frame``). For a matrix under a key ``T_<a>_<b>`` (or in a file named so) the frames
            default to ``a`` (parent) and ``b`` (camera); when ``camera_frame == a`` the matrix is inverted (the file
            holds camera <- parent). A key with more underscores than one split keeps its possible splits until
            :meth:`CalibrationFile.resolve` (or :func:`apply_calibration`) meets the recording's frames.

    Returns:
        The parsed file.

    Raises:
        CalibrationError: naming the file (and field) for an unreadable file, a layout none of the accepted ones
            (the message lists them), a matrix without frames (the message says how to name them), a rotation that
            is not one, or invalid intrinsics.
    """
    import yaml

    p = Path(path)
    if p.is_dir() or (p.is_file() and p.name in {f"{s}.{e}" for s in ("cameras", "images") for e in ("bin", "txt")}):
        return _load_colmap(p, parent_frame)
    if not p.is_file():
        raise CalibrationError(f"{p}: calibration file not found")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise CalibrationError(f"{p}: reading .npy matrix: {err}") from err
        cam = _matrix_camera(p, None, arr, parent_frame, camera_frame, frames_from=p.stem)
        return CalibrationFile(path=p, kind="matrix", cameras={cam.name: cam})
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{p}: reading calibration file: {err}") from err
    if suffix not in (".yaml", ".yml", ".json"):
        try:
            arr = np.loadtxt(p, dtype=np.float64, comments="#", ndmin=2)
        except ValueError:
            arr = None
        if arr is not None and arr.shape in ((4, 4), (3, 4), (1, 16)):
            cam = _matrix_camera(p, None, arr.reshape(-1, 4) if arr.shape == (1, 16) else arr, parent_frame,
                                 camera_frame, frames_from=p.stem)
            return CalibrationFile(path=p, kind="matrix", cameras={cam.name: cam})
    try:
        data = json.loads(text) if suffix == ".json" else _yaml_load(p, text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        raise CalibrationError(f"{p}: parsing {'JSON' if suffix == '.json' else 'YAML'}: {err}") from err
    result = _load_structured(p, data, parent_frame, camera_frame)
    if result is None:
        raise _unrecognised(p, _describe(data))
    return result
