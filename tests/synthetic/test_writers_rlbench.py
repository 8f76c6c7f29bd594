"""Round trip of the RLBench writer: layout, PNG encodings, the Demo pickle and the camera convention."""

from __future__ import annotations

import dataclasses
import pickle
import pickletools
import sys
import types
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from dynarend_data.errors import SynthError
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import SyntheticEpisode, generate_episode
from dynarend_data.synthetic.types import CameraFrame
from dynarend_data.synthetic.writers import write_episode
from dynarend_data.synthetic.writers.rlbench import (
    RLBENCH_CAMERAS,
    mask_to_rgb_image,
    sample_times,
    write_rlbench,
)

DEPTH_SCALE = 2**24 - 1
RATE_HZ = 10.0
NUMPY_HELPERS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
RLBENCH_CLASSES = {("rlbench.demo", "Demo"), ("rlbench.backend.observation", "Observation")}


# --- RLBench's own code, reimplemented ----------------------------------------------------------------------


def rlbench_float_array_to_rgb_image(float_array: np.ndarray, scale_factor: int = DEPTH_SCALE) -> np.ndarray:
    """rlbench.backend.utils.float_array_to_rgb_image, without PIL (returns the RGB array)."""
    scaled_array = np.floor(float_array * scale_factor + 0.5)
    scaled_array = np.clip(scaled_array, 0, 2**24 - 1).astype(np.int32)
    rg = np.divide(scaled_array, 256)
    r = np.divide(rg, 256)
    g = np.mod(rg, 256)
    rgb_array = np.zeros((*scaled_array.shape, 3), dtype=np.uint8)
    rgb_array[..., 0] = r
    rgb_array[..., 1] = g
    rgb_array[..., 2] = np.mod(scaled_array, 256)
    return rgb_array


def rlbench_image_to_float_array(image: np.ndarray, scale_factor: int = DEPTH_SCALE) -> np.ndarray:
    """rlbench.backend.utils.image_to_float_array for a 3-channel image."""
    float_array = np.sum(image * [65536, 256, 1], axis=2)
    return float_array / scale_factor


def rlbench_pointcloud(depth: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """rlbench.backend.utils.pointcloud_from_depth_and_camera_params (same matrices, same order)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    upc = np.stack([u, v, np.ones_like(u)], axis=-1)
    pc = upc * depth[..., None]
    C = np.expand_dims(extrinsics[:3, 3], 0).T
    R = extrinsics[:3, :3]
    R_inv = R.T
    R_inv_C = np.matmul(R_inv, C)
    ext = np.concatenate((R_inv, -R_inv_C), -1)
    cam_proj_mat = np.matmul(intrinsics, ext)
    cam_proj_mat_homo = np.concatenate([cam_proj_mat, [np.array([0, 0, 0, 1])]])
    cam_proj_mat_inv = np.linalg.inv(cam_proj_mat_homo)[0:3]
    pixel_homo = np.concatenate([pc, np.ones((h, w, 1))], -1)
    return np.einsum("ij,hwj->hwi", cam_proj_mat_inv, pixel_homo)


def opencv_pointcloud(depth: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    pts = np.stack([x, y, depth], axis=-1)
    return pts @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


class _Plain:
    pass


class RestrictedUnpickler(pickle.Unpickler):
    """Maps the RLBench classes to plain local types, allows numpy's array helpers, refuses everything else."""

    def __init__(self, f: Any) -> None:
        super().__init__(f)
        self.requested: set[tuple[str, str]] = set()

    def find_class(self, module: str, name: str) -> Any:
        self.requested.add((module, name))
        if (module, name) in RLBENCH_CLASSES:
            return type(name, (_Plain,), {})
        if (module, name) in NUMPY_HELPERS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")


def pickle_globals(data: bytes) -> set[tuple[str, str]]:
    """Every global a pickle references, from its opcodes (GLOBAL, and STACK_GLOBAL with memoised strings)."""
    found: set[tuple[str, str]] = set()
    stack: list[Any] = []
    memo: dict[int, Any] = {}
    for op, arg, _ in pickletools.genops(data):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"):
            stack.append(arg)
        elif op.name == "MEMOIZE":
            memo[len(memo)] = stack[-1] if stack else None
        elif op.name in ("BINPUT", "LONG_BINPUT", "PUT"):
            memo[arg] = stack[-1] if stack else None
        elif op.name in ("BINGET", "LONG_BINGET", "GET"):
            stack.append(memo.get(arg))
        elif op.name == "STACK_GLOBAL":
            found.add((stack[-2], stack[-1]))
            stack.append(None)
        elif op.name in ("GLOBAL", "INST"):
            module, name = arg.split(" ", 1)
            found.add((module, name))
            stack.append(None)
        else:
            stack.append(None)
    return found


# --- fixtures -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episode() -> SyntheticEpisode:
    realism = RealismConfig(depth_noise_std_m=0.002, depth_hole_fraction=0.05, depth_edge_holes=True)
    cfg = SynthConfig(
        duration_s=2.0, width=64, height=48, seed=7, camera_rate_hz=10.0, robot_rate_hz=100.0,
        num_cameras=1, wrist_camera=True, realism=realism,
    )
    return generate_episode(cfg)


@pytest.fixture(scope="module")
def written(episode: SyntheticEpisode, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    assert "rlbench" not in sys.modules
    root = tmp_path_factory.mktemp("rlbench")
    out = write_rlbench(episode, root, variation=2, episode_index=3, rate_hz=RATE_HZ)
    assert "rlbench" not in sys.modules
    assert not any(name.startswith("rlbench") for name in sys.modules)
    times = sample_times(int(episode.robot.t_ns[0]), int(episode.robot.t_ns[-1]), RATE_HZ)
    frames = [episode.frames_at(t) for t in times]
    return {"root": root, "out": out, "times": times, "frames": frames}


def load_demo(path: Path) -> tuple[Any, set[tuple[str, str]]]:
    with path.open("rb") as f:
        unpickler = RestrictedUnpickler(f)
        return unpickler.load(), unpickler.requested


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and bgr.dtype == np.uint8 and bgr.ndim == 3, path
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# --- tests --------------------------------------------------------------------------------------------------


def test_layout(episode: SyntheticEpisode, written: dict[str, Any]) -> None:
    out = written["out"]
    assert out == written["root"] / "pick_and_place_synthetic" / "variation2" / "episodes" / "episode3"
    n = len(written["times"])
    assert n == 21  # 2 s at 10 Hz, both ends included
    expected = {"low_dim_obs.pkl", "variation_descriptions.pkl", "variation_number.pkl"}
    for cam in episode.cameras:
        for kind in ("rgb", "depth", "mask"):
            expected.add(f"{cam.name}_{kind}")
            pngs = sorted(p.name for p in (out / f"{cam.name}_{kind}").iterdir())
            assert pngs == sorted(f"{i}.png" for i in range(n))
    assert {p.name for p in out.iterdir()} == expected
    assert [p.name for p in out.parent.iterdir()] == ["episode3"]  # no temporary left behind
    with (out / "variation_number.pkl").open("rb") as f:
        assert pickle.load(f) == 2
    with (out / "variation_descriptions.pkl").open("rb") as f:
        descriptions = pickle.load(f)
    assert isinstance(descriptions, list) and 2 <= len(descriptions) <= 3
    assert descriptions[0] == episode.meta.instruction
    assert all(isinstance(d, str) and d for d in descriptions) and len(set(descriptions)) == len(descriptions)


def test_rgb_and_mask_pngs(episode: SyntheticEpisode, written: dict[str, Any]) -> None:
    out = written["out"]
    for i, frames in enumerate(written["frames"]):
        for cam in episode.cameras:
            frame: CameraFrame = frames[cam.name]
            np.testing.assert_array_equal(read_rgb(out / f"{cam.name}_rgb" / f"{i}.png"), frame.rgb)
            mask_rgb = read_rgb(out / f"{cam.name}_mask" / f"{i}.png").astype(np.int64)
            ids = mask_rgb[..., 0] + 256 * mask_rgb[..., 1] + 65536 * mask_rgb[..., 2]
            np.testing.assert_array_equal(ids, frame.object_id)


def test_mask_encoding_uses_all_three_channels() -> None:
    ids = np.array([[0, 1, 255, 256], [65535, 65536, 70000, 2**24 - 1]])
    rgb = mask_to_rgb_image(ids).astype(np.int64)
    np.testing.assert_array_equal(rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2], ids)
    with pytest.raises(SynthError):
        mask_to_rgb_image(np.array([[2**24]]))


def test_depth_pngs_decode_with_rlbench_formula(episode: SyntheticEpisode, written: dict[str, Any]) -> None:
    out = written["out"]
    specs = {c.name: c for c in episode.cameras}
    checked = 0
    for i, frames in enumerate(written["frames"]):
        for name, spec in specs.items():
            png = read_rgb(out / f"{name}_depth" / f"{i}.png")
            depth = frames[name].depth_m.astype(np.float64)
            near, far = spec.near, spec.far
            valid = depth > 0
            normalised = np.where(valid, (depth - near) / (far - near), 1.0)
            # PNG exactness: the pixels are exactly what RLBench's own encoder produces
            np.testing.assert_array_equal(png, rlbench_float_array_to_rgb_image(normalised))
            decoded = near + rlbench_image_to_float_array(png) * (far - near)
            inside = valid & (depth >= near) & (depth <= far)
            assert np.all(np.abs(decoded[inside] - depth[inside]) <= (far - near) / 2**24)
            np.testing.assert_allclose(decoded[~valid], far, rtol=0, atol=1e-12)  # no depth -> far
            np.testing.assert_allclose(decoded[valid & (depth > far)], far, rtol=0, atol=1e-12)
            checked += int(inside.sum())
            assert (~valid).any() or name == "wrist"
    assert checked > 1000


def test_low_dim_obs_pickle_globals(written: dict[str, Any]) -> None:
    data = (written["out"] / "low_dim_obs.pkl").read_bytes()
    assert data[0:2] >= b"\x80\x02"  # protocol 2 or higher
    found = pickle_globals(data)
    allowed = RLBENCH_CLASSES | NUMPY_HELPERS
    assert found <= allowed | {g for g in found if g[0] == "builtins"}, found - allowed
    assert found >= RLBENCH_CLASSES
    assert found >= {("numpy", "ndarray"), ("numpy", "dtype")}
    assert any(name == "_reconstruct" for _, name in found)
    _, requested = load_demo(written["out"] / "low_dim_obs.pkl")
    assert requested == found


def test_low_dim_obs_content(episode: SyntheticEpisode, written: dict[str, Any]) -> None:
    demo, _ = load_demo(written["out"] / "low_dim_obs.pkl")
    assert type(demo).__name__ == "Demo"
    assert demo.num_reset_attempts == 0
    assert demo.random_seed[0] == "MT19937"
    assert len(demo._observations) == len(written["times"])
    specs = {c.name: c for c in episode.cameras}
    for obs, t, frames in zip(demo._observations, written["times"], written["frames"], strict=True):
        assert type(obs).__name__ == "Observation"
        for name in RLBENCH_CAMERAS:
            for kind in ("rgb", "depth", "mask", "point_cloud"):
                assert getattr(obs, f"{name}_{kind}") is None
        state = episode.robot_state_at(t)
        np.testing.assert_array_equal(obs.joint_positions, state["joint_pos"])
        np.testing.assert_array_equal(obs.joint_velocities, state["joint_vel"])
        np.testing.assert_array_equal(obs.gripper_pose, state["ee_pose"])
        np.testing.assert_array_equal(obs.gripper_joint_positions, state["finger_pos"])
        assert obs.gripper_open == (1.0 if state["gripper_open"] else 0.0) and isinstance(obs.gripper_open, float)
        assert obs.joint_forces.shape == (7,) and not obs.joint_forces.any()
        assert obs.gripper_touch_forces.shape == (6,) and not obs.gripper_touch_forces.any()
        assert float(obs.ignore_collisions) == 1.0
        assert isinstance(obs.task_low_dim_state, np.ndarray)
        T = obs.gripper_matrix
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T[:3, 3], state["ee_pose"][:3])
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        for name, spec in specs.items():
            K_rl = obs.misc[f"{name}_camera_intrinsics"]
            assert K_rl[0, 0] < 0 and K_rl[1, 1] < 0
            np.testing.assert_array_equal(np.abs(K_rl), spec.intrinsics.K)
            np.testing.assert_allclose(
                obs.misc[f"{name}_camera_extrinsics"], frames[name].T_base_cam @ np.diag([-1.0, -1.0, 1.0, 1.0])
            )
            assert obs.misc[f"{name}_camera_near"] == spec.near
            assert obs.misc[f"{name}_camera_far"] == spec.far


def test_reprojection_rlbench_convention_matches_opencv(episode: SyntheticEpisode, written: dict[str, Any]) -> None:
    demo, _ = load_demo(written["out"] / "low_dim_obs.pkl")
    specs = {c.name: c for c in episode.cameras}
    for i in (0, len(written["times"]) // 2):
        obs, frames = demo._observations[i], written["frames"][i]
        for name, spec in specs.items():
            png = read_rgb(written["out"] / f"{name}_depth" / f"{i}.png")
            depth = spec.near + rlbench_image_to_float_array(png) * (spec.far - spec.near)
            ours = opencv_pointcloud(depth, spec.intrinsics.K, frames[name].T_base_cam)
            theirs = rlbench_pointcloud(
                depth, obs.misc[f"{name}_camera_extrinsics"], obs.misc[f"{name}_camera_intrinsics"]
            )
            np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-6)
            # and a point RLBench reconstructs projects back onto its pixel with our K and T_base_cam
            v, u = 10, 20
            X = theirs[v, u]
            T_cam_base = np.linalg.inv(frames[name].T_base_cam)
            x_cam = T_cam_base[:3, :3] @ X + T_cam_base[:3, 3]
            uvw = spec.intrinsics.K @ x_cam
            np.testing.assert_allclose(uvw[:2] / uvw[2], [u, v], atol=1e-6)


def test_existing_sys_modules_entry_is_restored(episode: SyntheticEpisode, tmp_path: Path) -> None:
    sentinel = types.ModuleType("rlbench")
    sys.modules["rlbench"] = sentinel
    try:
        write_rlbench(episode, tmp_path, rate_hz=2.0)
        assert sys.modules["rlbench"] is sentinel
        assert "rlbench.demo" not in sys.modules
    finally:
        del sys.modules["rlbench"]


def test_write_episode_dispatch_and_overwrite(episode: SyntheticEpisode, tmp_path: Path) -> None:
    out = write_episode(episode, tmp_path, "rlbench")
    assert out == tmp_path / "pick_and_place_synthetic" / "variation0" / "episodes" / "episode0"
    (out / "stale.txt").write_text("old")
    with pytest.raises(SynthError, match=str(out)):
        write_episode(episode, tmp_path, "rlbench")
    write_episode(episode, tmp_path, "rlbench", overwrite=True)
    assert not (out / "stale.txt").exists()
    assert (out / "low_dim_obs.pkl").is_file()
    assert [p.name for p in out.parent.iterdir()] == ["episode0"]


def test_non_rlbench_camera_name_refused(episode: SyntheticEpisode, tmp_path: Path) -> None:
    class Renamed:
        def __init__(self, ep: SyntheticEpisode) -> None:
            self.meta, self.robot = ep.meta, ep.robot
            self.cameras = (dataclasses.replace(ep.cameras[0], name="realsense_d435"), *ep.cameras[1:])

    with pytest.raises(SynthError, match="realsense_d435"):
        write_rlbench(Renamed(episode), tmp_path)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_distorted_camera_refused(tmp_path: Path) -> None:
    cfg = SynthConfig(duration_s=2.0, width=32, height=24, realism=RealismConfig(distortion=True))
    with pytest.raises(SynthError, match="distortion"):
        write_rlbench(generate_episode(cfg), tmp_path)
    assert list(tmp_path.iterdir()) == []
