import numpy as np
import pytest

from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.se3 import transform_points
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.ground_truth import GroundTruth, ground_truth_of, render_ground_truth
from dynarend_data.synthetic.scene import TABLE_TOP_Z

SMALL = dict(duration_s=4.0, width=96, height=72, camera_rate_hz=10.0, robot_rate_hz=50.0)


def test_deterministic_for_a_seed():
    a = generate_episode(SynthConfig(seed=3, **SMALL))
    b = generate_episode(SynthConfig(seed=3, **SMALL))
    c = generate_episode(SynthConfig(seed=4, **SMALL))
    fa, fb, fc = next(a.camera_frames()), next(b.camera_frames()), next(c.camera_frames())
    assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth_m, fb.depth_m)
    assert not np.array_equal(fa.rgb, fc.rgb)
    assert np.array_equal(a.robot.joint_pos, b.robot.joint_pos)
    assert a.meta.instruction == b.meta.instruction


def test_script_has_dwells_gripper_events_and_exact_zero_velocity():
    ep = generate_episode(SynthConfig(seed=1, duration_s=10.0, width=32, height=24))
    kinds = [e.kind for e in ep.meta.keyframe_events]
    assert kinds.count("stop") == 4 and kinds.count("gripper") == 2 and kinds[-1] == "end"
    r = ep.robot
    t = r.t_ns / 1e9
    speed = np.abs(r.joint_vel).max(axis=1)
    for seg in ep.script.segments:
        inside = (t > seg.t0 + 1e-6) & (t < seg.t1 - 1e-6)
        if seg.kind == "dwell":
            assert np.all(speed[inside] == 0.0)
        else:  # clearly moving (above PerAct's 0.1 threshold) from 0.15 s after the start to 0.15 s before the end
            core = (t > seg.t0 + 0.15) & (t < seg.t1 - 0.15)
            assert speed[core].min() > 0.1
    # joint velocities are the exact derivative of joint positions
    fd = np.gradient(r.joint_pos, t, axis=0)
    assert np.abs(fd[5:-5] - r.joint_vel[5:-5]).max() < 0.02
    # gripper closes once and opens once, at the recorded events
    changes = np.flatnonzero(np.diff(r.gripper_open.astype(int)))
    ev = [e.t_ns / 1e9 for e in ep.meta.keyframe_events if e.kind == "gripper"]
    assert len(changes) == 2 and np.allclose(t[changes + 1], ev, atol=1 / 100 + 1e-9)
    assert r.gripper_open[0] and not r.gripper_open[changes[0] + 1] and r.gripper_open[-1]


def test_pick_object_ends_on_the_place_target():
    ep = generate_episode(SynthConfig(seed=2, **SMALL))
    end = {o.prim.object_id: o.T_base_obj for o in ep.objects_at(int(SMALL["duration_s"] * 1e9))}
    place = ep.scene.place.T_base_obj[:3, 3]
    cube = end[ep.scene.pick_id][:3, 3]
    assert np.hypot(*(cube[:2] - place[:2])) < 0.005
    assert cube[2] == pytest.approx(place[2] + ep.scene.place.half_height + ep.scene.pick.size[0] / 2 + 0.002, abs=1e-6)


@pytest.mark.parametrize("distortion", [False, True])
def test_depth_back_projects_onto_the_table_plane(distortion):
    cfg = SynthConfig(seed=0, **SMALL, realism=RealismConfig(distortion=distortion))
    ep = generate_episode(cfg)
    fr = next(ep.camera_frames())
    cam = ep.cameras[0]
    K: CameraIntrinsics = cam.intrinsics
    assert K.is_distorted == distortion
    table = (fr.object_id == 2) & (fr.depth_m > 0)
    v, u = np.nonzero(table)
    pts_cam = K.unproject(np.stack([u, v], 1).astype(float), fr.depth_m[v, u].astype(float))
    pts = transform_points(cam.T_base_cam, pts_cam)
    assert table.sum() > 500
    assert np.abs(pts[:, 2] - TABLE_TOP_Z).max() < 2e-4  # float32 depth of ~1.5 m


def test_ground_truth_file_renders_recorded_frames_exactly(tmp_path):
    ep = generate_episode(SynthConfig(seed=5, **SMALL, wrist_camera=True))
    gt_path = ground_truth_of(ep).save(tmp_path / "gt.json")
    gt = GroundTruth.load(gt_path)
    assert [c.name for c in gt.cameras] == ["front", "left_shoulder", "wrist"]
    frames = list(ep.camera_frames())
    assert sum(len(c.frames) for c in gt.cameras) == len(frames)
    for fr in frames[::7]:
        cam = next(c for c in ep.cameras if c.name == fr.camera)
        out = render_ground_truth(gt, cam.intrinsics, fr.T_base_cam, fr.t_true_ns)
        assert np.array_equal(out.depth_m, fr.depth_m)  # float32, bit for bit
        assert np.array_equal(out.rgb, fr.rgb) and np.array_equal(out.object_id, fr.object_id)


def test_realism_options():
    real = RealismConfig(depth_noise_std_m=0.004, depth_hole_fraction=0.1, jitter_ms=3.0,
                         clock_offset_ms=(0.0, 40.0), drop_rate=0.2)
    ideal = generate_episode(SynthConfig(seed=9, **SMALL))
    noisy = generate_episode(SynthConfig(seed=9, **SMALL, realism=real))
    f0 = next(ideal.camera_frames())
    f1 = noisy._frame(0, 0, f0.t_true_ns, f0.t_ns)
    both = (f0.depth_m > 0) & (f1.depth_m > 0)
    err = (f1.depth_m - f0.depth_m)[both] / f0.depth_m[both] ** 2
    assert err.std() == pytest.approx(0.004, rel=0.15)
    holes = ((f0.depth_m > 0) & (f1.depth_m == 0)).sum() / (f0.depth_m > 0).sum()
    assert 0.06 < holes < 0.14
    n_nominal = int(SMALL["duration_s"] * SMALL["camera_rate_hz"]) + 1
    for ci, _cam in enumerate(noisy.cameras):
        slots = [s for s in noisy.frame_slots if s.camera_index == ci]
        assert 0.6 * n_nominal < len(slots) < n_nominal  # about 20% dropped
        assert slots[0].index == 0 and slots[-1].index == n_nominal - 1
        offset = np.array([s.t_ns - s.t_true_ns for s in slots])
        assert np.all(offset == int(real.clock_offset_ms[ci] * 1e6))
        jitter = np.array([s.t_true_ns - s.index * 1e8 for s in slots[1:-1]]) / 1e6
        assert 1.5 < jitter.std() < 4.5
    ts = [s.t_true_ns for s in noisy.frame_slots]
    assert ts == sorted(ts)


def test_config_validation():
    with pytest.raises(ValueError, match="robot_rate_hz"):
        SynthConfig(camera_rate_hz=60, robot_rate_hz=30)
    with pytest.raises(ValueError):
        SynthConfig(num_cameras=5)
