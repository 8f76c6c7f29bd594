"""EpisodeWriter: what is added is what EpisodeReader reads back; atomic; clear errors on bad frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dynarend_data import CameraSpec, EpisodeWriter, RobotSpec
from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.errors import IngestError
from dynarend_data.formats import DatasetManifest
from dynarend_data.geometry.se3 import look_at, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from dynarend_data.ingest.episode_writer import resample, resample_pose7, rotvec_to_quat_xyzw

W, H = 32, 24
K = [[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]
JOINTS = ("j1", "j2", "j3")


def _cams() -> list[CameraSpec]:
    return [
        CameraSpec(name="front", width=W, height=H, K=K, T_base_cam=look_at([1.0, 0, 1.2], [0.2, 0, 0.8])),
        CameraSpec(name="wrist", width=W, height=H, K=np.array(K), depth_scale=0.0002),  # moving, TUM-like units
    ]


def _frame(i: int, rng: np.random.Generator) -> dict:
    rgb = {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in ("front", "wrist")}
    front = rng.uniform(0.3, 2.0, (H, W)).astype(np.float32)
    front[0, :5] = 0.0
    front[1, 0] = np.nan
    wrist = rng.integers(0, 10000, (H, W)).astype(np.uint16)  # units of 0.2 mm
    T = look_at([0.5 + 0.01 * i, 0.1, 1.0], [0.3, 0, 0.7])
    q = matrix_to_quat_xyzw(quat_xyzw_to_matrix(rng.normal(size=4)))
    return dict(
        t_ns=1_000_000_000 + i * 33_333_333,
        rgb=rgb,
        depth={"front": front, "wrist": wrist},
        state={"ee_pose": np.concatenate([rng.normal(size=3), q]), "gripper_open": [True, False, None][i % 3],
               "joint_pos": rng.normal(size=3), "joint_vel": rng.normal(size=3) if i % 2 else None},
        T_base_cam={"wrist": T},
    )


def test_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [_frame(i, rng) for i in range(5)]
    ds = tmp_path / "ds"
    with EpisodeWriter(ds, "ep0", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS, base_frame="base_link"),
                       instruction="stack the cups") as w:
        for f in frames:
            w.add_frame(**f)
        assert not ds.exists()  # nothing visible before close
    assert not list(tmp_path.glob(".*"))  # spool removed
    manifest = DatasetManifest.load(ds / "dataset.json")
    assert [e.id for e in manifest.episodes] == ["ep0"] and manifest.cameras == ["front", "wrist"]
    assert "ingest" in manifest.stages
    r = EpisodeReader(ds / "episodes" / "ep0")
    assert r.frame_count == 5 and r.manifest.instruction == "stack the cups"
    assert r.manifest.robot.base_frame == "base_link" and r.manifest.robot.joint_names == list(JOINTS)
    assert r.manifest.frame_rate_hz == pytest.approx(30.0, rel=1e-6)
    st = r.state()
    for i, f in enumerate(frames):
        got = r.frame(i)
        assert got.t_ns == f["t_ns"]
        for c in ("front", "wrist"):
            assert np.array_equal(got.rgb[c], f["rgb"][c])  # exact
        front = np.nan_to_num(f["depth"]["front"], nan=0.0)
        assert np.max(np.abs(got.depth_m["front"] - front)) <= 0.0005 + 1e-6  # half a mm unit
        wrist_m = f["depth"]["wrist"] * 0.0002
        assert np.max(np.abs(got.depth_m["wrist"] - wrist_m)) <= 0.0005 + 1e-6
        assert np.max(np.abs(r.T_base_cam("wrist", i) - f["T_base_cam"]["wrist"])) < 1e-6
        assert np.max(np.abs(st["ee_pose"][i] - f["state"]["ee_pose"])) < 1e-6
        assert got.gripper_open is f["state"]["gripper_open"]
        assert np.max(np.abs(got.joint_pos - f["state"]["joint_pos"])) < 1e-12
        if f["state"]["joint_vel"] is None:
            assert got.joint_vel is None
        else:
            assert np.max(np.abs(got.joint_vel - f["state"]["joint_vel"])) < 1e-12
    assert np.max(np.abs(r.T_base_cam("front", 0) - np.array(_cams()[0].T_base_cam))) < 1e-12
    assert r.frame(1).depth_m["front"][1, 0] == 0.0  # NaN = no measurement


def test_second_episode_joins_the_dataset(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ds = tmp_path / "ds"
    for eid in ("b", "a"):
        with EpisodeWriter(ds, eid, cameras=_cams(), robot=RobotSpec(joint_names=JOINTS)) as w:
            for i in range(2):
                w.add_frame(**_frame(i, rng))
    assert [e.id for e in DatasetManifest.load(ds / "dataset.json").episodes] == ["a", "b"]
    assert [p.name for p in list_episodes(ds)] == ["a", "b"]
    with pytest.raises(IngestError, match=r"episodes/a exists \(pass overwrite=True"):
        EpisodeWriter(ds, "a", cameras=_cams())


def test_exception_inside_with_leaves_nothing(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    ds = tmp_path / "ds"
    with EpisodeWriter(ds, "first", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS)) as w:
        w.add_frame(**_frame(0, rng))
        w.add_frame(**_frame(1, rng))
    before = (ds / "dataset.json").read_bytes()
    with pytest.raises(RuntimeError, match="camera unplugged"), \
            EpisodeWriter(ds, "second", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS)) as w:
        w.add_frame(**_frame(0, rng))
        w.add_frame(**_frame(1, rng))
        raise RuntimeError("camera unplugged")
    assert (ds / "dataset.json").read_bytes() == before
    assert sorted(p.name for p in (ds / "episodes").iterdir()) == ["first"]
    assert not list(tmp_path.glob(".*"))
    # a fresh dataset that fails is not created at all
    with pytest.raises(RuntimeError), \
            EpisodeWriter(tmp_path / "new", "x", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS)) as w:
        w.add_frame(**_frame(0, rng))
        raise RuntimeError("stop")
    assert not (tmp_path / "new").exists()
    # a failure inside close (here: one frame and no rate) leaves nothing either
    w = EpisodeWriter(tmp_path / "new", "x", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS))
    w.add_frame(**_frame(0, rng))
    with pytest.raises(IngestError, match="one frame has no frame rate: pass frame_rate_hz"):
        w.close()
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob(".*"))


def test_one_frame_episode_with_a_rate(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    with EpisodeWriter(tmp_path / "ds", "one", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS),
                       frame_rate_hz=15.0) as w:
        w.add_frame(**_frame(0, rng))
    r = EpisodeReader(tmp_path / "ds" / "episodes" / "one")
    assert r.frame_count == 1 and r.manifest.frame_rate_hz == 15.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f["rgb"].update(front=f["rgb"]["front"][:, :, 0]),
         r"frame 1: camera 'front': rgb: expected shape \(24, 32, 3\) \(H, W, RGB\), found \(24, 32\)"),
        (lambda f: f["rgb"].update(front=f["rgb"]["front"].astype(np.float32)),
         r"frame 1: camera 'front': rgb: expected dtype uint8, found float32"),
        (lambda f: f["rgb"].pop("wrist"), r"frame 1: camera 'wrist': expected a rgb image, found none"),
        (lambda f: f["rgb"].update(side=f["rgb"]["front"]), r"frame 1: rgb for unknown camera\(s\) \['side'\]"),
        (lambda f: f["depth"].update(front=f["depth"]["front"][:10]),
         r"frame 1: camera 'front': depth: expected shape \(24, 32\), found \(10, 32\)"),
        (lambda f: f["depth"].update(front=-f["depth"]["front"]),
         r"frame 1: camera 'front': depth: expected metres >= 0 .* negative pixels"),
        (lambda f: f["depth"].update(front=f["depth"]["front"].astype(np.complex64)),
         r"camera 'front': depth: expected float metres or uint16 .* found dtype complex64"),
        (lambda f: f.update(t_ns=f["t_ns"] - 100_000_000),
         r"frame 1: t_ns: expected times increasing, found 933333333 after 1000000000 at frame 0"),
        (lambda f: f.update(t_ns=1.5), r"frame 1: t_ns: expected integer nanoseconds, found float"),
        (lambda f: f["state"].update(ee_pose=np.full(7, np.nan)), r"frame 1: state\['ee_pose'\]: expected finite"),
        (lambda f: f["state"].update(ee_pose=np.array([0, 0, 0, 0.1, 0.2, 0.3, 0.0])),
         r"state\['ee_pose'\]: expected a unit quaternion xyzw .* norm 0\.374"),
        (lambda f: f["state"].update(ee_pose=np.zeros(6)), r"state\['ee_pose'\]: expected shape \(7,\)"),
        (lambda f: f["state"].update(joint_pos=np.zeros(7)),
         r"state\['joint_pos'\]: expected shape \(3,\) for joints \['j1', 'j2', 'j3'\], found \(7,\)"),
        (lambda f: f["state"].pop("joint_pos"), r"state\['joint_pos'\]: expected 3 values \(j1, j2, j3\)"),
        (lambda f: f["state"].update(gripper_open=0.7), r"state\['gripper_open'\]: expected True, False or None"),
        (lambda f: f["state"].update(gripper=1), r"state: unknown key\(s\) \['gripper'\]"),
        (lambda f: f.update(T_base_cam={}), r"camera 'wrist' moves: expected its T_base_cam \(4, 4\), found none"),
        (lambda f: f["T_base_cam"].update(front=np.eye(4)), r"T_base_cam for camera\(s\) \['front'\], which are not"),
        (lambda f: f["T_base_cam"].update(wrist=np.diag([1.0, 2.0, 1.0, 1.0])),
         r"frame 1: camera 'wrist': T_base_cam rotation: expected a rotation matrix"),
        (lambda f: f["T_base_cam"]["wrist"].__setitem__((0, 3), np.inf),
         r"frame 1: camera 'wrist': T_base_cam: .*finite"),
    ],
)
def test_bad_frames_are_refused_by_name(tmp_path: Path, change, message: str) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(4)
    w = EpisodeWriter(tmp_path / "ds", "ep", cameras=_cams(), robot=RobotSpec(joint_names=JOINTS))
    w.add_frame(**_frame(0, rng))
    bad = _frame(1, rng)
    change(bad)
    with pytest.raises(IngestError, match=message):
        w.add_frame(**bad)
    w.add_frame(**_frame(1, rng))  # the writer is still usable; the bad frame was not added
    assert len(w) == 2
    w.close()
    assert EpisodeReader(tmp_path / "ds" / "episodes" / "ep").frame_count == 2


def test_bad_specs_and_arguments(tmp_path: Path) -> None:
    with pytest.raises(IngestError, match=r"camera 'front': .*K: expected an upper-triangular"):
        CameraSpec(name="front", width=W, height=H, K=[[30, 0, 16], [1, 30, 12], [0, 0, 1]])
    with pytest.raises(IngestError, match=r"camera 'front': .*T_base_cam rotation: expected a rotation matrix"):
        CameraSpec(name="front", width=W, height=H, K=K, T_base_cam=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(IngestError, match=r"camera 'a/b': .*name"):
        CameraSpec(name="a/b", width=W, height=H, K=K)
    with pytest.raises(IngestError, match=r"robot: .*expected unique joint names"):
        RobotSpec(joint_names=("a", "a"))
    with pytest.raises(IngestError, match=r"episode_id: expected a plain folder name"):
        EpisodeWriter(tmp_path / "ds", "../x", cameras=_cams())
    with pytest.raises(IngestError, match=r"expected unique camera names"):
        EpisodeWriter(tmp_path / "ds", "x", cameras=_cams() + _cams()[:1])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "dataset.json").write_text(json.dumps({"format": "something.else", "format_version": 1}))
    with pytest.raises(IngestError, match=r"bad/dataset.json: cannot add an episode to it: .*format"):
        EpisodeWriter(tmp_path / "bad", "x", cameras=_cams())
    w = EpisodeWriter(tmp_path / "ds", "x", cameras=_cams())
    with pytest.raises(IngestError, match=r"expected at least one frame, found none"):
        w.close()
    with pytest.raises(IngestError, match=r"add_frame after abort\(\)"):
        w.add_frame(**_frame(0, np.random.default_rng(0)))


def test_rotvec_and_resampling() -> None:
    # UR rotation vectors: pi/2 about z, a tiny angle, pi about x
    q = rotvec_to_quat_xyzw([[0, 0, np.pi / 2], [1e-10, 0, 0], [np.pi, 0, 0]])
    assert np.allclose(q[0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], atol=1e-12)
    assert np.allclose(q[1], [5e-11, 0, 0, 1], atol=1e-15)
    assert np.allclose(q[2], [1, 0, 0, 0], atol=1e-12)
    t_src = np.arange(0, 1_000_000_001, 10_000_000)  # 100 Hz, 1 s
    v = np.stack([np.sin(t_src / 1e9), t_src / 1e9], 1)
    t_dst = np.arange(0, 1_000_000_000, 33_333_333)  # 30 Hz
    lin = resample(t_src, v, t_dst)
    assert np.max(np.abs(lin[:, 1] - t_dst / 1e9)) < 1e-12  # exact on a linear signal
    assert np.max(np.abs(lin[:, 0] - np.sin(t_dst / 1e9))) < 2e-5  # (10 ms)^2 / 8 curvature error
    near = resample(t_src, v, t_dst, "nearest")
    assert np.max(np.abs(near[:, 1] - t_dst / 1e9)) <= 0.005 + 1e-12  # half a 10 ms period
    flags = resample(t_src, t_src > 500_000_000, t_dst, "nearest")
    assert flags.dtype == bool and flags.sum() == np.count_nonzero(t_dst > 505_000_000)
    p7 = np.zeros((len(t_src), 7))
    p7[:, 0] = t_src / 1e9
    p7[:, 3:] = rotvec_to_quat_xyzw(np.stack([np.zeros_like(p7[:, 0]), 0 * p7[:, 0], t_src / 1e9], 1))
    out = resample_pose7(t_src, p7, t_dst)
    assert np.max(np.abs(out[:, 0] - t_dst / 1e9)) < 1e-12
    assert np.max(np.abs(out[:, 3:] - rotvec_to_quat_xyzw(np.stack([0 * t_dst, 0 * t_dst, t_dst / 1e9], 1)))) < 1e-9
    with pytest.raises(IngestError, match=r"target time 1100000000 ns \(target 1\) is outside the source's span"):
        resample(t_src, v, [0, 1_100_000_000])
    with pytest.raises(IngestError, match=r"expected increasing source times"):
        resample([0, 0, 1], np.zeros(3), [0])


@pytest.fixture(scope="module")
def synthetic_frames():  # type: ignore[no-untyped-def]
    """A rendered synthetic episode (64x48, a fixed and a wrist camera at 10 Hz, 2 s) and its robot at 10 Hz."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    ep = generate_episode(SynthConfig(seed=5, duration_s=2.0, width=64, height=48, num_cameras=1, wrist_camera=True,
                                      camera_rate_hz=10, robot_rate_hz=100))
    frames = list(ep.camera_frames(workers=1))
    return ep, {c.name: [f for f in frames if f.camera == c.name] for c in ep.cameras}


@pytest.mark.parametrize(("variant", "keep"), [("camera_only", [0, 5, 10, 15, 20]), ("one_frame_gripperless", [12])])
def test_writer_output_runs_every_stage(synthetic_frames, tmp_path: Path, variant: str,  # type: ignore[no-untyped-def]
                                        keep: list[int]) -> None:
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.dataset.layout import GRIPPER_UNKNOWN
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.reader import RecordsDataset
    from dynarend_data.validate.run import validate

    ep, frames = synthetic_frames
    cams = [CameraSpec.from_intrinsics(c.name, c.intrinsics, c.T_base_cam) for c in ep.cameras]
    camera_only = variant == "camera_only"
    robot = None if camera_only else RobotSpec(joint_names=ep.robot.joint_names, base_frame="panda_link0")
    ds = tmp_path / "ds"
    with EpisodeWriter(ds, variant, cameras=cams, robot=robot, frame_rate_hz=None if camera_only else 10.0) as w:
        for i in keep:
            row = i * 10  # the robot sample at the camera frame's time
            state = None if camera_only else {"joint_pos": ep.robot.joint_pos[row], "ee_pose": ep.robot.ee_pose[row]}
            w.add_frame(frames["front"][i].t_ns, rgb={c: frames[c][i].rgb for c in frames},
                        depth={c: frames[c][i].depth_m for c in frames},
                        T_base_cam={"wrist": frames["wrist"][i].T_base_cam}, state=state)
    r = EpisodeReader(ds / "episodes" / variant)
    st = r.state()
    assert r.frame_count == len(keep) and (st["gripper_open"] == GRIPPER_UNKNOWN).all()
    assert r.manifest.frame_rate_hz == pytest.approx(2.0 if camera_only else 10.0)  # 0.5 s apart, or as given
    assert r.manifest.robot.base_frame == ("base" if camera_only else "panda_link0")
    assert np.isnan(st["ee_pose"]).all() == camera_only
    kf = run_keyframes(KeyframeConfig(), ds).episodes[0].keyframes
    assert kf[-1] == len(keep) - 1 and (len(kf) == 1) == (not camera_only)
    aug = run_augment(AugmentConfig(trajectories=1, frames=2, resolution=32, seed=1), ds)
    assert aug.keyframes == len(kf)
    report = build_records(RecordsConfig(resolution=32, max_points=1500, generated_views=1, shard_size=400_000), ds,
                           tmp_path / "rec")
    assert report.skipped == [] and report.samples == len(keep)
    samples = list(RecordsDataset(tmp_path / "rec", decode="numpy"))
    assert [s["meta"]["has_action"] for s in samples] == [not camera_only] * len(keep)
    if not camera_only:
        assert np.max(np.abs(samples[0]["action.position"] - ep.robot.ee_pose[120, :3])) < 1e-6
    assert validate(tmp_path / "rec").ok and validate(ds).ok


def test_file_readers(tmp_path: Path) -> None:
    import cv2

    from dynarend_data.ingest.episode_writer import read_image, read_intrinsics, read_tum_poses

    rgb = np.random.default_rng(6).integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[:, :, ::-1])
    assert np.array_equal(read_image(tmp_path / "c.png"), rgb)  # RGB, not BGR
    mm = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 30
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    assert np.array_equal(read_image(tmp_path / "d.png", depth=True), mm)
    cv2.imwrite(str(tmp_path / "d8.png"), (mm // 256).astype(np.uint8))
    with pytest.raises(IngestError, match=r"d8.png: depth: expected a single-channel uint16 .* found 1 channel\(s\) "
                                          r"of uint8"):
        read_image(tmp_path / "d8.png", depth=True)
    with pytest.raises(IngestError, match=r"nope.png: expected a readable image file, found nothing"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "cam.yaml").write_text("width: 32\nheight: 24\nK: [30, 0, 16, 0, 30, 12, 0, 0, 1]\n")
    k = read_intrinsics(tmp_path / "cam.yaml")
    assert (k.width, k.height, k.fx, k.cx) == (32, 24, 30.0, 16.0)
    np.savetxt(tmp_path / "T_base_cam.txt", np.eye(4))
    with pytest.raises(IngestError, match=r"T_base_cam.txt: expected the intrinsics of one camera, found 0"):
        read_intrinsics(tmp_path / "T_base_cam.txt")
    (tmp_path / "poses.txt").write_text("# TUM\n1305031102.175304 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"
                                        "1305031102.211214 1 2 3 0 0 0 1  # comment\n")
    t, T = read_tum_poses(tmp_path / "poses.txt")
    assert t.tolist() == [1305031102175304000, 1305031102211214000]  # exact, not float64-rounded
    assert np.allclose(T[0], [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], atol=1e-12)
    (tmp_path / "bad.txt").write_text("0.1 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n")
    with pytest.raises(IngestError, match=r"bad.txt:2: expected increasing timestamps, found 0.1 after 0.100000000"):
        read_tum_poses(tmp_path / "bad.txt")
    (tmp_path / "short.txt").write_text("0.1 1 2 3 0 0 1\n")
    with pytest.raises(IngestError, match=r"short.txt:1: expected 8 numbers"):
        read_tum_poses(tmp_path / "short.txt")
