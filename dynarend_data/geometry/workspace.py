"""The workspace setting shared by augment, records and the model: explicit bounds, ``peract`` or ``auto``.

One setting, resolved once per dataset:

* **bounds** ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` (base frame, metres; also ``"x0,y0,z0,x1,y1,z1"`` or a
  :class:`~dynarend_data.geometry.pointcloud.Workspace`): used as given.
* ``peract``: the PerAct/RVT RLBench box x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6] (:data:`PERACT_WORKSPACE`).
* ``auto`` (the default): fitted to the first keyframe of the first episode (episodes sorted by id), every camera
  with depth, by :func:`fit_workspace`:

  1. per camera, back-project the depth with flying pixels dropped (the fusion's window test) and keep the
     *foreground*: depth at most :data:`AUTO_FOREGROUND_RATIO` (1.5) x that camera's median valid depth. Cameras of a
     robot look at the table; the floor, walls and room behind it are farther (on the synthetic scene the floor
     behind the table puts the 1st percentile of x at -2.9 m without this cut, -0.35 m with it);
  2. per axis, the :data:`AUTO_PERCENTILES` (1st and 99th) percentiles of the pooled points, so stray points (up
     to 1 % on either side) do not stretch the box;
  3. the box is grown to contain the episode's end-effector positions (the robot works there: the next-keyframe
     actions must lie in the model's grid), when the episode has them;
  4. padded by :data:`AUTO_MARGIN_M` (5 cm) on every side.

  When at least :data:`AUTO_PERACT_FRACTION` (75 %) of the foreground points already lie in the PerAct box, ``auto``
  resolves to ``peract`` itself: RLBench episodes, the synthetic scenes and any recording made in the RLBench world
  frame keep the standard box (and records byte-identical to those made before ``auto`` existed: 92 % of the
  synthetic scene's foreground points lie in it). A recording elsewhere (another base frame, a robot whose table is
  at z = 0, a world whose +y is up) gets the fitted box: on the synthetic scene moved by +1 m in x, 8 % of its
  points are in the PerAct box, and the fitted box gives a median mask coverage of 0.93 where the PerAct box gives
  0.0.

The resolved box is recorded as a :class:`~dynarend_data.formats.common.ResolvedWorkspace` (bounds, the setting,
how it was resolved and from which frame) in ``dataset.json`` by augment; records uses it unless given another
setting, and the records index carries it to the trainer (the model's voxel grid).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from dynarend_data.errors import ConfigError, GeometryError
from dynarend_data.geometry.pointcloud import Workspace

__all__ = [
    "AUTO_FOREGROUND_RATIO",
    "AUTO_MARGIN_M",
    "AUTO_PERACT_FRACTION",
    "AUTO_PERCENTILES",
    "PERACT_WORKSPACE",
    "WorkspaceFit",
    "WorkspaceSetting",
    "describe_setting",
    "fit_workspace",
    "foreground_points",
    "parse_workspace",
    "resolve_workspace",
    "union_workspace",
]

#: The PerAct/RVT RLBench scene bounds (also the default of :class:`Workspace`).
PERACT_WORKSPACE = Workspace()
#: A camera's points farther than this times its median valid depth are background (floor, walls) for ``auto``.
AUTO_FOREGROUND_RATIO = 1.5
#: Per-axis lower and upper percentiles of the foreground points that bound the ``auto`` box.
AUTO_PERCENTILES = (1.0, 99.0)
#: Padding of the ``auto`` box on every side, metres.
AUTO_MARGIN_M = 0.05
#: ``auto`` keeps the PerAct box when at least this fraction of the foreground points lies in it.
AUTO_PERACT_FRACTION = 0.75

#: What a user sets: ``"auto"``, ``"peract"`` or explicit bounds.
WorkspaceSetting = Literal["auto", "peract"] | Workspace

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_workspace(value: Any) -> Literal["auto", "peract"] | Workspace:
    """Parse a workspace setting.

    Args:
        value: ``"auto"``, ``"peract"``, ``"x0,y0,z0,x1,y1,z1"``, six numbers, ``[[x0, y0, z0], [x1, y1, z1]]``,
            a mapping with ``lower``/``upper`` or ``x_min`` ... ``z_max``, or a :class:`Workspace`.

    Returns:
        ``"auto"``, ``"peract"`` or the bounds as a :class:`Workspace`.

    Raises:
        ValueError: anything else, or bounds whose minimum is not below their maximum on every axis.
    """
    if isinstance(value, Workspace):
        return value
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("auto", "peract"):
            return text  # type: ignore[return-value]
        parts = [p for p in re.split(r"[,\s]+", text.strip("[]() ")) if p]
        if len(parts) != 6 or not all(re.fullmatch(_NUMBER, p) for p in parts):
            raise ValueError(f"workspace: expected 'auto', 'peract' or six numbers x0,y0,z0,x1,y1,z1 (metres, base "
                             f"frame), found {value!r}")
        flat = [float(p) for p in parts]
    elif isinstance(value, dict):
        if set(value) == {"lower", "upper"}:
            flat = [*_three(value["lower"], value), *_three(value["upper"], value)]
        else:
            try:
                return Workspace(**value)
            except (TypeError, ValueError) as err:  # unknown keys, or values pydantic refuses
                raise ValueError(f"workspace: expected lower/upper or x_min ... z_max, found {value!r}: {err}") \
                    from err
    elif isinstance(value, Sequence) and len(value) == 2:
        flat = [*_three(value[0], value), *_three(value[1], value)]
    elif isinstance(value, Sequence) and len(value) == 6:
        flat = [float(v) for v in value]
    else:
        raise ValueError(f"workspace: expected 'auto', 'peract' or bounds [[x0, y0, z0], [x1, y1, z1]], found "
                         f"{value!r}")
    if not all(math.isfinite(v) for v in flat):
        raise ValueError(f"workspace: expected finite bounds, found {flat}")
    lo, hi = flat[:3], flat[3:]
    bad = [a for a, l_, h in zip("xyz", lo, hi) if not l_ < h]
    if bad:
        raise ValueError(f"workspace: expected min < max on every axis, found {lo} / {hi} (axis {', '.join(bad)})")
    return Workspace.from_bounds(lo, hi)


def _three(v: Any, whole: Any) -> list[float]:
    if isinstance(v, str) or not isinstance(v, Sequence) or len(v) != 3:
        raise ValueError(f"workspace: expected bounds [[x0, y0, z0], [x1, y1, z1]], found {whole!r}")
    return [float(x) for x in v]


def describe_setting(setting: Literal["auto", "peract"] | Workspace) -> str:
    """The setting as the CLI spells it: ``auto``, ``peract`` or ``x0,y0,z0,x1,y1,z1``."""
    if isinstance(setting, Workspace):
        return ",".join(f"{v:g}" for v in (*setting.lower, *setting.upper))
    return setting


class WorkspaceFit:
    """The outcome of :func:`resolve_workspace`: the box and how it was found.

    Attributes:
        workspace: the resolved bounds.
        setting: the setting it came from (``auto``, ``peract``, ``bounds``).
        resolved: ``bounds`` (given), ``peract`` or ``fitted``.
        episode: the episode ``auto`` looked at (None otherwise).
        frame: its frame (the first keyframe).
        points: foreground points ``auto`` fitted to.
        inside_peract: fraction of those points inside the PerAct box.
    """

    def __init__(self, workspace: Workspace, setting: str, resolved: str, episode: str | None = None,
                 frame: int | None = None, points: int = 0, inside_peract: float | None = None) -> None:
        self.workspace = workspace
        self.setting = setting
        self.resolved = resolved
        self.episode = episode
        self.frame = frame
        self.points = points
        self.inside_peract = inside_peract

    def describe(self) -> str:
        """One line for people: the box, and why."""
        text = f"workspace {self.workspace.describe()}"
        if self.setting == "auto":
            where = f"episode {self.episode} frame {self.frame}"
            if self.resolved == "peract":
                text += (f" (auto: the PerAct box, which holds {self.inside_peract:.0%} of the {self.points} "
                         f"foreground points of {where})")
            else:
                text += (f" (auto: fitted to the {self.points} foreground points of {where}; "
                         f"{self.inside_peract:.0%} of them lie in the PerAct box)")
        elif self.setting == "peract":
            text += " (peract)"
        else:
            text += " (given bounds)"
        return text

    def record(self) -> Any:
        """The :class:`~dynarend_data.formats.common.ResolvedWorkspace` written into manifests."""
        from dynarend_data.formats.common import ResolvedWorkspace

        return ResolvedWorkspace(
            lower=tuple(float(v) for v in self.workspace.lower),
            upper=tuple(float(v) for v in self.workspace.upper),
            setting=self.setting, resolved=self.resolved, episode=self.episode, frame=self.frame,
            points=self.points, inside_peract=self.inside_peract,
        )


def foreground_points(reader: Any, frame: int, *, ratio: float = AUTO_FOREGROUND_RATIO) -> np.ndarray:
    """Back-project frame ``frame`` of every camera with depth, keeping each camera's foreground.

    Args:
        reader: the episode (an ``EpisodeReader``).
        frame: frame index.
        ratio: depth beyond ``ratio`` x the camera's median valid depth is dropped.

    Returns:
        ``(N, 3) float64`` points in the base frame (flying pixels dropped, 5 mm voxels).

    Raises:
        GeometryError: when no camera has a valid depth pixel at that frame.
    """
    from dynarend_data.geometry.pointcloud import fuse_episode_frame

    cams = reader.manifest.cameras
    pooled = []
    for cam in reader.cameras:
        if cams[cam].depth_key is None:
            continue
        depth = np.asarray(reader.depth_m(cam, frame))
        valid = depth[np.isfinite(depth) & (depth > 0)]
        if valid.size == 0:
            continue
        cut = float(ratio * np.median(valid))
        try:
            cloud = fuse_episode_frame(reader, frame, cameras=[cam], workspace=None, voxel_size=0.005,
                                       drop_flying=True, max_depth=cut)
        except GeometryError:
            continue  # every pixel of this camera was a flying pixel or beyond the cut
        pooled.append(np.asarray(cloud.points, dtype=np.float64))
    if not pooled:
        raise GeometryError(f"workspace auto: episode {reader.id} frame {frame}: no camera has a valid depth pixel, "
                           "so there is nothing to fit the workspace to (give bounds: --workspace x0,y0,z0,x1,y1,z1)")
    return np.concatenate(pooled)


def fit_workspace(points: Any, *, extra: Any = None, percentiles: tuple[float, float] = AUTO_PERCENTILES,
                  margin: float = AUTO_MARGIN_M) -> Workspace:
    """Fit an axis-aligned box: per-axis percentiles of ``points``, grown to hold ``extra``, padded by ``margin``.

    Args:
        points: ``(N, 3)`` points (non-finite rows ignored).
        extra: ``(M, 3)`` points the box must contain entirely (e.g. end-effector positions), or None.
        percentiles: lower and upper percentiles per axis.
        margin: padding on every side, metres.

    Returns:
        The box.

    Raises:
        GeometryError: when no finite point is given.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] == 0:
        raise GeometryError("workspace auto: no finite point to fit the workspace to")
    lo = np.percentile(p, percentiles[0], axis=0)
    hi = np.percentile(p, percentiles[1], axis=0)
    if extra is not None:
        e = np.asarray(extra, dtype=np.float64).reshape(-1, 3)
        e = e[np.isfinite(e).all(axis=1)]
        if e.shape[0]:
            lo, hi = np.minimum(lo, e.min(axis=0)), np.maximum(hi, e.max(axis=0))
    lo, hi = lo - margin, hi + margin
    hi = np.maximum(hi, lo + 1e-3)  # a flat cloud still gives a box
    return Workspace.from_bounds([round(float(v), 4) for v in lo], [round(float(v), 4) for v in hi])


def _first_frame(ep_dir: Any) -> int:
    from dynarend_data.errors import DynarendError
    from dynarend_data.formats import KeyframesManifest

    path = ep_dir / KeyframesManifest.FILENAME
    if path.is_file():
        try:
            kfs = KeyframesManifest.load(path).keyframes
        except DynarendError:
            kfs = []
        if kfs:
            return int(kfs[0])
    return 0


def resolve_workspace(setting: Any, dataset: Any) -> WorkspaceFit:
    """Resolve a workspace setting for a dataset (``auto`` reads its first episode's first keyframe).

    Args:
        setting: anything :func:`parse_workspace` accepts.
        dataset: the dataset folder.

    Returns:
        The resolved box and how it was found.

    Raises:
        ConfigError: an invalid setting.
        GeometryError: ``auto`` on a dataset without episodes or depth.
    """
    from pathlib import Path

    try:
        parsed = parse_workspace(setting)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    if isinstance(parsed, Workspace):
        return WorkspaceFit(parsed, "bounds", "bounds")
    if parsed == "peract":
        return WorkspaceFit(PERACT_WORKSPACE, "peract", "peract")
    from dynarend_data.dataset.episodes import EpisodeReader, list_episodes

    episodes = sorted(list_episodes(Path(dataset)), key=lambda p: p.name)
    if not episodes:
        raise GeometryError(f"workspace auto: {dataset} has no episodes to fit the workspace to")
    reader = EpisodeReader(episodes[0])
    frame = _first_frame(episodes[0])
    pts = foreground_points(reader, frame)
    inside = float(PERACT_WORKSPACE.contains(pts).mean())
    if inside >= AUTO_PERACT_FRACTION:
        return WorkspaceFit(PERACT_WORKSPACE, "auto", "peract", reader.id, frame, len(pts), inside)
    ee = None
    try:
        pose = reader.state().get("ee_pose")
        if pose is not None and np.ndim(pose) == 2 and np.shape(pose)[1] == 7:
            ee = np.asarray(pose)[:, :3]
    except (KeyError, OSError, ValueError):  # pragma: no cover - a store without state arrays
        ee = None
    return WorkspaceFit(fit_workspace(pts, extra=ee), "auto", "fitted", reader.id, frame, len(pts), inside)


def union_workspace(records: Sequence[Any]) -> Any:
    """One box for several recordings' workspaces (merged datasets and records: the model grid needs one).

    Recordings resolve ``auto`` each on their own (``dynarend run``: one task per recording), so their fitted boxes
    differ. Every recording's points lie inside its own box, so all of them lie inside the union, which this returns
    as a :class:`~dynarend_data.formats.common.ResolvedWorkspace` (setting ``auto``, resolved ``fitted``). Equal
    boxes give the first record unchanged; no records, None.

    Args:
        records: ``ResolvedWorkspace`` records (None entries are left out).

    Raises:
        ConfigError: when the boxes differ and one of them was set explicitly (bounds or ``peract``): the user asked
            for one box per recording, and a union would be a box nobody asked for.
    """
    from dynarend_data.formats.common import ResolvedWorkspace

    boxes = [r for r in records if r is not None]
    if not boxes:
        return None
    if all((b.lower, b.upper) == (boxes[0].lower, boxes[0].upper) for b in boxes):
        return boxes[0]
    explicit = [b for b in boxes if b.setting != "auto"]
    if explicit:
        raise ConfigError(f"workspace: the recordings were cropped to different boxes, one of them set explicitly "
                          f"({explicit[0].setting}: {list(explicit[0].lower)} / {list(explicit[0].upper)}): one model "
                          "grid needs one box; set the same workspace for every recording")
    lo = [float(min(b.lower[a] for b in boxes)) for a in range(3)]
    hi = [float(max(b.upper[a] for b in boxes)) for a in range(3)]
    return ResolvedWorkspace(lower=(lo[0], lo[1], lo[2]), upper=(hi[0], hi[1], hi[2]), setting="auto",
                             resolved="fitted", points=sum(b.points for b in boxes))
