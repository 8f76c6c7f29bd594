"""dynarend inspect: summaries match the episode, every PNG exists, and a real browser loads the page."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.formats import KeyframesManifest
from dynarend_data.inspection.dataset import inspect_dataset


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("no Chromium found: `make setup` installs Debian's chromium package (apt-get install chromium)")


def _browser_body(page: Path, profile: Path) -> dict[str, str]:
    """Load ``page`` in headless Chromium, run its scripts, return the <body> data attributes."""
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           f"--user-data-dir={profile}", "--allow-file-access-from-files", "--virtual-time-budget=15000",
           "--dump-dom", page.resolve().as_uri()]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    body = re.search(r"<body([^>]*)>", res.stdout)
    assert body, f"chromium printed no page (rc {res.returncode}): {res.stderr[-2000:]}"
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))


def _referenced(page: Path) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', page.read_text())


def test_inspect_page_numbers_and_browser(augmented_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "page"
    report = inspect_dataset(augmented_dataset, out)
    ep_dir = list_episodes(augmented_dataset)[0]
    reader = EpisodeReader(ep_dir)
    kf = KeyframesManifest.load(ep_dir / KeyframesManifest.FILENAME)

    summary = json.loads((out / "summary.json").read_text())[0]
    assert summary["frames"] == reader.frame_count == 25
    assert summary["keyframes"]["frames"] == kf.keyframes
    assert set(summary["cameras"]) == {"front", "left_shoulder", "wrist"}
    assert summary["cameras"]["wrist"]["mounting"].startswith("moving")
    assert summary["duration_s"] == pytest.approx(3.0, abs=0.2)
    assert set(summary["sync"]) >= {"front.rgb", "front.depth"} or summary["sync"]

    # one frame grid row per keyframe: 5 rows of (3 cameras x rgb+depth) cells 240 px wide
    grid = cv2.imread(str(out / reader.id / "frames.png"))
    cell_h = round(48 * 240 / 64)
    assert grid.shape[0] == len(kf.keyframes) * (cell_h + 2) + 2
    assert grid.shape[1] == 6 * (240 + 2) + 2
    # a contact sheet per augmented keyframe, and the page references exactly the images written
    sheets = sorted(p.stem for p in (out / reader.id / "augment").glob("*.png"))
    assert sheets == [f"{k:06d}" for k in kf.keyframes]
    refs = _referenced(out / "index.html")
    assert sorted(refs) == sorted(str(p.relative_to(out)) for p in report.images)
    assert all((out / r).is_file() for r in refs)
    assert len(refs) == 2 + len(kf.keyframes)

    body = _browser_body(out / "index.html", tmp_path / "profile")
    assert body["images-total"] == str(len(refs))
    assert body["images-ok"] == str(len(refs))

    # the browser check is real: remove one image and the page reports it
    (out / refs[-1]).unlink()
    body = _browser_body(out / "index.html", tmp_path / "profile2")
    assert body["images-ok"] == str(len(refs) - 1)


def test_contact_sheet_shows_generated_views_and_depth(augmented_dataset: Path, tmp_path: Path) -> None:
    from dynarend_data.augment.contact import contact_sheet
    from dynarend_data.formats import AugmentTrajectory
    from dynarend_data.formats.augment import GeneratedOutput

    kf_dir = next(p for p in (augmented_dataset / "augment").rglob("*") if (p / "00" / "poses.json").exists())
    copy = tmp_path / "kf"
    shutil.copytree(kf_dir, copy)
    plain = cv2.imread(str(contact_sheet(copy, tmp_path / "plain.png")))
    traj = copy / "00"
    meta = AugmentTrajectory.load(traj / "poses.json")
    (traj / "generated" / "g" / "rgb").mkdir(parents=True)
    (traj / "depth" / "d").mkdir(parents=True)
    for n in range(len(meta.poses)):
        shutil.copy(traj / "warp" / "rgb" / f"{n:02d}.png", traj / "generated" / "g" / "rgb" / f"{n:02d}.png")
        shutil.copy(traj / "warp" / "depth" / f"{n:02d}.png", traj / "depth" / "d" / f"{n:02d}.png")
    outputs = [GeneratedOutput(plugin="g", config_hash="0" * 64, folder="generated/g"),
               GeneratedOutput(plugin="d", config_hash="1" * 64, folder="depth/d")]
    meta.model_copy(update={"outputs": outputs}).save(traj / "poses.json")
    full = cv2.imread(str(contact_sheet(copy, tmp_path / "full.png")))
    # 3 rows (warp, mask, depth) -> 5 rows; cells are the 32 px views upscaled x5 to 160 px
    assert plain.shape[0] == 3 * (160 + 2) + 2
    assert full.shape[0] == 5 * (160 + 2) + 2
    # the generated row equals the warped row here (same files), so their pixels agree
    row = lambda img, r: img[2 + r * 162 + 30 : 2 + r * 162 + 160]  # noqa: E731 - below the label
    assert np.array_equal(row(full, 0), row(full, 3))


def test_inspect_without_keyframes_uses_even_frames(augmented_dataset: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(augmented_dataset, ds, ignore=shutil.ignore_patterns("augment"))
    for ep in list_episodes(ds):
        (ep / KeyframesManifest.FILENAME).unlink()
    report = inspect_dataset(ds, tmp_path / "page")
    info = report.episodes[0].info
    assert info["keyframes"]["count"] == 0 and "keyframe has not run" in info["keyframes"]["note"]
    assert "5 evenly spaced" in report.episodes[0].images[0][0]
    assert not any("augment" in rel for _, rel in report.episodes[0].images)


def test_inspect_cli_and_bad_input(augmented_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "page"
    assert main(["inspect", str(augmented_dataset), "--out", str(out)]) == 0
    assert f"open {out / 'index.html'}" in capsys.readouterr().out
    # an existing output is kept unless --overwrite
    before = (out / "index.html").stat().st_mtime_ns
    assert main(["inspect", str(augmented_dataset), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err and "Traceback" not in err
    assert (out / "index.html").stat().st_mtime_ns == before
    assert main(["inspect", str(augmented_dataset), "--out", str(out), "--overwrite"]) == 0
    capsys.readouterr()
    # an unknown episode names the ones there are; nothing written
    assert main(["inspect", str(augmented_dataset), "--episode", "nope", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "no episode 'nope'" in err and "synth_0003" in err
    assert not (tmp_path / "x").exists()
    # not a dataset
    assert main(["inspect", str(tmp_path), "--out", str(tmp_path / "y")]) == 1
    assert "expected a dataset folder" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()
    assert not list(tmp_path.glob(".*.partial"))


def test_inspect_a_training_run(augmented_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.train.config import TrainConfig
    from dynarend_data.train.loop import train

    build_records(RecordsConfig(resolution=32, max_points=1000, generated_views=1), augmented_dataset,
                  tmp_path / "rec")
    job = TrainJob(preset="tiny", model=dict(coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4),
                   train=TrainConfig(steps=2, batch_size=2, warmup_steps=1, log_every=1, eval_samples=1,
                                     checkpoint_every=2, rays_per_view=16, device="cpu"))
    train(job, tmp_path / "rec", tmp_path / "run", log=lambda _m: None)
    assert main(["inspect", str(tmp_path / "run"), "--out", str(tmp_path / "page")]) == 0
    printed = capsys.readouterr().out.split()
    assert {Path(p).name for p in printed} == {"curves.png", "views.png"}
    assert all(cv2.imread(p) is not None for p in printed)
