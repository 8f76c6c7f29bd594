import json
import os
import re
import subprocess
import sys

import pytest
from dynarend_cli.main import main

from dynarend_data.io import OWNER_MARKER

DYNAREND = [sys.executable, "-m", "dynarend_cli"]
SMALL = ["--duration", "3", "--width", "64", "--height", "48", "--rate", "10", "--robot-rate", "20"]


def run(*args, **kw):
    env = {**os.environ, "CI": "1"}
    return subprocess.run([*DYNAREND, *args], capture_output=True, text=True, env=env, timeout=300, **kw)


def test_help_imports_nothing_heavy():
    # how fast --help is, is measured by benchmarks/bench_cli.py (a time bound here fails on a loaded machine)
    code = ("import sys; from dynarend_cli.main import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('torch', 'open3d', 'cv2', 'rosbags', 'transformers', 'zarr') if m in sys.modules]\n"
            "print(heavy, file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "[]", f"--help imported {out.stderr.strip()}"
    assert "synth" in out.stdout and "demo" in out.stdout
    for sub in ("synth", "demo"):
        r = run(sub, "--help")
        assert r.returncode == 0 and "usage: dynarend" in r.stdout


def test_usage_errors_exit_2():
    r = run("synth")
    assert r.returncode == 2 and "usage:" in r.stderr
    r = run("synth", "out", "--format", "hdf5")
    assert r.returncode == 2 and "invalid choice: 'hdf5'" in r.stderr
    r = run("no-such-command")
    assert r.returncode == 2
    assert main([]) == 2


def test_input_errors_exit_1_without_traceback(tmp_path):
    out = tmp_path / "exists"
    out.mkdir()
    r = run("synth", str(out), "--format", "ros1", *SMALL)
    assert r.returncode == 1
    assert r.stderr.startswith("error: ") and str(out) in r.stderr and "--overwrite" in r.stderr
    assert "Traceback" not in r.stderr
    r = run("--debug", "synth", str(out), "--format", "ros1", *SMALL)
    assert r.returncode == 1 and "Traceback" in r.stderr and "SynthError" in r.stderr
    r = run("synth", str(tmp_path / "x"), "--format", "ros1", "--duration", "0.5")
    assert r.returncode == 1 and "duration_s" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench"])
def test_synth_every_format(tmp_path, fmt):
    out = tmp_path / "rec"
    r = run("synth", str(out), "--format", fmt, "--episodes", "2", "--seed", "4", *SMALL)
    assert r.returncode == 0, r.stderr
    gts = sorted((out / "ground_truth").glob("*.json"))
    assert [p.stem for p in gts] == ["synth_0004", "synth_0005"]
    assert json.loads(gts[0].read_text())["format"] == "dynarend.synthetic_ground_truth"
    expected = {
        "ros1": ["synth_0004.bag", "synth_0005.bag"],
        "ros2-sqlite": ["synth_0004", "synth_0005"],
        "ros2-mcap": ["synth_0004", "synth_0005"],
        "mcap": ["synth_0004.mcap", "synth_0005.mcap"],
        "rlbench": ["pick_and_place_synthetic"],
    }[fmt]
    assert sorted(p.name for p in out.iterdir() if p.name not in ("ground_truth", OWNER_MARKER)) == expected
    if fmt == "rlbench":
        eps = sorted(p.name for p in (out / "pick_and_place_synthetic/variation0/episodes").iterdir())
        assert eps == ["episode0", "episode1"]
    else:
        from rosbags.highlevel import AnyReader

        with AnyReader([out / expected[0]]) as reader:
            topics = {c.topic for c in reader.connections}
            assert {"/front/color/image_raw", "/joint_states", "/tf_static"} <= topics
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary output left behind"


def test_demo_runs_and_reports(tmp_path):
    out = tmp_path / "demo"
    r = run("demo", "--out", str(out))  # its duration is measured by benchmarks/bench_cli.py, not asserted here
    assert r.returncode == 0, r.stderr
    assert "demo finished" in r.stdout
    png = out / "preview" / "keyframes.png"
    assert png.stat().st_size > 10_000
    assert str(png) in r.stdout
    page = out / "inspect" / "index.html"
    assert f"open {page}" in r.stdout
    refs = re.findall(r'<img src="([^"]+)"', page.read_text())
    assert len(refs) >= 3 and all((page.parent / ref).is_file() for ref in refs)
    assert any("/augment/" in ref for ref in refs)
    assert (out / "train" / "metrics.jsonl").is_file()
    m = re.search(r"final held-out metrics .*: PSNR ([0-9.]+) dB .* depth AbsRel ([0-9.]+)", r.stdout)
    assert m, r.stdout[-2000:]
    assert float(m.group(1)) > 12.0 and float(m.group(2)) < 0.5  # 20 steps: far from converged, but learning
    # the final line: the shipped checkpoint on the demo's episode, which it never saw, against the flat colour
    # (measured 21.75 vs 21.30 dB; tests/test_demo_checkpoint.py asserts the margin)
    last = r.stdout.strip().splitlines()[-1]
    h = re.fullmatch(r"held-out PSNR ([0-9.]+) dB on an episode the model never saw .*, vs ([0-9.]+) dB for the best "
                     r"constant colour per view: the model renders unseen views better than their average colour", last)
    assert h and float(h.group(1)) > float(h.group(2)), last
    r = run("demo", "--out", str(out))
    assert r.returncode == 1 and "--overwrite" in r.stderr
