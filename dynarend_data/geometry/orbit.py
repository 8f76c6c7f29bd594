"""Perturbed-pose trajectories: F camera poses orbiting from a base camera to a randomly offset view.

The target pose lies on the sphere through the base camera around an orbit centre (the workspace centre or the
fused cloud's robust centroid), at a random offset of up to ``max_angle_deg`` in azimuth (about the world's up axis
through the centre; ``up``, base frame +z by default) and in elevation (towards or away from the pole). The target's
elevation is clamped to ``+-ELEVATION_LIMIT_DEG``, or to the base's own elevation where that is steeper, so a
trajectory never moves towards the pole past the limit and the recorded offsets stay within ``max_angle_deg``. The
F poses go from the base pose (pose 0 is the base camera's pose, bit for bit) to the target along the great circle
(the slerp of the offset rotation): evenly spaced, all at the base camera's distance from the centre.

Orientation. Each pose looks at the centre the way the base camera does, with its horizon kept level:

* ``L(p)`` is the level look-at frame at position ``p`` (z towards the centre, x horizontal, image up on the side
  of ``up``; :func:`~dynarend_data.geometry.se3.look_at` with the world's up).
* The base camera's viewing direction expressed in ``L(base)`` is kept: pose k's viewing direction is
  ``z_k = L(p_k) @ (L(base)^T @ z_base)``, so the angle between the view axis and the direction to the centre is
  the base camera's at every pose (0 when the base looks at the centre: then every pose looks exactly at it).
* The camera frame of pose k is the level frame around ``z_k`` rotated about ``z_k`` by the base camera's roll
  (its angle from level), so a level base camera (x axis horizontal) gives level poses throughout, even when it
  does not look exactly at the centre.

Looking along the up axis. A level frame is undefined for a view axis parallel to ``up`` (an overhead camera
looking straight down, or one looking straight up). There the frame is the limit of the level frames along the
trajectory's meridian: x is the horizontal direction ``(-sin az, cos az, 0)`` (in the up frame) of the target's
azimuth ``az``, which is what ``L`` tends to as a pose approaches the pole along the trajectory's great circle, so
the poses leaving the pole turn continuously. A base camera exactly above (or below) the centre has no azimuth of its
own; it is taken as 0 (the up frame's x axis: base x for ``up`` = +z). The result is finite and looks at the centre
as the base camera does (a base camera looking at the centre gives poses that look exactly at it).

Other up axes. ``up`` is any direction in the base frame (e.g. ``(0, -1, 0)`` for an OpenCV-style world whose y points
down): azimuth is measured about it and elevation from the plane orthogonal to it, in the up frame whose z is ``up``
and whose x is the base x axis made orthogonal to it (base y when ``up`` is along x).

Randomness: :func:`choose_base_camera` (when asked for ``"random"``) draws one integer from the generator, then
:func:`perturbed_trajectory` draws the azimuth offset and then the elevation offset (``rng.uniform`` each), so a
seeded ``numpy.random.Generator`` gives the same trajectory every time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import numpy as np

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.se3 import as_transform, axis_angle_to_matrix, look_at

__all__ = [
    "ELEVATION_LIMIT_DEG",
    "OrbitTrajectory",
    "choose_base_camera",
    "orbit_center",
    "perturbed_trajectory",
    "robust_centroid",
    "up_frame",
]

#: The target view's elevation above (or below) the centre's horizontal plane is clamped to this, in degrees.
ELEVATION_LIMIT_DEG = 80.0
_WORLD_UP = np.array([0.0, 0.0, 1.0])
_VERTICAL_SIN = 1e-9  # |sin(angle)| between a view axis and up below which it counts as parallel (as look_at)
_MIN_RADIUS_M = 1e-6


class OrbitTrajectory(NamedTuple):
    """A perturbed-pose trajectory (unpacks as ``poses, az_deg, el_deg, radius``).

    Attributes:
        poses: ``(F, 4, 4) float64`` camera poses ``T_base_cam``; ``poses[0]`` is the base camera's pose.
        offset_azimuth_deg: azimuth of the target minus the base's, about world z through the centre, degrees.
        offset_elevation_deg: elevation of the target minus the base's (after clamping), degrees.
        radius_m: distance of every pose from the orbit centre, metres.
    """

    poses: np.ndarray
    offset_azimuth_deg: float
    offset_elevation_deg: float
    radius_m: float


def robust_centroid(points: Any) -> np.ndarray:
    """Return the per-axis median of a point cloud (robust to stray points and uneven density).

    Args:
        points: ``(N, 3)`` points; non-finite rows are ignored.

    Returns:
        ``(3,) float64``.

    Raises:
        GeometryError: on a wrong shape or when no finite point is left.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"points: expected shape (N, 3), found {p.shape}")
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] == 0:
        raise GeometryError("orbit centre: the point cloud is empty (no finite point), so it has no centroid")
    return np.asarray(np.median(p, axis=0))


def orbit_center(
    mode: Literal["workspace", "cloud"],
    *,
    points: Any = None,
    bounds: Any = None,
) -> np.ndarray:
    """Return the orbit centre for ``AugmentConfig.center`` (:class:`dynarend_data.augment.stage.AugmentConfig`).

    Args:
        mode: ``"workspace"`` (centre of ``bounds``) or ``"cloud"`` (:func:`robust_centroid` of ``points``).
        points: ``(N, 3)`` fused points (for ``"cloud"``).
        bounds: ``(2, 3)`` workspace ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` or ``(3, 2)``
            ``[[xmin, xmax], [ymin, ymax], [zmin, zmax]]`` (for ``"workspace"``).

    Returns:
        ``(3,) float64`` centre in the base frame.

    Raises:
        GeometryError: on an unknown mode, a missing or malformed input.
    """
    if mode == "cloud":
        if points is None:
            raise GeometryError("orbit centre 'cloud': expected the fused points, found none")
        return robust_centroid(points)
    if mode == "workspace":
        if bounds is None:
            raise GeometryError("orbit centre 'workspace': expected the workspace bounds, found none")
        b = np.asarray(bounds, dtype=np.float64)
        if b.shape == (3, 2):
            b = b.T
        if b.shape != (2, 3) or not np.all(np.isfinite(b)) or np.any(b[0] > b[1]):
            raise GeometryError(
                f"workspace bounds: expected finite [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min <= max, "
                f"found {b.tolist()}"
            )
        return np.asarray(0.5 * (b[0] + b[1]))
    raise GeometryError(f"orbit centre: expected 'workspace' or 'cloud', found {mode!r}")


def choose_base_camera(names: Sequence[str], rng: np.random.Generator, requested: str = "random") -> str:
    """Pick the trajectory's base camera among the input cameras.

    Args:
        names: the input camera names, in a fixed order (the dataset's order), so a seed picks the same one.
        rng: the trajectory's generator; ``"random"`` draws one integer from it, a name draws nothing.
        requested: a camera name, or ``"random"`` for a uniform choice.

    Returns:
        The camera name.

    Raises:
        GeometryError: when ``names`` is empty or ``requested`` is not one of them.
    """
    names = list(names)
    if not names:
        raise GeometryError("base camera: expected at least one input camera, found none")
    if requested == "random":
        return names[int(rng.integers(len(names)))]
    if requested not in names:
        raise GeometryError(f"base camera: expected 'random' or one of {', '.join(names)}, found {requested!r}")
    return requested


def up_frame(up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Return the ``(3, 3)`` rotation whose columns are the up frame's axes in the base frame (z = ``up``).

    x is the base x axis made orthogonal to ``up`` (base y when ``up`` is within 1e-3 of x), y = z x x; for ``up`` =
    +z this is the identity exactly.

    Raises:
        GeometryError: when ``up`` is not a finite non-zero 3-vector.
    """
    u = np.asarray(up, dtype=np.float64)
    n = float(np.linalg.norm(u)) if u.shape == (3,) else float("nan")
    if not (math.isfinite(n) and n > 1e-12):
        raise GeometryError(f"up: expected a finite non-zero direction (3,), found {np.asarray(up).tolist()}")
    e3 = u / n
    a = np.array([1.0, 0.0, 0.0]) if abs(e3[0]) < 1.0 - 1e-3 else np.array([0.0, 1.0, 0.0])
    e1 = a - float(np.dot(a, e3)) * e3
    e1 = e1 / np.linalg.norm(e1)
    return np.stack([e1, np.cross(e3, e1), e3], axis=-1)


def _level_frames(z: np.ndarray, B: np.ndarray, az_ref: float, what: str) -> np.ndarray:
    """Return ``(..., 3, 3)`` rotations whose z column is ``z`` with x orthogonal to up (image up towards up).

    ``B`` is the up frame (:func:`up_frame`); a ``z`` parallel to up gets x = ``B @ (-sin az_ref, cos az_ref, 0)``.
    """
    z = np.asarray(z, dtype=np.float64)
    up = B[:, 2]
    flat = z.reshape(-1, 3)
    zn = flat / np.linalg.norm(flat, axis=-1, keepdims=True)
    vertical = np.linalg.norm(np.cross(zn, up), axis=-1) <= _VERTICAL_SIN
    out = np.empty((flat.shape[0], 3, 3))
    if (~vertical).any():
        try:
            out[~vertical] = look_at(np.zeros_like(flat[~vertical]), flat[~vertical], up)[..., :3, :3]
        except GeometryError as err:  # pragma: no cover - the vertical rows are handled below
            raise GeometryError(f"orbit: {what}: {err}") from err
    if vertical.any():
        x = B @ np.array([-math.sin(az_ref), math.cos(az_ref), 0.0])
        zv = zn[vertical]
        x = np.broadcast_to(x, zv.shape)
        out[vertical] = np.stack([x, np.cross(zv, x), zv], axis=-1)
    return out.reshape(*z.shape[:-1], 3, 3)


def perturbed_trajectory(
    T_base_cam_base: Any,
    center: Any,
    *,
    rng: np.random.Generator,
    max_angle_deg: float = 30.0,
    frames: int = 25,
    up: Any = (0.0, 0.0, 1.0),
) -> OrbitTrajectory:
    """Draw a trajectory of F poses from the base camera to a random view on the sphere around ``center``.

    See the module docstring for the geometry. The azimuth offset and then the elevation offset are drawn
    uniformly from ``[-max_angle_deg, max_angle_deg]``; the target elevation is clamped to
    ``+-ELEVATION_LIMIT_DEG`` (or the base's elevation, if steeper); the recorded elevation offset is the clamped one.

    Args:
        T_base_cam_base: ``(4, 4)`` pose of the base camera.
        center: ``(3,)`` orbit centre in the base frame.
        rng: seeded generator (two draws).
        max_angle_deg: largest offset in azimuth and in elevation, degrees, in (0, 90).
        frames: number of poses F >= 2 (the first is the base pose, the last the target).
        up: ``(3,)`` the world's up direction in the base frame (default +z); azimuth turns about it.

    Returns:
        The poses ``(F, 4, 4)``, the azimuth and elevation offsets in degrees and the radius in metres.

    Raises:
        GeometryError: on a bad pose, centre, angle, frame count or up vector, when the camera is at the centre or
            the centre is not in front of the camera (at or beyond 90 degrees from its view axis).
    """
    if isinstance(max_angle_deg, bool) or not (math.isfinite(max_angle_deg) and 0.0 < max_angle_deg < 90.0):
        raise GeometryError(f"max_angle_deg: expected an angle in (0, 90) degrees, found {max_angle_deg!r}")
    if isinstance(frames, bool) or not isinstance(frames, int | np.integer) or frames < 2:
        raise GeometryError(f"frames: expected an integer >= 2, found {frames!r}")
    try:
        T0 = as_transform(T_base_cam_base, name="T_base_cam")
    except GeometryError as err:
        raise GeometryError(f"base camera pose: {err}") from err
    if T0.shape != (4, 4):
        raise GeometryError(f"base camera pose: expected one (4, 4) transform, found shape {T0.shape}")
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise GeometryError(f"orbit centre: expected a finite (3,) point, found {np.asarray(center).tolist()}")

    eye, R0 = T0[:3, 3], T0[:3, :3]
    offset = eye - c
    radius = float(np.linalg.norm(offset))
    if radius < _MIN_RADIUS_M:
        raise GeometryError(
            f"orbit: the base camera is at the orbit centre {c.tolist()} (distance {radius:.3g} m), so there is no "
            "sphere to orbit on"
        )
    to_center = -offset / radius
    cos_angle = float(np.dot(R0[:, 2], to_center))
    if cos_angle <= 1e-9:
        angle = math.degrees(math.acos(max(-1.0, min(1.0, cos_angle))))
        raise GeometryError(
            f"orbit: the orbit centre {np.round(c, 4).tolist()} is not in front of the base camera at "
            f"{np.round(eye, 4).tolist()} (it is {angle:.1f} degrees from the view axis; expected < 90)"
        )

    # Target direction from the centre, offset in azimuth and (clamped) elevation, in the up frame B.
    B = up_frame(up)
    default_up = bool(np.array_equal(B, np.eye(3)))
    n = offset / radius
    nl = n if default_up else B.T @ n
    az0 = math.atan2(nl[1], nl[0])  # 0 exactly above or below the centre (atan2(0, 0))
    el0 = math.asin(max(-1.0, min(1.0, float(nl[2]))))
    d_az = math.radians(float(rng.uniform(-max_angle_deg, max_angle_deg)))
    d_el = math.radians(float(rng.uniform(-max_angle_deg, max_angle_deg)))
    lim = math.radians(ELEVATION_LIMIT_DEG)
    el1 = min(max(lim, el0), max(min(-lim, el0), el0 + d_el))  # never further poleward than the limit or the base
    az1 = az0 + d_az
    n1 = np.array([math.cos(el1) * math.cos(az1), math.cos(el1) * math.sin(az1), math.sin(el1)])
    if not default_up:
        n1 = B @ n1

    # Slerp of the offset rotation: the great circle from n to n1, evenly spaced.
    ts = np.linspace(0.0, 1.0, int(frames))
    axis = np.cross(n, n1)
    sweep = math.atan2(float(np.linalg.norm(axis)), float(np.dot(n, n1)))
    rots = np.broadcast_to(np.eye(3), (len(ts), 3, 3)) if sweep < 1e-12 else axis_angle_to_matrix(axis, ts * sweep)
    dirs = rots @ n  # (F, 3) unit directions from the centre
    positions = c + radius * dirs

    # Orientation: the base's view direction relative to its level look-at frame, and its roll, are kept.
    L0 = _level_frames(to_center, B, az1, "the direction from the base camera to the centre")
    view_in_L = L0.T @ R0[:, 2]
    L = _level_frames(-dirs, B, az1, "the direction from a trajectory pose to the centre")
    z_k = L @ view_in_L  # (F, 3)
    M_base = _level_frames(R0[:, 2], B, az1, "the base camera's view axis")
    roll = M_base.T @ R0  # rotation about the camera z axis: the base camera's roll from level
    M = _level_frames(z_k, B, az1, "a trajectory pose's view axis") @ roll
    poses = np.zeros((len(ts), 4, 4))
    poses[:, :3, :3] = M
    poses[:, :3, 3] = positions
    poses[:, 3, 3] = 1.0
    poses[0] = np.asarray(T_base_cam_base, dtype=np.float64)  # the base pose bit for bit (above: to rounding)
    return OrbitTrajectory(
        poses=poses,
        offset_azimuth_deg=math.degrees(d_az),
        offset_elevation_deg=math.degrees(el1 - el0),
        radius_m=radius,
    )
