"""Write a synthetic episode as an RLBench episode folder, as PerAct and RVT users have them.

Layout: ``<root>/<task>/variation<V>/episodes/episode<E>/`` with, for every camera ``<cam>`` (one of
:data:`RLBENCH_CAMERAS`), ``<cam>_rgb/<i>.png``, ``<cam>_depth/<i>.png`` and ``<cam>_mask/<i>.png``, plus
``low_dim_obs.pkl``, ``variation_descriptions.pkl`` and ``variation_number.pkl``. RLBench is synchronous: frame
``i`` of every camera and observation ``i`` are sampled at the same true time ``t0 + i / rate_hz``.

Encodings (RLBench's own):

- rgb: 8-bit RGB PNG.
- depth: the depth normalised between the camera's near and far planes, ``(d - near) / (far - near)`` (pixels
  without depth -> 1.0, i.e. far), packed into the PNG's RGB channels by ``float_array_to_rgb_image`` with scale
  ``2**24 - 1``: ``v = floor(x * scale + 0.5)`` clipped to ``[0, 2**24 - 1]``, R = v // 65536,
  G = (v // 256) % 256, B = v % 256. ``image_to_float_array`` reverses it: ``(65536 R + 256 G + B) / scale``.
- mask: the object id at each pixel as ``R + 256 G + 65536 B`` (``rgb_handles_to_mask``), 0 = nothing.

Camera convention: RLBench (PyRep / CoppeliaSim) projects with ``u z = K_rl R^T (X - C)`` where ``[R | C]`` is the
4x4 camera-to-world ``<cam>_camera_extrinsics`` and ``K_rl = [[-fx, 0, cx], [0, -fy, cy], [0, 0, 1]]`` is
``<cam>_camera_intrinsics`` (negative focal lengths, as ``get_intrinsic_matrix`` returns). So the CoppeliaSim camera
frame is the OpenCV one with x and y flipped: ``extrinsics = T_base_cam @ diag(-1, -1, 1, 1)`` and ``K_rl`` is
``K`` with ``fx, fy`` negated. The synthetic base frame is the RLBench world frame. RLBench cameras are ideal
pinholes, so cameras with lens distortion are refused.

``low_dim_obs.pkl`` is a genuine pickle of an ``rlbench.demo.Demo`` of ``rlbench.backend.observation.Observation``
objects, written without RLBench installed: stand-in classes with RLBench's module and class names are put into
``sys.modules`` only while pickling. Its only globals are those two classes, numpy's array reconstruction helpers
and builtins.
"""

from __future__ import annotations

import pickle
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.errors import DynarendError, SynthError
from dynarend_data.synthetic.writers import atomic_output

if TYPE_CHECKING:
    from dynarend_data.synthetic.types import CameraSpec, SyntheticEpisodeLike

__all__ = [
    "DEPTH_SCALE",
    "RLBENCH_CAMERAS",
    "Demo",
    "Observation",
    "float_array_to_rgb_image",
    "mask_to_rgb_image",
    "rlbench_extrinsics",
    "rlbench_intrinsics",
    "write_rlbench",
]

RLBENCH_CAMERAS = ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")
"""The camera names RLBench knows."""
DEPTH_SCALE = 2**24 - 1
"""RLBench's scale factor for depth packed into RGB PNGs."""
PICKLE_PROTOCOL = 4
"""Pickle protocol of ``low_dim_obs.pkl`` (Python 3's default, as RLBench writes it)."""

_FLIP_XY = np.diag([-1.0, -1.0, 1.0, 1.0])


class Demo:
    """Stand-in for ``rlbench.demo.Demo`` with RLBench's attribute names (pickled under RLBench's name)."""

    __module__ = "rlbench.demo"
    __qualname__ = "Demo"

    def __init__(
        self, observations: list[Observation], random_seed: Any = None, num_reset_attempts: Any = None
    ) -> None:
        self._observations = observations
        self.random_seed = random_seed
        self.variation_number = 0
        self.num_reset_attempts = num_reset_attempts

    def __len__(self) -> int:
        """Number of observations."""
        return len(self._observations)

    def __getitem__(self, i: int) -> Observation:
        """The ``i``-th observation."""
        return self._observations[i]


class Observation:
    """Stand-in for ``rlbench.backend.observation.Observation``: attributes set from keyword arguments."""

    __module__ = "rlbench.backend.observation"
    __qualname__ = "Observation"

    def __init__(self, **attributes: Any) -> None:
        self.__dict__.update(attributes)


def rlbench_extrinsics(T_base_cam: np.ndarray) -> np.ndarray:
    """RLBench's (4, 4) camera-to-world extrinsics of an OpenCV camera pose ``T_base_cam``: x and y axes flipped."""
    return np.asarray(T_base_cam, dtype=np.float64) @ _FLIP_XY


def rlbench_intrinsics(K: np.ndarray) -> np.ndarray:
    """RLBench's (3, 3) intrinsics of an OpenCV ``K``: the focal lengths negated (as PyRep returns them)."""
    K_rl = np.array(K, dtype=np.float64).reshape(3, 3)
    K_rl[0, 0] = -K_rl[0, 0]
    K_rl[1, 1] = -K_rl[1, 1]
    return K_rl


def float_array_to_rgb_image(float_array: np.ndarray, scale_factor: int = DEPTH_SCALE) -> np.ndarray:
    """Pack a (H, W) float array into a (H, W, 3) uint8 RGB image as RLBench's ``float_array_to_rgb_image``."""
    v = np.clip(np.floor(np.asarray(float_array, dtype=np.float64) * scale_factor + 0.5), 0, 2**24 - 1)
    v = v.astype(np.int64)
    rgb = np.empty((*v.shape, 3), dtype=np.uint8)
    rgb[..., 0] = v // 65536
    rgb[..., 1] = (v % 65536) // 256
    rgb[..., 2] = v % 256
    return rgb


def mask_to_rgb_image(object_id: np.ndarray) -> np.ndarray:
    """Encode a (H, W) integer id image as (H, W, 3) uint8 RGB with id = R + 256 G + 65536 B.

    Raises:
        SynthError: an id is negative or needs more than 24 bits.
    """
    ids = np.asarray(object_id).astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= 2**24):
        raise SynthError(f"Mask ids must lie in [0, 2**24); found [{ids.min()}, {ids.max()}]")
    rgb = np.empty((*ids.shape, 3), dtype=np.uint8)
    rgb[..., 0] = ids % 256
    rgb[..., 1] = (ids // 256) % 256
    rgb[..., 2] = ids // 65536
    return rgb


def write_rlbench(
    episode: SyntheticEpisodeLike,
    root: Path,
    *,
    task: str = "pick_and_place_synthetic",
    variation: int = 0,
    episode_index: int = 0,
    rate_hz: float = 20.0,
    overwrite: bool = False,
) -> Path:
    """Write the episode as ``<root>/<task>/variation<V>/episodes/episode<E>/`` in RLBench's layout.

    Args:
        episode: the episode; its camera names must be RLBench's (:data:`RLBENCH_CAMERAS`).
        root: the dataset root.
        task: task folder name.
        variation: variation number.
        episode_index: episode number.
        rate_hz: rate of the synchronous observations, sampled from the robot's first to its last sample.
        overwrite: replace an existing episode folder.

    Returns:
        The episode folder.

    Raises:
        SynthError: a camera name outside RLBench's, a camera with lens distortion, bad arguments, an existing
            episode folder without ``overwrite``, or a failed write.
    """
    import cv2

    bad = [cam.name for cam in episode.cameras if cam.name not in RLBENCH_CAMERAS]
    if bad:
        raise SynthError(
            f"RLBench has no camera named {', '.join(map(repr, bad))}; "
            f"expected names from: {', '.join(RLBENCH_CAMERAS)}"
        )
    distorted = [f"{c.name} ({c.intrinsics.distortion_model})" for c in episode.cameras if _is_distorted(c)]
    if distorted:
        raise SynthError(
            f"RLBench cameras are ideal pinholes, but these have lens distortion: {', '.join(distorted)}; "
            "generate the episode without distortion"
        )
    if not rate_hz > 0:
        raise SynthError(f"RLBench rate_hz must be positive, found {rate_hz}")
    if variation < 0 or episode_index < 0:
        raise SynthError(f"RLBench variation and episode index must be >= 0, found {variation}, {episode_index}")
    if not task or "/" in task or task.startswith("."):
        raise SynthError(f"RLBench task name {task!r} is not a plain folder name")
    t_robot = np.asarray(episode.robot.t_ns, dtype=np.int64)
    if len(t_robot) == 0:
        raise SynthError(f"Episode {episode.meta.episode_id!r} has no robot samples")
    times = sample_times(int(t_robot[0]), int(t_robot[-1]), rate_hz)
    out = Path(root) / task / f"variation{variation}" / "episodes" / f"episode{episode_index}"

    try:
        with atomic_output(out, overwrite=overwrite) as staged:
            staged.mkdir()
            for cam in episode.cameras:
                for kind in ("rgb", "depth", "mask"):
                    (staged / f"{cam.name}_{kind}").mkdir()
            observations = []
            for i, t in enumerate(times):
                frames = episode.frames_at(t)
                for cam in episode.cameras:
                    frame = frames.get(cam.name)
                    if frame is None:
                        raise SynthError(f"frames_at({t}) returned no frame for camera {cam.name!r}")
                    depth_png = float_array_to_rgb_image(_normalised_depth(frame.depth_m, cam))
                    _imwrite(cv2, staged / f"{cam.name}_rgb" / f"{i}.png", np.asarray(frame.rgb, dtype=np.uint8))
                    _imwrite(cv2, staged / f"{cam.name}_depth" / f"{i}.png", depth_png)
                    _imwrite(cv2, staged / f"{cam.name}_mask" / f"{i}.png", mask_to_rgb_image(frame.object_id))
                observations.append(_observation(episode, t, frames))
            seed_state = np.random.RandomState(episode.meta.seed % 2**32).get_state()
            demo = Demo(observations, random_seed=seed_state, num_reset_attempts=0)
            demo.variation_number = variation
            with _rlbench_modules(), (staged / "low_dim_obs.pkl").open("wb") as f:
                pickle.dump(demo, f, protocol=PICKLE_PROTOCOL)
            with (staged / "variation_descriptions.pkl").open("wb") as f:
                pickle.dump(variation_descriptions(episode.meta.instruction), f, protocol=PICKLE_PROTOCOL)
            with (staged / "variation_number.pkl").open("wb") as f:
                pickle.dump(int(variation), f, protocol=PICKLE_PROTOCOL)
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing RLBench episode {out}: {err}") from err
    return out


def sample_times(t_start_ns: int, t_end_ns: int, rate_hz: float) -> list[int]:
    """Times ``t_start + round(i * 1e9 / rate_hz)`` for every ``i`` that stays within ``t_end``."""
    period = 1e9 / rate_hz
    n = int(np.floor((t_end_ns - t_start_ns) / period + 1e-9)) + 1
    return [t_start_ns + round(i * period) for i in range(max(n, 1))]


def variation_descriptions(instruction: str) -> list[str]:
    """The instruction followed by two paraphrases (RLBench lists several phrasings per variation)."""
    base = instruction.strip().rstrip(".")
    if not base:
        return [instruction]
    lower = base[0].lower() + base[1:]
    out = [instruction]
    for text in (f"please {lower}", f"can you {lower}?"):
        if text not in out:
            out.append(text)
    return out


def _is_distorted(cam: CameraSpec) -> bool:
    intr = cam.intrinsics
    return intr.distortion_model != "none" and any(float(d) != 0.0 for d in intr.D)


def _normalised_depth(depth_m: np.ndarray, cam: CameraSpec) -> np.ndarray:
    near, far = float(cam.near), float(cam.far)
    if not far > near:
        raise SynthError(f"Camera {cam.name!r}: far ({far}) must exceed near ({near})")
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    x = np.where(valid, (np.where(valid, d, far) - near) / (far - near), 1.0)
    return np.clip(x, 0.0, 1.0)


def _observation(episode: SyntheticEpisodeLike, t_ns: int, frames: dict[str, Any]) -> Observation:
    state = episode.robot_state_at(t_ns)
    ee_pose = np.asarray(state["ee_pose"], dtype=np.float64).reshape(7)
    attributes: dict[str, Any] = {}
    for name in RLBENCH_CAMERAS:
        for kind in ("rgb", "depth", "mask", "point_cloud"):
            attributes[f"{name}_{kind}"] = None
    misc: dict[str, Any] = {}
    for cam in episode.cameras:
        misc[f"{cam.name}_camera_extrinsics"] = rlbench_extrinsics(frames[cam.name].T_base_cam)
        misc[f"{cam.name}_camera_intrinsics"] = rlbench_intrinsics(cam.intrinsics.K)
        misc[f"{cam.name}_camera_near"] = float(cam.near)
        misc[f"{cam.name}_camera_far"] = float(cam.far)
    attributes.update(
        joint_velocities=np.asarray(state["joint_vel"], dtype=np.float64).reshape(7).copy(),
        joint_positions=np.asarray(state["joint_pos"], dtype=np.float64).reshape(7).copy(),
        joint_forces=np.zeros(7),
        gripper_open=1.0 if bool(np.asarray(state["gripper_open"]).reshape(())) else 0.0,
        gripper_pose=ee_pose.copy(),
        gripper_matrix=_pose_matrix(ee_pose),
        gripper_joint_positions=np.asarray(state["finger_pos"], dtype=np.float64).reshape(2).copy(),
        gripper_touch_forces=np.zeros(6),
        task_low_dim_state=np.zeros(0),
        ignore_collisions=np.array(1.0),
        misc=misc,
    )
    return Observation(**attributes)


def _pose_matrix(pose_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = pose_xyzw[3:] / np.linalg.norm(pose_xyzw[3:])
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = pose_xyzw[:3]
    return T


def _imwrite(cv2: Any, path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise SynthError(f"Writing {path}: cv2.imwrite failed")


@contextmanager
def _rlbench_modules() -> Iterator[None]:
    """Make ``rlbench.demo.Demo`` and ``rlbench.backend.observation.Observation`` importable while pickling.

    Modules already in ``sys.modules`` under those names are restored afterwards; new ones are removed.
    """
    rlbench = types.ModuleType("rlbench")
    demo = types.ModuleType("rlbench.demo")
    backend = types.ModuleType("rlbench.backend")
    observation = types.ModuleType("rlbench.backend.observation")
    demo.Demo = Demo  # type: ignore[attr-defined]
    observation.Observation = Observation  # type: ignore[attr-defined]
    backend.observation = observation  # type: ignore[attr-defined]
    rlbench.demo = demo  # type: ignore[attr-defined]
    rlbench.backend = backend  # type: ignore[attr-defined]
    modules = {m.__name__: m for m in (rlbench, demo, backend, observation)}
    missing = object()
    saved = {name: sys.modules.get(name, missing) for name in modules}
    sys.modules.update(modules)
    try:
        yield
    finally:
        for name, previous in saved.items():
            if previous is missing:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = previous  # type: ignore[assignment]
