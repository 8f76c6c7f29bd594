"""RLBench source: round trip from the synthetic writer, the camera convention by reprojection, bad inputs."""

from __future__ import annotations

import os
import pickle
import re
import shutil
import subprocess
import sys
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import dynarend_data.ingest.rlbench as rl
from dynarend_data.errors import IngestError
from dynarend_data.geometry.se3 import pose7_to_matrix
from dynarend_data.ingest.rlbench import (
    RLBenchDemo,
    RLBenchObservation,
    decode_depth,
    find_rlbench_episodes,
    image_to_float_array,
    is_rlbench_episode,
    load_pickle,
    open_rlbench_episode,
    read_mask,
)
from dynarend_data.ingest.types import SourceEpisode, SyncedFrame
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import SyntheticEpisode, generate_episode
from dynarend_data.synthetic.ground_truth import GroundTruth, ground_truth_of, render_ground_truth
from dynarend_data.synthetic.types import CameraFrame
from dynarend_data.synthetic.writers import rlbench as writer
from dynarend_data.synthetic.writers.rlbench import sample_times, write_rlbench

RATE_HZ = 20.0
DEPTH_SCALE = 2**24 - 1
TASK = "pick_and_place_synthetic"


# --- RLBench's own code, reimplemented (rlbench.backend.utils) -------------------------------------------------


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


def our_pointcloud(depth: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Back-project with OpenCV intrinsics and T_base_cam: (H, W, 3) points in the base frame."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1)
    return pts @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


# --- fixtures ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episode() -> SyntheticEpisode:
    realism = RealismConfig(depth_hole_fraction=0.05, depth_edge_holes=True)
    cfg = SynthConfig(
        duration_s=3.0,
        width=64,
        height=48,
        seed=11,
        num_cameras=3,
        wrist_camera=True,
        camera_rate_hz=RATE_HZ,
        robot_rate_hz=100.0,
        realism=realism,
    )
    return generate_episode(cfg)


@pytest.fixture(scope="module")
def written(episode: SyntheticEpisode, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rlbench")
    return write_rlbench(episode, root, variation=4, episode_index=12, rate_hz=RATE_HZ)


@pytest.fixture(scope="module")
def times(episode: SyntheticEpisode) -> list[int]:
    return sample_times(int(episode.robot.t_ns[0]), int(episode.robot.t_ns[-1]), RATE_HZ)


@pytest.fixture(scope="module")
def truth(episode: SyntheticEpisode, times: list[int]) -> list[dict[str, CameraFrame]]:
    return [episode.frames_at(t) for t in times]


@pytest.fixture(scope="module")
def gt(episode: SyntheticEpisode) -> GroundTruth:
    return ground_truth_of(episode)


@pytest.fixture(scope="module")
def source(written: Path) -> SourceEpisode:
    return open_rlbench_episode(written)


@pytest.fixture(scope="module")
def frames(source: SourceEpisode) -> list[SyncedFrame]:
    return list(source.frames)


@pytest.fixture
def copy(written: Path, tmp_path: Path) -> Path:
    """A private copy of the written episode, keeping the RLBench layout, for tests that damage it."""
    dst = tmp_path / TASK / "variation4" / "episodes" / "episode12"
    shutil.copytree(written, dst)
    return dst


def stand_in_modules(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the synthetic writer's RLBench stand-ins importable under RLBench's names (for pickling in tests)."""
    mods = {
        name: types.ModuleType(name)
        for name in ("rlbench", "rlbench.demo", "rlbench.backend", "rlbench.backend.observation")
    }
    mods["rlbench.demo"].Demo = writer.Demo  # type: ignore[attr-defined]
    mods["rlbench.backend.observation"].Observation = writer.Observation  # type: ignore[attr-defined]
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)


def rewrite_demo(
    ep: Path, mutate: Callable[[list[dict[str, Any]]], None], monkeypatch: pytest.MonkeyPatch, protocol: int = 4
) -> None:
    """Load low_dim_obs.pkl, let ``mutate`` edit the observations' attribute dicts, write it back as RLBench would."""
    demo = load_pickle(ep / "low_dim_obs.pkl")
    attrs = [dict(o.__dict__) for o in demo.observations]
    mutate(attrs)
    new = writer.Demo([writer.Observation(**a) for a in attrs], random_seed=demo.random_seed, num_reset_attempts=0)
    with monkeypatch.context() as m:
        stand_in_modules(m)
        (ep / "low_dim_obs.pkl").write_bytes(pickle.dumps(new, protocol=protocol))


def write_png(path: Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


# --- finding episodes ------------------------------------------------------------------------------------------


def test_find_rlbench_episodes_natural_order(tmp_path: Path) -> None:
    def make(rel: str, *, rgb: bool = True) -> Path:
        p = tmp_path / rel
        p.mkdir(parents=True)
        (p / "low_dim_obs.pkl").write_bytes(b"")
        if rgb:
            (p / "wrist_rgb").mkdir()
        return p

    for rel in (
        "b_task/variation10/episodes/episode0",
        "b_task/variation2/episodes/episode10",
        "b_task/variation2/episodes/episode2",
        "a_task/variation0/episodes/episode1",
    ):
        make(rel)
    make("a_task/variation0/episodes/episode3", rgb=False)  # no <cam>_rgb/: not an episode
    (tmp_path / "a_task/variation0/episodes/episode1/wrist_rgb/nested").mkdir()
    found = find_rlbench_episodes(tmp_path)
    assert [str(p.relative_to(tmp_path)) for p in found] == [
        "a_task/variation0/episodes/episode1",
        "b_task/variation2/episodes/episode2",
        "b_task/variation2/episodes/episode10",
        "b_task/variation10/episodes/episode0",
    ]
    assert find_rlbench_episodes(tmp_path / "b_task" / "variation2") == found[1:3]
    assert is_rlbench_episode(found[0]) and not is_rlbench_episode(tmp_path / "a_task/variation0/episodes/episode3")
    assert not is_rlbench_episode(tmp_path / "missing")
    with pytest.raises(IngestError, match="missing"):
        find_rlbench_episodes(tmp_path / "missing")


def test_find_the_written_episode(written: Path) -> None:
    root = written.parents[3]
    assert find_rlbench_episodes(root) == [written]
    assert is_rlbench_episode(written)


# --- round trip ------------------------------------------------------------------------------------------------


def test_episode_metadata(episode: SyntheticEpisode, source: SourceEpisode, times: list[int]) -> None:
    n = len(times)
    assert n == 61  # 3 s at 20 Hz, both ends
    assert source.frame_count == n
    assert source.episode_id == f"{TASK}_var4_ep12"
    assert source.source_kind == "rlbench"
    assert source.frame_rate_hz == 20.0
    assert source.instruction == episode.meta.instruction
    assert source.base_frame == "world" and source.ee_frame == "gripper"
    assert source.joint_names == [f"joint{j}" for j in range(7)]
    assert [c.name for c in source.cameras] == ["front", "left_shoulder", "right_shoulder", "wrist"]
    assert [c.moving for c in source.cameras] == [False, False, False, True]
    assert all(c.has_depth for c in source.cameras)
    assert set(source.sync) == {"front", "left_shoulder", "right_shoulder", "wrist"}
    for report in source.sync.values():
        assert (report.seen, report.kept, report.dropped) == (n, n, 0)
        assert report.max_offset_ms == 0.0 and report.median_offset_ms == 0.0
    assert source.warnings == []


def test_calibration_matches_ground_truth(episode: SyntheticEpisode, source: SourceEpisode) -> None:
    specs = {c.name: c for c in episode.cameras}
    for cam in source.cameras:
        spec = specs[cam.name]
        assert (cam.intrinsics.width, cam.intrinsics.height) == (64, 48)
        np.testing.assert_allclose(cam.intrinsics.K, spec.intrinsics.K, rtol=0, atol=1e-9)
        assert cam.intrinsics.distortion_model == "none"
        if spec.T_base_cam is not None:
            assert cam.T_base_cam is not None
            np.testing.assert_allclose(cam.T_base_cam, spec.T_base_cam, rtol=0, atol=1e-6)
        else:
            assert cam.T_base_cam is None


def test_frames_match_ground_truth(
    episode: SyntheticEpisode, frames: list[SyncedFrame], truth: list[dict[str, CameraFrame]], times: list[int]
) -> None:
    assert len(frames) == len(times)
    specs = {c.name: c for c in episode.cameras}
    wrist = specs["wrist"]
    valid_checked = 0
    zeros_checked = 0
    for i, (frame, t, gt_frames) in enumerate(zip(frames, times, truth, strict=True)):
        assert frame.t_ns == round(i * 1e9 / RATE_HZ) == t
        assert set(frame.rgb) == set(frame.depth_m) == set(specs)
        assert set(frame.T_base_cam) == {"wrist"}
        np.testing.assert_allclose(frame.T_base_cam["wrist"], episode.camera_pose_at(wrist, t), rtol=0, atol=1e-6)
        for name, spec in specs.items():
            g = gt_frames[name]
            assert frame.rgb[name].dtype == np.uint8 and frame.rgb[name].shape == (48, 64, 3)
            np.testing.assert_array_equal(frame.rgb[name], g.rgb)
            d = frame.depth_m[name]
            assert d.dtype == np.float32 and d.shape == (48, 64)
            valid = g.depth_m > 0
            tol = (spec.far - spec.near) / 2**24 + 1e-6
            assert np.max(np.abs(d[valid].astype(np.float64) - g.depth_m[valid])) <= tol
            assert np.all(d[~valid] == 0.0)
            valid_checked += int(valid.sum())
            zeros_checked += int((~valid).sum())
        state = episode.robot_state_at(t)
        assert frame.joint_pos is not None and frame.joint_vel is not None
        np.testing.assert_allclose(frame.joint_pos, state["joint_pos"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(frame.joint_vel, state["joint_vel"], rtol=0, atol=1e-9)
        assert frame.ee_pose is not None and frame.ee_pose.shape == (7,)
        np.testing.assert_allclose(frame.ee_pose[:3], state["ee_pose"][:3], rtol=0, atol=1e-9)
        q, q_true = frame.ee_pose[3:], state["ee_pose"][3:]
        assert min(np.abs(q - q_true).max(), np.abs(q + q_true).max()) <= 1e-9
        assert frame.gripper_open is bool(state["gripper_open"])
    assert valid_checked > 100_000 and zeros_checked > 1_000  # holes and background are exercised
    gripper = [f.gripper_open for f in frames]
    assert True in gripper and False in gripper


def test_depth_decoding_formula() -> None:
    near, far = 0.5, 2.5
    x = np.array([[0.0, 0.25, 0.5, 1.0 - 1.0 / DEPTH_SCALE, 1.0]])
    v = np.floor(x * DEPTH_SCALE + 0.5).astype(np.int64)
    png = np.stack([v // 65536, (v // 256) % 256, v % 256], axis=-1).astype(np.uint8)
    np.testing.assert_array_equal(image_to_float_array(png), v / DEPTH_SCALE)
    np.testing.assert_allclose(image_to_float_array(png), x, rtol=0, atol=0.5 / DEPTH_SCALE)
    d = decode_depth(png, near, far)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d[0, :4], near + v[0, :4] / DEPTH_SCALE * (far - near), rtol=0, atol=1e-6)
    assert d[0, 4] == 0.0  # the far plane: no measurement


def test_rlbench_formula_equals_ours(written: Path, source: SourceEpisode, frames: list[SyncedFrame]) -> None:
    demo = load_pickle(written / "low_dim_obs.pkl")
    cams = {c.name: c for c in source.cameras}
    for i in (0, 30, 60):
        misc = demo[i].misc
        for name, cam in cams.items():
            bgr = cv2.imread(str(written / f"{name}_depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
            assert bgr is not None
            x = np.sum(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) * np.array([65536, 256, 1]), axis=2) / DEPTH_SCALE
            near, far = misc[f"{name}_camera_near"], misc[f"{name}_camera_far"]
            depth = near + x * (far - near)  # RLBench's metric depth, far plane included
            theirs = rlbench_pointcloud(depth, misc[f"{name}_camera_extrinsics"], misc[f"{name}_camera_intrinsics"])
            T = cam.T_base_cam if cam.T_base_cam is not None else frames[i].T_base_cam[name]
            ours = our_pointcloud(depth, cam.intrinsics.K, T)
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6)
            # a point RLBench reconstructs projects back onto its pixel with our K and T_base_cam
            v, u = 17, 41
            p = np.linalg.inv(T) @ np.append(theirs[v, u], 1.0)
            uvw = cam.intrinsics.K @ p[:3]
            np.testing.assert_allclose(uvw[:2] / uvw[2], [u, v], rtol=0, atol=1e-6)


def test_render_from_ingested_calibration_reproduces_images(
    gt: GroundTruth, written: Path, source: SourceEpisode, frames: list[SyncedFrame], times: list[int]
) -> None:
    for i in (5, 45):
        for cam in source.cameras:
            T = cam.T_base_cam if cam.T_base_cam is not None else frames[i].T_base_cam[cam.name]
            r = render_ground_truth(gt, cam.intrinsics, T, times[i])
            d = frames[i].depth_m[cam.name]
            ok = d > 0
            assert ok.mean() > 0.3, (cam.name, ok.mean())
            assert np.max(np.abs(d[ok] - r.depth_m[ok])) <= 4.0 / 2**24 + 1e-6
            np.testing.assert_array_equal(frames[i].rgb[cam.name], r.rgb)
            np.testing.assert_array_equal(read_mask(written / f"{cam.name}_mask" / f"{i}.png"), r.object_id)


def cross_view_agreement(
    src_depth: np.ndarray,
    src_ids: np.ndarray,
    K_a: np.ndarray,
    T_a: np.ndarray,
    dst_depth: np.ndarray,
    dst_ids: np.ndarray,
    K_b: np.ndarray,
    T_b: np.ndarray,
) -> tuple[int, float]:
    """Project camera a's valid pixels into camera b; return (visible points, fraction seeing the same object)."""
    pts = our_pointcloud(src_depth.astype(np.float64), K_a, T_a)[src_depth > 0]
    ids = src_ids[src_depth > 0]
    T_b_base = np.linalg.inv(T_b)
    p = pts @ T_b_base[:3, :3].T + T_b_base[:3, 3]
    front = p[:, 2] > 0.05
    uvw = p[front] @ K_b.T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(int)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(int)
    h, w = dst_depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z, ids, u, v = p[front][inside, 2], ids[front][inside], u[inside], v[inside]
    visible = np.abs(dst_depth[v, u] - z) < 0.01  # not occluded in camera b
    if not visible.any():
        return 0, 0.0
    return int(visible.sum()), float(np.mean(dst_ids[v, u][visible] == ids[visible]))


def test_reprojection_into_another_camera(
    gt: GroundTruth, source: SourceEpisode, frames: list[SyncedFrame], times: list[int]
) -> None:
    cams = {c.name: c for c in source.cameras}
    i = 30
    for a, b in (("front", "left_shoulder"), ("right_shoulder", "front"), ("wrist", "front")):
        ca, cb = cams[a], cams[b]
        T_a = ca.T_base_cam if ca.T_base_cam is not None else frames[i].T_base_cam[a]
        assert cb.T_base_cam is not None
        ra = render_ground_truth(gt, ca.intrinsics, T_a, times[i])
        rb = render_ground_truth(gt, cb.intrinsics, cb.T_base_cam, times[i])
        n, agree = cross_view_agreement(
            frames[i].depth_m[a],
            ra.object_id,
            ca.intrinsics.K,
            T_a,
            rb.depth_m,
            rb.object_id,
            cb.intrinsics.K,
            cb.T_base_cam,
        )
        assert n > 300, (a, b, n)
        assert agree > 0.97, (a, b, agree)
        # control: RLBench's extrinsics taken as an OpenCV pose (no axis flip) do not line up
        flipped = T_a @ np.diag([-1.0, -1.0, 1.0, 1.0])
        n_bad, agree_bad = cross_view_agreement(
            frames[i].depth_m[a],
            ra.object_id,
            ca.intrinsics.K,
            flipped,
            rb.depth_m,
            rb.object_id,
            cb.intrinsics.K,
            cb.T_base_cam,
        )
        assert n_bad < n / 4 or agree_bad < 0.8, (a, b, n_bad, agree_bad)


def test_ee_pose_is_the_gripper_matrix(written: Path, frames: list[SyncedFrame]) -> None:
    demo = load_pickle(written / "low_dim_obs.pkl")
    for i in (0, 20, 60):
        np.testing.assert_allclose(pose7_to_matrix(frames[i].ee_pose), demo[i].gripper_matrix, rtol=0, atol=1e-9)


# --- options ---------------------------------------------------------------------------------------------------


def test_camera_subset_rate_names_and_id(written: Path) -> None:
    names = [f"j{k}" for k in range(7)]
    src = open_rlbench_episode(written, cameras=["wrist", "front"], rate_hz=10.0, joint_names=names, episode_id="mine")
    assert [c.name for c in src.cameras] == ["wrist", "front"]
    assert src.episode_id == "mine" and src.joint_names == names and src.frame_rate_hz == 10.0
    first, second = next(src.frames), next(src.frames)
    assert set(first.rgb) == {"wrist", "front"} and set(first.T_base_cam) == {"wrist"}
    assert (first.t_ns, second.t_ns) == (0, 100_000_000)
    with pytest.raises(IngestError, match="overhead_rgb"):
        open_rlbench_episode(written, cameras=["overhead"])
    with pytest.raises(IngestError, match="realsense"):
        open_rlbench_episode(written, cameras=["realsense"])
    with pytest.raises(IngestError, match="3 joint names"):
        open_rlbench_episode(written, joint_names=["a", "b", "c"])
    with pytest.raises(IngestError, match="rate_hz"):
        open_rlbench_episode(written, rate_hz=0.0)


def test_frames_are_read_lazily(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    real_imread = cv2.imread

    def counting_imread(path: str, *args: Any) -> Any:
        calls.append(path)
        return real_imread(path, *args)

    monkeypatch.setattr(cv2, "imread", counting_imread)
    src = open_rlbench_episode(copy)
    assert calls == []  # opening reads no image (sizes come from PNG headers)
    (copy / "left_shoulder_depth" / "10.png").unlink()  # deleted after opening: noticed only at frame 10
    it: Iterator[SyncedFrame] = src.frames
    next(it)
    assert len(calls) == 8  # one frame: rgb + depth of 4 cameras
    for _ in range(9):
        next(it)
    assert len(calls) == 80
    with pytest.raises(IngestError, match=r"left_shoulder_depth/10\.png: missing depth PNG"):
        next(it)


def test_numpy1_protocol2_pickle_is_read(copy: Path, monkeypatch: pytest.MonkeyPatch, source: SourceEpisode) -> None:
    rewrite_demo(copy, lambda attrs: None, monkeypatch, protocol=2)
    data = (copy / "low_dim_obs.pkl").read_bytes()
    assert b"cnumpy._core.multiarray\n_reconstruct\n" in data or b"cnumpy.core.multiarray\n_reconstruct\n" in data
    (copy / "low_dim_obs.pkl").write_bytes(data.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n"))
    src = open_rlbench_episode(copy)
    assert src.frame_count == source.frame_count
    np.testing.assert_array_equal(src.cameras[1].T_base_cam, source.cameras[1].T_base_cam)
    f = next(src.frames)
    assert f.joint_pos is not None and f.joint_pos.dtype == np.float64


# --- bad input -------------------------------------------------------------------------------------------------


def test_missing_low_dim_obs(copy: Path) -> None:
    (copy / "low_dim_obs.pkl").unlink()
    with pytest.raises(IngestError, match=r"missing low_dim_obs\.pkl"):
        open_rlbench_episode(copy)


def test_png_count_mismatch(copy: Path) -> None:
    (copy / "right_shoulder_rgb" / "60.png").unlink()
    with pytest.raises(IngestError, match=r"right_shoulder_rgb: expected 61 PNGs .* found 60"):
        open_rlbench_episode(copy)


def test_missing_numbered_png(copy: Path) -> None:
    (copy / "front_depth" / "7.png").rename(copy / "front_depth" / "61.png")
    with pytest.raises(IngestError, match=r"front_depth/7\.png: missing .*61\.png"):
        open_rlbench_episode(copy)


def test_image_size_not_matching_intrinsics(copy: Path) -> None:
    small = np.zeros((24, 32, 3), np.uint8)
    write_png(copy / "front_rgb" / "0.png", small)
    with pytest.raises(IngestError, match=r"front_rgb/0\.png: image is 32x24.*misc\.front_camera_intrinsics"):
        open_rlbench_episode(copy)


def test_depth_size_not_matching_rgb(copy: Path) -> None:
    write_png(copy / "front_depth" / "3.png", np.zeros((24, 32, 3), np.uint8))
    it = open_rlbench_episode(copy).frames
    for _ in range(3):
        next(it)
    with pytest.raises(IngestError, match=r"front_depth/3\.png: expected a 64x48 depth image .* found 32x24"):
        next(it)


def test_positive_focal_intrinsics_refused(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def positive(attrs: list[dict[str, Any]]) -> None:
        for a in attrs:
            a["misc"]["wrist_camera_intrinsics"] = np.abs(a["misc"]["wrist_camera_intrinsics"])

    rewrite_demo(copy, positive, monkeypatch)
    with pytest.raises(IngestError, match=r"low_dim_obs\.pkl: misc\.wrist_camera_intrinsics: .*negative focal"):
        open_rlbench_episode(copy)


def test_extrinsics_not_a_rotation_refused(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def scaled(attrs: list[dict[str, Any]]) -> None:
        E = attrs[7]["misc"]["left_shoulder_camera_extrinsics"].copy()
        E[:3, :3] *= 1.1
        attrs[7]["misc"]["left_shoulder_camera_extrinsics"] = E

    rewrite_demo(copy, scaled, monkeypatch)
    with pytest.raises(IngestError, match=r"low_dim_obs\.pkl: observation 7: misc\.left_shoulder_camera_extrinsics"):
        open_rlbench_episode(copy)


def test_missing_camera_parameters_refused(copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rewrite_demo(copy, lambda attrs: attrs[2]["misc"].pop("front_camera_far"), monkeypatch)
    with pytest.raises(IngestError, match=r"low_dim_obs\.pkl: observation 2: missing misc\.front_camera_far"):
        open_rlbench_episode(copy)


def test_truncated_pickle_refused(copy: Path) -> None:
    data = (copy / "low_dim_obs.pkl").read_bytes()
    (copy / "low_dim_obs.pkl").write_bytes(data[: len(data) // 2])
    with pytest.raises(IngestError, match=r"low_dim_obs\.pkl: not a readable pickle"):
        open_rlbench_episode(copy)


class SystemPayload:
    def __init__(self, sentinel: Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.sentinel}",))


class PopenPayload:
    def __init__(self, sentinel: Path) -> None:
        self.sentinel = sentinel

    def __reduce__(self) -> tuple[Any, ...]:
        return (subprocess.Popen, (["touch", str(self.sentinel)],))


def test_payload_is_live_with_plain_pickle(tmp_path: Path) -> None:
    """Control: the payload used below really runs code under an ordinary unpickler."""
    sentinel = tmp_path / "pwned"
    pickle.loads(pickle.dumps(SystemPayload(sentinel)))
    assert sentinel.exists()


def test_malicious_low_dim_obs_refused(copy: Path, tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned"
    (copy / "low_dim_obs.pkl").write_bytes(pickle.dumps(SystemPayload(sentinel)))
    module = os.system.__module__  # posix (or nt)
    with pytest.raises(IngestError, match=rf"low_dim_obs\.pkl: refusing .*global {module}\.system.*executes code"):
        open_rlbench_episode(copy)
    assert not sentinel.exists()


def test_payload_nested_in_an_observation_refused(copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sentinel = tmp_path / "pwned"

    def inject(attrs: list[dict[str, Any]]) -> None:
        attrs[5]["misc"]["front_camera_near"] = PopenPayload(sentinel)

    rewrite_demo(copy, inject, monkeypatch)
    with pytest.raises(IngestError, match=r"low_dim_obs\.pkl: refusing .*global subprocess\.Popen"):
        open_rlbench_episode(copy)
    assert not sentinel.exists()


def test_malicious_descriptions_and_variation_refused(copy: Path, tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned"
    (copy / "variation_descriptions.pkl").write_bytes(pickle.dumps(["pick it", SystemPayload(sentinel)]))
    with pytest.raises(IngestError, match=r"variation_descriptions\.pkl: refusing .*system"):
        open_rlbench_episode(copy)
    (copy / "variation_descriptions.pkl").write_bytes(pickle.dumps(["pick it"]))
    (copy / "variation_number.pkl").write_bytes(pickle.dumps(PopenPayload(sentinel)))
    with pytest.raises(IngestError, match=r"variation_number\.pkl: refusing .*subprocess\.Popen"):
        open_rlbench_episode(copy)
    assert not sentinel.exists()


def test_restricted_unpickler_allow_list(tmp_path: Path) -> None:
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps({"a": np.arange(3), "s": {1, 2}, "f": np.float32(2.5)}))
    data = load_pickle(path)
    np.testing.assert_array_equal(data["a"], [0, 1, 2])
    assert data["s"] == {1, 2} and data["f"] == np.float32(2.5)
    with pytest.raises(IngestError, match=r"x\.pkl: refusing .*global numpy"):
        load_pickle(path, allowed={})
    for obj in (getattr, eval, np.load, Path("/tmp")):
        path.write_bytes(pickle.dumps(obj))
        with pytest.raises(IngestError, match="refusing"):
            load_pickle(path)
    with pytest.raises(IngestError, match="file not found"):
        load_pickle(tmp_path / "missing.pkl")
    path.write_bytes(pickle.dumps(HugeBytes()))  # an allowed builtin asked to allocate a terabyte
    with pytest.raises(IngestError, match=r"x\.pkl: not a readable pickle .*only str or bytes"):
        load_pickle(path)
    path.write_bytes(pickle.dumps([b"", b"ab"], protocol=2))  # bytes via __builtin__/_codecs
    assert load_pickle(path) == [b"", b"ab"]
    for container in (bytearray(b"cd"), {1, 2}, range(3)):  # no container constructor (issue 17: bounded work)
        path.write_bytes(pickle.dumps(container, protocol=2))
        with pytest.raises(IngestError, match="refusing to unpickle global builtins"):
            load_pickle(path)


class HugeBytes:
    def __reduce__(self) -> tuple[Any, ...]:
        return (bytes, (10**12,))


def test_variation_number_mismatch_warns(copy: Path) -> None:
    (copy / "variation_number.pkl").write_bytes(pickle.dumps(3))
    src = open_rlbench_episode(copy)
    assert len(src.warnings) == 1 and "holds variation 3, but the folder is variation4" in src.warnings[0]
    assert src.episode_id == f"{TASK}_var4_ep12"


def test_unpickled_classes_are_plain(written: Path) -> None:
    demo = load_pickle(written / "low_dim_obs.pkl")
    assert type(demo) is RLBenchDemo and len(demo) == 61
    assert all(type(o) is RLBenchObservation for o in demo.observations)
    assert demo.random_seed[0] == "MT19937"
    assert load_pickle(written / "variation_number.pkl") == 4
    assert isinstance(load_pickle(written / "variation_descriptions.pkl", allowed={}), list)
    assert "rlbench" not in sys.modules
    assert rl.RLBENCH_CAMERAS == writer.RLBENCH_CAMERAS


# --- malformed variation_descriptions.pkl: a warning, and the caller's instruction wins (issue 16) ---------------


def _write_descriptions(ep: Path, value: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    with monkeypatch.context() as m:
        stand_in_modules(m)
        (ep / "variation_descriptions.pkl").write_bytes(pickle.dumps(value, protocol=4))


@pytest.mark.parametrize(
    ("value", "found", "instruction"),
    [
        # RLBench's own test fixture (tests/unit/assets/tasks/reach_target/...) pickles an Observation here
        (lambda: writer.Observation(gripper_open=1.0, joint_positions=np.zeros(7)), "found an rlbench Observation",
         ""),
        (lambda: [], "no variation descriptions", ""),
        (lambda: ["", "  "], "no variation descriptions", ""),
        (lambda: [3, np.float32(2.0)], r"2 are not str \(a float32, a int\)", ""),
        (lambda: [7, "reach the red target"], r"1 are not str \(a int\); using the first str", "reach the red target"),
        (lambda: {"text": "x"}, "expected a list of str .* found a dict", ""),
        (lambda: b"not a pickle at all", "not a readable pickle", ""),
    ],
)
def test_malformed_descriptions_warn(copy: Path, monkeypatch: pytest.MonkeyPatch, value: Callable[[], Any],
                                     found: str, instruction: str) -> None:
    v = value()
    if isinstance(v, bytes):
        (copy / "variation_descriptions.pkl").write_bytes(v)
    else:
        _write_descriptions(copy, v, monkeypatch)
    src = open_rlbench_episode(copy)  # fatal before issue 16
    assert src.instruction == instruction
    warning = next(w for w in src.warnings if "variation_descriptions.pkl" in w)
    assert str(copy / "variation_descriptions.pkl") in warning
    assert re.search(found, warning), warning
    assert src.frame_count == len(list(src.frames))  # the recording itself is read


def test_instruction_wins_over_the_file(copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.ingest.run import IngestConfig, run_ingest

    _write_descriptions(copy, writer.Observation(misc={}), monkeypatch)
    src = open_rlbench_episode(copy, instruction="put the block in the bowl")
    assert src.instruction == "put the block in the bowl"
    assert not [w for w in src.warnings if "variation_descriptions" in w]  # not even read
    _write_descriptions(copy, ["the recorded text"], monkeypatch)
    assert open_rlbench_episode(copy, instruction="mine").instruction == "mine"
    # through ingest, as `dynarend ingest --instruction` does it, with the Observation fixture in place
    _write_descriptions(copy, writer.Observation(misc={}), monkeypatch)
    report = run_ingest(IngestConfig(instruction="put the block in the bowl"), [copy], tmp_path / "ds")
    ep = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    assert ep.manifest.instruction == "put the block in the bowl"
    report = run_ingest(IngestConfig(), [copy], tmp_path / "ds2")
    assert EpisodeReader(tmp_path / "ds2" / "episodes" / report.episodes[0].id).manifest.instruction == ""
    assert any("found an rlbench Observation" in w for w in report.warnings)


def test_malicious_descriptions_stay_fatal_without_instruction(copy: Path, tmp_path: Path) -> None:
    sentinel = tmp_path / "pwned"
    (copy / "variation_descriptions.pkl").write_bytes(pickle.dumps([SystemPayload(sentinel)]))
    with pytest.raises(IngestError, match=r"variation_descriptions\.pkl: refusing .*system"):
        open_rlbench_episode(copy)
    assert open_rlbench_episode(copy, instruction="x").instruction == "x"  # never unpickled
    assert not sentinel.exists()
