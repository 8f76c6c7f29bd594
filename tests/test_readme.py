"""Every code block of README.md and docs/*.md: ``python`` blocks run, shell blocks run for real.

The python blocks run in a folder where the example paths exist, built here from a small synthetic recording:

    recordings/   a synthetic recording (seed 0: synth_0000, with recordings/ground_truth/synth_0000.json)
    dataset/      that recording ingested, keyframed and augmented
    records/      records of that dataset

A block that needs names the text around it defines (a user's log, a pose) gets them from ``SETUP``; a block that
needs hardware or is an interface listing is in ``SKIP`` with the reason.

The shell blocks (tests/docs_shell.py: markers, shortened settings, outputs) run with the installed ``dynarend``,
each file's blocks in order, in a copy of the inputs :func:`docs_inputs` builds (what the text takes as given: a
user's bags, their calibration files, an RLBench folder); every command must exit 0 and leave the outputs it names.
The output lists each command's wall and CPU time (``-s``); skipped blocks are listed in the summary with their
reasons. CPU in the commands, measured here: README's main chain about 85 s, its ``dynarend run`` chain 24 s, the
docs' chains 9 s together (2 shared cores; the two README chains run in parallel under ``pytest -n 2``).
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import docs_shell
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: first line of a block -> code run before it (the names the surrounding text defines)
SETUP = {
    "from dynarend_data import CameraSpec, EpisodeWriter, RobotSpec": (
        "import numpy as np\n"
        "T_base_front = np.eye(4)\n"
        "names = [f'joint{i}' for i in range(7)]\n"
        "my_log = [(i * 100_000_000, np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 1000, np.uint16),\n"
        "           np.zeros(7), np.array([0.4, 0, 0.3, 0, 0, 0, 1.0])) for i in range(3)]\n"),
    "np.save(\"T_panda_link0_front.npy\", T_base_cam.astype(np.float32))": (
        "import numpy as np\nT_base_cam = np.eye(4)\n"),
    "class NovelViewGenerator(Protocol):": (
        "from collections.abc import Sequence\nfrom typing import Any, Protocol\nimport numpy as np, torch\n"
        "from dynarend_data.augment.depth.base import DepthEstimate\n"
        "from dynarend_data.augment.generators.base import WarpedTrajectory\n"),
}
#: first line of a block -> why it is not run
SKIP = {
    "import numpy as np\nfrom rtde_receive import RTDEReceiveInterface": "needs a UR robot (ur_rtde)",
}


def _blocks() -> list[tuple[str, int, str, str]]:
    out = []
    for doc in DOCS:
        text = doc.read_text()
        for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.M | re.S):
            out.append((doc.relative_to(ROOT).as_posix(), text[: m.start()].count("\n") + 1, m.group(1), m.group(2)))
    return out


PYTHON = [b for b in _blocks() if b[2] == "python"]


@pytest.fixture(scope="module")
def workdir(augmented_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    import shutil

    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    work = tmp_path_factory.mktemp("readme")
    synthesize([SynthConfig(seed=0, duration_s=3.5, width=64, height=48, camera_rate_hz=4.0, robot_rate_hz=20.0)],
               work / "recordings", "mcap")
    shutil.copytree(augmented_dataset, work / "dataset")
    build_records(RecordsConfig(resolution=32, max_points=500, generated_views=1), work / "dataset",
                  work / "records")
    return work


@pytest.mark.parametrize("where,line,lang,code", PYTHON, ids=[f"{b[0]}:{b[1]}" for b in PYTHON])
def test_python_block_runs(where: str, line: int, lang: str, code: str, workdir: Path,
                           monkeypatch: pytest.MonkeyPatch) -> None:
    skip = next((why for head, why in SKIP.items() if code.startswith(head)), None)
    if skip:
        pytest.skip(f"{where}:{line}: {skip}")
    setup = next((pre for head, pre in SETUP.items() if code.startswith(head)), "")
    monkeypatch.chdir(workdir)
    monkeypatch.setenv("DYNAREND_NO_PROGRESS", "1")
    scope: dict[str, object] = {"__name__": "readme_block"}
    exec(compile(setup + code, f"{where}:{line}", "exec"), scope)


# ------------------------------------------------------------------------------------------------ shell blocks
SHELL_BLOCKS = docs_shell.shell_blocks()
CHAINS = docs_shell.chains()
SKIPPED = [b for b in SHELL_BLOCKS if b.marker == "skip"]
SYNOPSES = [b for b in SHELL_BLOCKS if b.marker == "synopsis"]


def _calibration_files(gt: Path, work: Path) -> None:
    """camchain.yaml (kalibr's one-camera result: the front camera's intrinsics) and handeye.yaml (easy_handeye,
    eye-on-base: panda_link0 -> front_link, the camera's body frame, as its ``tracking_base_frame`` usually is), with
    the synthetic recording's true values."""
    import json

    import numpy as np
    import yaml

    from dynarend_data.geometry.se3 import matrix_to_quat_xyzw
    from dynarend_data.synthetic.writers.ros import R_LINK_OPTICAL

    front = next(c for c in json.loads(gt.read_text())["cameras"] if c["name"] == "front")
    K = np.array(front["K"], dtype=float)
    (work / "camchain.yaml").write_text(yaml.safe_dump({"cam0": {
        "camera_model": "pinhole", "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
        "distortion_model": "radtan", "distortion_coeffs": [0.0] * 4, "resolution": [front["width"], front["height"]],
        "rostopic": "/front/color/image_raw"}}))
    T_base_link = np.array(front["T_base_cam"], dtype=float)
    T_base_link[:3, :3] = T_base_link[:3, :3] @ R_LINK_OPTICAL.T
    pose = (*T_base_link[:3, 3], *matrix_to_quat_xyzw(T_base_link[:3, :3]))
    (work / "handeye.yaml").write_text(yaml.safe_dump({
        "eye_on_hand": False, "robot_base_frame": "panda_link0", "tracking_base_frame": "front_link",
        "transformation": dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), map(float, pose)))}))


def _small_files(work: Path) -> None:
    """The work folder's copies of the files in :data:`docs_shell.SMALL_FILES`, with their sizes replaced."""
    import yaml

    for rel, (changes, _why) in docs_shell.SMALL_FILES.items():
        job = yaml.safe_load((ROOT / rel).read_text())
        for dotted, value in changes.items():
            *parents, key = dotted.split(".")
            node = job
            for k in parents:
                assert k in node, f"{rel}: docs_shell.SMALL_FILES names {dotted}, but the file has no {k!r}"
                node = node[k]
            node[key] = value
        (work / rel).write_text(yaml.safe_dump(job, sort_keys=False))


@pytest.fixture(scope="module")
def docs_inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What the docs' commands take as given, built small (64x48): the repository's configs/ and pipelines/ (job
    files shrunk by docs_shell.SMALL_FILES), a user's recordings (robot.bag, run1.bag, run2.mcap, recording.bag: 8 s
    at 4 Hz, long enough for ``--markers 2.5,7.1``), their calibration (camchain.yaml, handeye.yaml), an RLBench task
    folder (rlbench/close_jar/) and a dataset of one's own (my_dataset/: what the
    text's examples write)."""
    import shutil

    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    work = tmp_path_factory.mktemp("docs_inputs")
    for d in ("configs", "pipelines"):
        shutil.copytree(ROOT / d, work / d)
    _small_files(work)
    small = {"width": 64, "height": 48, "camera_rate_hz": 4.0, "robot_rate_hz": 20.0}
    bag = synthesize([SynthConfig(seed=5, duration_s=8.0, **small)], work / "made", "ros1").episodes[0]
    for name in ("robot.bag", "run1.bag", "recording.bag"):
        shutil.copy(bag.recording, work / name)
    _calibration_files(work / "made" / "ground_truth" / f"{bag.episode_id}.json", work)
    mcap = synthesize([SynthConfig(seed=6, duration_s=2.0, **small)], work / "made_mcap", "mcap").episodes[0]
    shutil.copy(mcap.recording, work / "run2.mcap")
    synthesize([SynthConfig(seed=7, duration_s=2.0, wrist_camera=True, **small)], work / "rlbench" / "close_jar",
               "rlbench")
    run_ingest(IngestConfig(), [mcap.recording], work / "my_dataset")
    return work


def _run_block(block: docs_shell.Block, work: Path, used: set[int]) -> None:
    import resource
    import subprocess
    import sys
    import time

    env = {**os.environ, "DYNAREND_NO_PROGRESS": "1", "PATH": f"{Path(sys.executable).parent}{os.pathsep}"
           f"{os.environ.get('PATH', '')}"}
    for cmd in docs_shell.commands(block, used):
        argv = list(cmd.argv)
        if argv[0] == "python":
            argv[0] = sys.executable
        t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        with open(work / cmd.stdout, "w") if cmd.stdout else open(os.devnull, "w") as out:
            res = subprocess.run(argv, cwd=work, env=env, stdout=out, stderr=subprocess.PIPE, text=True, timeout=300)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
        print(f"{block.name}: {time.perf_counter() - t0:5.1f} s, CPU {cpu:5.1f} s  {shlex.join(argv)}")
        assert res.returncode == 0, f"{block.name}: `{shlex.join(argv)}` exited {res.returncode}: {res.stderr[-2000:]}"
        missing = [o for o in cmd.outputs if not (work / o).exists()]
        assert not missing, f"{block.name}: `{cmd.text}` left no {', '.join(missing)}"


@pytest.mark.parametrize("chain", list(CHAINS))
def test_shell_blocks_run(chain: str, docs_inputs: Path, tmp_path: Path) -> None:
    """Every shell block of a chain (a file's blocks, from the first or from a docs_shell.FRESH_START block) runs, in
    order, in a fresh copy of the inputs: exit 0 and the outputs each command names."""
    import resource
    import shutil

    work = tmp_path / "work"
    shutil.copytree(docs_inputs, work, symlinks=True)
    used: set[int] = set()  # (test_every_shrink_entry_matches checks them)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    for block in CHAINS[chain]:
        _run_block(block, work, used)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"{chain}: {after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime:.1f} s CPU in commands")


def test_every_shrink_entry_matches() -> None:
    """Each docs_shell.SHRINK entry shortens at least one command (a stale one would hide a changed snippet)."""
    used: set[int] = set()
    for blocks in CHAINS.values():
        for block in blocks:
            docs_shell.commands(block, used)
    assert used == set(range(len(docs_shell.SHRINK))), [docs_shell.SHRINK[k][:2] for k in
                                                         set(range(len(docs_shell.SHRINK))) - used]


@pytest.mark.parametrize("block", SKIPPED, ids=[b.name for b in SKIPPED])
def test_skipped_shell_block(block: docs_shell.Block) -> None:
    """A block marked ``docs-test: skip (why)``: listed in the test summary with its reason."""
    assert block.reason, f"{block.name}: a docs-test skip marker needs its reason in parentheses"
    pytest.skip(f"{block.name}: {block.reason}")


@pytest.mark.parametrize("block", SYNOPSES, ids=[b.name for b in SYNOPSES])
def test_synopsis_options_exist(block: docs_shell.Block) -> None:
    """A block marked ``docs-test: synopsis``: every ``--option`` it names is one of its command's options."""
    import argparse

    from dynarend_cli.main import build_parser

    parser = build_parser()
    for verb, options in docs_shell.synopsis_options(block.code).items():
        sub = parser
        for word in verb.split():
            action = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction))
            sub = action.choices[word]
        known = {o for a in sub._actions for o in a.option_strings}
        assert set(options) <= known, f"{block.name}: `dynarend {verb}` has no {sorted(set(options) - known)}"


def test_the_blocks_are_found() -> None:
    """Every block is python, shell (run, skipped with a reason, or a synopsis) or a tagged listing/config file."""
    every = [b for d in DOCS for b in docs_shell.blocks(d)]
    assert len(PYTHON) >= 6 and len(SHELL_BLOCKS) >= 20 and os.path.basename(DOCS[0]) == "README.md"
    other = {b.name: b.lang for b in every if b.lang not in ("python", "text", "yaml", "toml", *docs_shell.SHELL_LANGS)}
    assert not other, f"blocks in a language the docs test neither runs nor knows as a listing: {other}"
    assert len(SKIPPED) <= 8, [f"{b.name}: {b.reason}" for b in SKIPPED]  # short and honest


@pytest.mark.slow
def test_a_built_wheel_ships_the_configs_and_pipelines(tmp_path: Path) -> None:
    import subprocess
    import sys
    import zipfile

    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path)], check=True, capture_output=True, timeout=300)
    names = zipfile.ZipFile(next(tmp_path.glob("*.whl"))).namelist()
    shipped = {n.split("/share/dynarend-data/", 1)[1] for n in names if "/share/dynarend-data/" in n}
    expected = {p.relative_to(ROOT).as_posix() for d in ("configs", "pipelines") for p in (ROOT / d).glob("*.yaml")}
    assert shipped == expected and "configs/train_tiny.yaml" in shipped
    assets = {n for n in names if n.startswith("dynarend_data/assets/")}  # the demo's shipped checkpoint
    assert assets == {f"dynarend_data/assets/demo_tiny/{f}" for f in ("model.safetensors", "state.json")}
