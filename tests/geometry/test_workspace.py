"""The workspace setting (issue 16): ``auto`` fitted to a scene outside PerAct's box, ``peract`` and bounds exactly.

The scene is the synthetic one moved out of the RLBench box (translated by +2 m in x; its tabletop put at z = 0),
through the real ingest and keyframe stages; the truth is the generator's noise-free render of the objects.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures.workspace_scenes import first_keyframe, ingested, moved, translation, true_object_points

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import ConfigError, GeometryError
from dynarend_data.formats.common import ResolvedWorkspace
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.geometry.workspace import (
    AUTO_MARGIN_M,
    PERACT_WORKSPACE,
    describe_setting,
    fit_workspace,
    foreground_points,
    parse_workspace,
    resolve_workspace,
)
from dynarend_data.synthetic.scene import TABLE_TOP_Z

MOVES = {"x+2m": translation(x=2.0), "tabletop_at_z0": translation(z=-TABLE_TOP_Z)}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("workspace")
    ds, truth = ingested(root)
    return {"source": ds, "truth": truth, **{name: moved(ds, root / name, T) for name, T in MOVES.items()}}


def _outside_peract(points: np.ndarray) -> float:
    return 1.0 - float(PERACT_WORKSPACE.contains(points).mean())


@pytest.mark.parametrize("name", list(MOVES))
def test_auto_fits_a_scene_outside_the_peract_box(scenes: dict, name: str) -> None:
    src, frame = first_keyframe(scenes["source"])
    truth_pts = true_object_points(scenes["truth"], src, frame, MOVES[name])
    assert len(truth_pts) > 200 and _outside_peract(truth_pts) > 0.99  # the scene really is elsewhere
    fit = resolve_workspace("auto", scenes[name])
    assert (fit.setting, fit.resolved, fit.frame) == ("auto", "fitted", frame)
    assert fit.inside_peract is not None and fit.inside_peract < 0.05
    inside = float(fit.workspace.contains(truth_pts).mean())
    assert inside >= 0.95, inside
    # the box is the scene's, not a room: under 2 m on every side, and it holds every end-effector position
    size = fit.workspace.size
    assert (size < 2.0).all() and (size > 0.2).all(), size
    ee = np.asarray(_reader(scenes[name]).state()["ee_pose"])[:, :3]
    assert fit.workspace.contains(ee).all()


def _reader(ds: Path):
    return first_keyframe(ds)[0]


def test_auto_ignores_far_outliers(scenes: dict, tmp_path: Path) -> None:
    """1 % of each camera's depth pixels set to far and near junk (2x2 blocks, so no flying-pixel test drops them)."""
    import zarr

    clean = resolve_workspace("auto", scenes["x+2m"]).workspace
    ds = tmp_path / "ds"
    shutil.copytree(scenes["x+2m"], ds)
    reader, frame = first_keyframe(ds)
    rng = np.random.default_rng(0)
    store = zarr.open_group(str(reader.path / reader.manifest.store), mode="r+")
    injected = 0
    for cam in reader.cameras:
        arr = store[f"depth/{cam}"]
        depth = np.asarray(arr[frame])
        H, W = depth.shape
        n_blocks = max(1, int(0.01 * H * W) // 4)
        for b in range(n_blocks):
            v, u = int(rng.integers(0, H - 1)), int(rng.integers(0, W - 1))
            metres = rng.uniform(0.05, 0.3) if b % 2 else rng.uniform(20.0, 40.0)
            depth[v:v + 2, u:u + 2] = round(metres / reader.manifest.cameras[cam].depth_scale)
            injected += 4
        arr[frame] = depth
    assert injected >= 0.009 * H * W * len(reader.cameras)
    # the near junk survives the foreground cut and the flying-pixel test: the percentiles are what drop it
    kept = foreground_points(EpisodeReader(reader.path), frame)
    assert float((~clean.contains(kept)).mean()) >= 0.005
    dirty = resolve_workspace("auto", ds).workspace
    np.testing.assert_allclose(dirty.lower, clean.lower, atol=0.03)
    np.testing.assert_allclose(dirty.upper, clean.upper, atol=0.03)
    assert (dirty.size < clean.size + 0.06).all(), (dirty.size, clean.size)


def test_fit_percentiles_ignore_one_percent_far_points() -> None:
    """The per-axis percentiles: 1 % far points (in every direction, 5 to 50 m away) do not grow the box."""
    rng = np.random.default_rng(1)
    scene = rng.uniform((1.5, -0.4, 0.0), (2.5, 0.4, 0.3), size=(20_000, 3))
    far_dir = rng.normal(size=(200, 3))
    far = np.array([2.0, 0.0, 0.15]) + far_dir / np.linalg.norm(far_dir, axis=1, keepdims=True) * \
        rng.uniform(5.0, 50.0, size=(200, 1))
    box = fit_workspace(np.concatenate([scene, far]))
    np.testing.assert_allclose(box.size, [1.0, 0.8, 0.3] + 2 * np.array(AUTO_MARGIN_M), atol=0.03)
    clean = fit_workspace(scene)
    np.testing.assert_allclose(box.lower, clean.lower, atol=0.02)
    np.testing.assert_allclose(box.upper, clean.upper, atol=0.02)
    # the end-effector positions it must hold grow it exactly to them, plus the margin
    grown = fit_workspace(scene, extra=[[3.0, 0.0, 0.1]])
    assert grown.x_max == pytest.approx(3.0 + AUTO_MARGIN_M, abs=1e-4)
    with pytest.raises(GeometryError, match="no finite point"):
        fit_workspace(np.full((4, 3), np.nan))


def test_peract_and_bounds_are_exact(scenes: dict) -> None:
    ds = scenes["x+2m"]
    fit = resolve_workspace("peract", ds)
    assert (fit.setting, fit.resolved) == ("peract", "peract")
    assert fit.workspace.lower.tolist() == [-0.3, -0.5, 0.6] and fit.workspace.upper.tolist() == [0.7, 0.5, 1.6]
    for given in ("1.5,-0.6,0.7,2.9,0.65,1.25", [[1.5, -0.6, 0.7], [2.9, 0.65, 1.25]],
                  {"lower": [1.5, -0.6, 0.7], "upper": [2.9, 0.65, 1.25]},
                  Workspace.from_bounds((1.5, -0.6, 0.7), (2.9, 0.65, 1.25))):
        fit = resolve_workspace(given, ds)
        assert (fit.setting, fit.resolved) == ("bounds", "bounds")
        assert fit.workspace.lower.tolist() == [1.5, -0.6, 0.7] and fit.workspace.upper.tolist() == [2.9, 0.65, 1.25]
    # auto on the unmoved scene keeps the PerAct box itself (records made before auto existed stay the same)
    fit = resolve_workspace("auto", scenes["source"])
    assert fit.resolved == "peract" and fit.workspace == PERACT_WORKSPACE and fit.inside_peract >= 0.75


@pytest.mark.parametrize("bad, found", [
    ("everywhere", "'everywhere'"), ("1,2,3,4,5", "'1,2,3,4,5'"), ("0,0,0,1,1,nan", "nan"),
    ("1,0,0,0,1,1", "axis x"), ([[0, 0, 0], [1, 1]], "[[0, 0, 0], [1, 1]]"),
])
def test_bad_settings_are_one_line_errors(scenes: dict, bad, found: str) -> None:
    with pytest.raises(ValueError, match="workspace: expected") as err:
        parse_workspace(bad)
    assert found in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="workspace: expected"):
        resolve_workspace(bad, scenes["x+2m"])


def test_describe_and_record_round_trip(scenes: dict, tmp_path: Path) -> None:
    for setting in ("auto", "peract", "1.5,-0.6,0.7,2.9,0.65,1.25"):
        parsed = parse_workspace(setting)
        assert parse_workspace(describe_setting(parsed)) == parsed
        assert describe_setting(parsed) == setting
    fit = resolve_workspace("auto", scenes["x+2m"])
    line = fit.describe()
    assert line.startswith(f"workspace {fit.workspace.describe()} (auto: fitted to the {fit.points} foreground "
                           "points of episode synth_0003 frame") and "0% of them lie in the PerAct box" in line
    rec = fit.record()
    path = tmp_path / "ws.json"
    path.write_text(rec.model_dump_json())
    back = ResolvedWorkspace.model_validate_json(path.read_text())
    assert back == rec and back.setting == "auto" and back.resolved == "fitted" and back.points == fit.points
    again = Workspace.from_bounds(back.lower, back.upper)
    assert again == fit.workspace  # the record gives back the box bit for bit
