"""dynarend inspect RECORDS: the sample grid shows what training sees, its numbers are right, Chromium loads it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from dynarend_cli.main import main
from test_inspect import _browser_body, _referenced

from dynarend_data.inspection.records import inspect_records, project_point
from dynarend_data.records.reader import RecordsDataset


@pytest.fixture(scope="module")
def records(augmented_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    import shutil

    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    tmp = tmp_path_factory.mktemp("inspect_records")
    shutil.copytree(augmented_dataset, tmp / "ds")  # the warps are there: only the generator and depth run
    run_augment(AugmentConfig(trajectories=1, frames=3, resolution=32, generator="opencv-inpaint", depth="rendered"),
                tmp / "ds")
    build_records(RecordsConfig(resolution=32, max_points=1000, generated_views=1), tmp / "ds", tmp / "rec")
    return tmp / "rec"


def test_project_point_is_the_pinhole_of_the_pose() -> None:
    K = np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, -1.0]  # the camera 1 m behind the origin, 0.1 m to the right
    assert project_point(K, T, np.array([0.1, 0.0, 0.0])) == (16.0, 16.0)
    assert project_point(K, T, np.array([0.2, 0.05, 0.0])) == pytest.approx((18.0, 17.0))
    assert project_point(K, T, np.array([0.0, 0.0, -2.0])) is None  # behind the camera


def test_inspect_records_page_numbers_images_and_browser(records: Path, tmp_path: Path) -> None:
    ds = RecordsDataset(records, decode="numpy")
    metas = [s["meta"] for s in ds.iter_positions(range(ds.total_samples))]
    truth_generated = sum(sum(m["generated"]) for m in metas)
    assert truth_generated == len(metas)  # one generated view per sample (generated_views=1, augment made one)

    out = tmp_path / "page"
    report = inspect_records(records, out, samples=3)
    assert report.samples == ds.total_samples == len(metas) == 25
    assert report.generated_views == truth_generated == 25
    assert report.samples_without_action == 0
    assert [s["index"] for s in report.shown] == [0, 12, 24]

    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 25 and summary["generated_views"] == 25
    # the action pixel is the projection of action.position with the view's own K and pose
    shown = next(ds.iter_positions([12]))
    info = report.shown[1]
    assert info["key"] == shown["__key__"]
    assert info["action_position"] == pytest.approx(shown["action.position"].tolist(), abs=1e-4)
    cam0 = shown["meta"]["cameras"][0]
    uv = project_point(shown["t.intrinsics"][0], shown["t.t_base_cam"][0], shown["action.position"])
    assert uv is not None
    assert info["action_pixels"][f"t={shown['meta']['frame']} {cam0}"] == pytest.approx(uv, abs=0.01)

    # grid: input renders (2 views), t views (3 cameras), t masks, k views (3 real + 1 generated), k masks;
    # the 32 px views are drawn x5 (160 px cells)
    grid = cv2.imread(str(out / info["image"]))[..., ::-1]
    assert grid.shape == (5 * (160 + 2) + 2, 4 * (160 + 2) + 2, 3)
    # the generated k view (4th column, 4th row) has the magenta frame, the real ones do not
    y0 = 2 + 3 * 162
    assert tuple(grid[y0 + 1, 2 + 3 * 162 + 80]) == (255, 0, 255)
    assert tuple(grid[y0 + 1, 2 + 0 * 162 + 80]) != (255, 0, 255)
    # the input render shows the points: most of the render is not black
    render = grid[2:162, 2:162]
    assert (render.sum(axis=2) > 0).mean() > 0.3
    # the action cross is drawn where it projects in the first t view (green at the centre pixel)
    u, v = round(uv[0] * 5), round(uv[1] * 5)
    if 0 <= u < 160 and 30 <= v < 160:  # below the label
        assert tuple(grid[164 + v, 2 + u]) == (0, 255, 0)

    refs = _referenced(out / "index.html")
    assert sorted(refs) == sorted(str(p.relative_to(out)) for p in report.images) and len(refs) == 3
    body = _browser_body(out / "index.html", tmp_path / "profile")
    assert body["images-ok"] == body["images-total"] == "3"
    assert body["count-samples"] == "25" and body["count-generated"] == "25" and body["count-shown"] == "3"


def test_inspect_records_cli(records: Path, tmp_path: Path, capsys: pytest.CaptureFixture,
                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "1")
    out = tmp_path / "page"
    assert main(["inspect", str(records), "--out", str(out), "--samples", "2"]) == 0
    captured = capsys.readouterr()
    assert f"open {out / 'index.html'}" in captured.out and "25 sample(s), 25 generated view(s), 2 drawn" \
        in captured.out
    assert captured.err == ""  # CI: no bars, no notes
    assert len(list((out / "samples").glob("*.png"))) == 2
    assert main(["inspect", str(records), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err and "Traceback" not in err
    assert main(["inspect", str(records), "--out", str(out), "--samples", "0", "--overwrite"]) == 1
    assert "--samples: expected a positive count, found 0" in capsys.readouterr().err
