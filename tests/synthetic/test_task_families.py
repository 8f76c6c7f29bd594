"""Task families of the synthetic generator: keyframes found after ingest, instructions, layouts, goals reached."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.keyframes.heuristics import KeyframeConfig, detect_keyframes
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.ground_truth import GroundTruth, ground_truth_of
from dynarend_data.synthetic.run import synthesize
from dynarend_data.synthetic.tasks import OPEN_FRACTION, TASK_FAMILIES

SHORT = dict(duration_s=8.0, width=64, height=48, num_cameras=1, camera_rate_hz=15.0, robot_rate_hz=60.0)


def end_poses(cfg: SynthConfig) -> tuple[object, dict[int, np.ndarray]]:
    """The episode and every object's pose at its last instant (the truth: the rendered scene)."""
    ep = generate_episode(cfg)
    return ep, {o.prim.object_id: o.T_base_obj for o in ep.objects_at(round(cfg.duration_s * 1e9))}


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[SynthConfig]]:
    root = tmp_path_factory.mktemp("families")
    configs = [SynthConfig(seed=11, layout=f, episode_id=f"ep_{f}", **SHORT) for f in TASK_FAMILIES]  # type: ignore
    synthesize(configs, root / "rec", "ros1")
    run_ingest(IngestConfig(), [root / "rec"], root / "ds")
    return root, configs


def test_keyframe_recall_after_ingest(ingested):
    root, configs = ingested
    readers = {EpisodeReader(p).id: EpisodeReader(p) for p in list_episodes(root / "ds")}
    for cfg in configs:
        state = readers[cfg.name].state()
        found = detect_keyframes(state, KeyframeConfig(), episode=cfg.name).keyframes
        gt = GroundTruth.load(root / "rec" / "ground_truth" / f"{cfg.name}.json")
        truth = [min(int(np.searchsorted(state["t_ns"], k.t_ns)), len(state["t_ns"]) - 1) for k in gt.keyframes]
        kinds = [k.kind for k in gt.keyframes]
        stops = 4 if cfg.layout in ("pick_and_place", "stack") else 3
        assert kinds.count("stop") == stops and kinds.count("gripper") == 2 and kinds[-1] == "end"
        recall = np.mean([np.abs(found - k).min() <= 1 for k in truth])
        precision = np.mean([np.abs(np.asarray(truth) - k).min() <= 1 for k in found])
        assert recall >= 0.9 and precision >= 0.9, (cfg.layout, found.tolist(), truth)  # measured: 1.0 and 1.0
        assert len(found) == len(truth), (cfg.layout, found.tolist(), truth)
        assert gt.goal is not None and gt.goal.task == cfg.layout


def test_instruction_names_the_objects_present():
    for family, words in [("pick_and_place", ("put the", "cube", "pad")), ("stack", ("stack the", "block", "block")),
                          ("push", ("push the", "puck", "target")), ("open_box", ("slide open the", "lid", "box"))]:
        for seed in range(3):
            ep = generate_episode(SynthConfig(seed=seed, layout=family, **SHORT))  # type: ignore[arg-type]
            text = ep.meta.instruction
            names = [ep.scene.pick.name.replace("_", " "), ep.scene.place.name.replace("_", " ")]
            assert all(n in text for n in names) and all(w in text for w in words), (family, text)
            assert names[0].split()[0] != names[1].split()[0] or family == "open_box"  # colours tell them apart
            present = {o.name.replace("_", " ") for o in ep.scene.objects}
            assert set(names) <= present


@pytest.mark.parametrize("family", TASK_FAMILIES)
def test_layouts_differ_across_seeds(family):
    moved = [generate_episode(SynthConfig(seed=s, layout=family, **SHORT)).scene.pick for s in range(5)]
    xy = np.array([p.T_base_obj[:2, 3] for p in moved])
    gaps = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))[np.triu_indices(5, 1)]
    assert gaps.min() > 0.005  # no two seeds put the moved object within 5 mm
    assert len({p.size for p in moved}) == 5 and len({p.color for p in moved}) >= 3


def test_pick_and_place_keeps_its_instruction_and_script():
    ep = generate_episode(SynthConfig(seed=2, **SHORT))
    assert ep.meta.instruction.startswith("put the ") and ep.scene.pick.name.endswith("_cube")
    assert [e.kind for e in ep.meta.keyframe_events].count("stop") == 4


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_goal_reached_stack(seed):
    cfg = SynthConfig(seed=seed, layout="stack", **SHORT)
    ep, end = end_poses(cfg)
    top, base = ep.scene.pick, ep.scene.place
    p_top, p_base = end[top.object_id][:3, 3], end[base.object_id][:3, 3]
    assert np.hypot(*(p_top[:2] - p_base[:2])) < 0.01  # on the other block within 1 cm
    assert p_top[2] - p_base[2] == pytest.approx(base.size[2] / 2 + top.size[2] / 2 + 0.002, abs=1e-6)
    # released square to the base: yaw difference a multiple of 90 degrees
    yaw = [np.arctan2(end[i][1, 0], end[i][0, 0]) for i in (top.object_id, base.object_id)]
    assert abs(((yaw[0] - yaw[1]) + np.pi / 4) % (np.pi / 2) - np.pi / 4) < 1e-6
    assert np.linalg.norm(p_top[:2] - top.T_base_obj[:2, 3]) > 0.05  # it did move


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_goal_reached_push(seed):
    cfg = SynthConfig(seed=seed, layout="push", **SHORT)
    ep, end = end_poses(cfg)
    puck, target = ep.scene.pick, ep.scene.place
    p = end[puck.object_id][:3, 3]
    assert np.hypot(*(p[:2] - target.T_base_obj[:2, 3])) < 0.01  # on the target within 1 cm
    assert p[2] == pytest.approx(puck.T_base_obj[2, 3], abs=1e-9)  # slid on the table, never lifted
    assert np.allclose(end[puck.object_id][:3, :3], puck.T_base_obj[:3, :3])
    assert np.hypot(*(p[:2] - puck.T_base_obj[:2, 3])) >= 0.12
    # the puck's path never leaves the table plane and it moves only while the gripper is closed
    s = ep.script
    for t in np.linspace(0.0, cfg.duration_s, 41):
        q = {o.prim.object_id: o.T_base_obj for o in ep.objects_at(round(t * 1e9))}[puck.object_id][:3, 3]
        assert q[2] == pytest.approx(puck.T_base_obj[2, 3], abs=1e-9)
        if t < s.t_close:
            assert np.allclose(q, puck.T_base_obj[:3, 3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_goal_reached_open_box(seed):
    cfg = SynthConfig(seed=seed, layout="open_box", **SHORT)
    ep, end = end_poses(cfg)
    lid, box = ep.scene.pick, ep.scene.place
    (handle_id,) = set(ep.scene.moving_ids) - {lid.object_id}
    u = box.T_base_obj[:3, 0]  # the slide axis: the box's x axis
    moved = end[lid.object_id][:3, 3] - lid.T_base_obj[:3, 3]
    assert moved @ u == pytest.approx(OPEN_FRACTION * box.size[0], abs=1e-6)  # slid 0.6 of the box's length
    assert np.linalg.norm(moved - (moved @ u) * u) < 1e-6  # along the axis only, at the same height
    handle = ep.scene.by_id(handle_id)
    assert np.allclose(end[handle_id][:3, 3] - handle.T_base_obj[:3, 3], moved)  # the handle moves with the lid
    assert np.allclose(end[box.object_id], box.T_base_obj)  # the box stays
    goal = ground_truth_of(ep).goal
    assert goal is not None and goal.moved_object_ids == [lid.object_id, handle_id]
    assert np.allclose(goal.T_base_obj_final, end[lid.object_id])  # the ground-truth file says the same


def test_cli_task_option_writes_the_family(tmp_path, capsys):
    from dynarend_cli.main import main

    out = tmp_path / "out"
    args = ["synth", str(out), "--format", "rlbench", "--task", "push", "--episodes", "2", "--seed", "3",
            "--duration", "4", "--width", "32", "--height", "24", "--cameras", "1", "--rate", "5"]
    assert main(args) == 0
    eps = sorted(p.name for p in (out / "push_synthetic" / "variation0" / "episodes").iterdir())
    assert eps == ["episode0", "episode1"]
    gts = [GroundTruth.load(p) for p in sorted((out / "ground_truth").glob("*.json"))]
    assert [g.config.layout for g in gts] == ["push", "push"] and [g.config.seed for g in gts] == [3, 4]
    assert all(g.instruction.startswith("push the ") and g.goal and g.goal.task == "push" for g in gts)
    assert gts[0].instruction != gts[1].instruction or gts[0].objects != gts[1].objects


@pytest.mark.parametrize("duration_s", [6.0, 20.0])
def test_keyframes_at_30hz_whatever_the_duration(duration_s):
    # robot state only (camera rate = robot rate = 30 Hz): moves keep 0.25 m/s, so a long episode's moves still
    # stop within a frame of their true end (pick_and_place's fixed proportions slow down with the duration)
    for family in ("stack", "push", "open_box"):
        for seed in range(4):
            cfg = SynthConfig(seed=seed, layout=family, duration_s=duration_s, camera_rate_hz=30.0,  # type: ignore
                              robot_rate_hz=30.0, width=16, height=16, num_cameras=1)
            ep = generate_episode(cfg)
            rb = ep.robot
            state = {"t_ns": rb.t_ns, "joint_vel": rb.joint_vel, "gripper_open": rb.gripper_open.astype(np.uint8)}
            found = detect_keyframes(state, KeyframeConfig()).keyframes
            truth = [min(int(np.searchsorted(rb.t_ns, e.t_ns)), len(rb.t_ns) - 1) for e in ep.meta.keyframe_events]
            assert len(found) == len(truth) and np.abs(found - truth).max() <= 1, (family, seed, found, truth)
