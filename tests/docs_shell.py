"""The shell blocks of README.md and docs/*.md as commands to run: markers, substitutions, expected outputs.

Used by tests/test_readme.py. A shell block is a fenced block tagged ``sh``/``bash`` or untagged (listings are tagged
``text``). Each line is one command (``\\`` continues it; ``#`` starts a comment). A block that cannot run here has
a marker on the line just before its fence, visible in the markdown::

    <!-- docs-test: skip (needs a UR robot) -->       not run; the test lists it with its reason
    <!-- docs-test: synopsis -->                       a usage synopsis: its ``--options`` must exist, nothing runs

Commands run for real with the installed ``dynarend`` in a work folder (``tests/test_readme.py`` builds the inputs
the text names), the blocks of one file in order (:data:`FRESH_START` cuts a file into chains that need nothing of
each other). Settings too long for the suite are shortened only by :data:`SHRINK` (arguments appended to matching
commands: argparse keeps the last value) or :data:`SMALL_FILES` (the work folder's copy of a config or job file with
sizes replaced), each entry with its reason; a SHRINK entry that matches nothing fails the test.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGS = ("", "sh", "bash", "shell", "console")
MARKER = re.compile(r"<!--\s*docs-test:\s*(skip|synopsis)\s*(?:\((.*)\))?\s*-->")

#: (file, regex on the command as written, arguments appended, why): settings shortened for the suite's time
SHRINK: list[tuple[str, str, str, str]] = [
    ("README.md", r"^dynarend synth ", "--duration 2 --width 64 --height 48 --rate 4 --robot-rate 20",
     "default 10 s of 320x240 at 30 Hz (--realistic: 20 s of 640x480): tens of seconds each"),
    ("README.md", r"--episodes 4 ", "--episodes 2", "4 episodes of 4 cameras through every stage below: 30 s more"),
    ("README.md", r"--episodes 20", "--episodes 2", "20 episodes of a task family: a minute"),
    ("README.md", r"^dynarend augment ", "--trajectories 1 --frames 3 --resolution 32",
     "4 trajectories x 25 poses at 256x256 per keyframe: minutes on a CPU"),
    ("README.md", r"^dynarend records ", "--resolution 32", "256x256 targets of every frame: a minute on a CPU"),
    ("README.md", r"^dynarend train .*--resume", "--steps 3", "continues the 2-step run below by one step"),
    ("README.md", r"^dynarend train (?!.*--resume)", "--steps 2", "600 steps of the tiny model: minutes on a CPU"),
    ("README.md", r"--min-frames 50", "--min-frames 5", "the shortened episodes have 9 frames"),
    ("README.md", r"^dynarend ingest .*--rate 10 ", "--rate 4",
     "the shortened recordings' cameras run at 4 Hz, and a rate faster than a camera is refused"),
    ("README.md", r"^dynarend inspect records/", "--samples 2", "8 sample grids rendered: slow on a CPU"),
    ("docs/synthetic_tasks.md", r"^dynarend synth ", "--episodes 2 --duration 2 --rate 4 --robot-rate 20",
     "20 episodes of 10 s at 30 Hz: a minute"),
    ("docs/own_logs.md", r"^dynarend augment ", "--trajectories 1 --frames 3 --resolution 32",
     "4 trajectories x 25 poses at 256x256 per keyframe: minutes on a CPU"),
    ("docs/own_logs.md", r"^dynarend records ", "--resolution 32", "256x256 targets of every frame"),
]

#: (file, first command of a block) -> why: the block needs only the inputs, so it and the blocks after it run as a
#: test of their own, from a fresh copy of the inputs, beside the file's earlier blocks (the suite runs 2 in parallel)
FRESH_START = {
    ("README.md", "dynarend run pipelines/demo.yaml"): "a job from its own synthetic recordings, nothing of the above",
}

#: settings of the tiny model and its training that the work folder's copies of the configs replace
_SMALL_TRAIN = {"model": {"coarse_samples": 8, "fine_depth_samples": 4, "fine_uniform_samples": 4},
                "train.batch_size": 1, "train.rays_per_view": 16, "train.eval_samples": 2}

#: the files (configs, jobs) the work folder holds in place of the repository's, with the settings replaced and why
#: (the commands read sizes from them, not from options)
SMALL_FILES = {
    "configs/train_tiny.yaml": (_SMALL_TRAIN, "600 steps of batch 4: minutes on a CPU"),
    "configs/finetune_tiny.yaml": (_SMALL_TRAIN, "as train_tiny.yaml (finetuning starts from its checkpoint)"),
    "pipelines/demo.yaml": (
        {"synthetic.scene": {"duration_s": 2.0, "width": 64, "height": 48, "camera_rate_hz": 4.0,
                             "robot_rate_hz": 20.0, "num_cameras": 2},
         "stages.augment": {"trajectories": 1, "frames": 3, "resolution": 32, "generator": "none"},
         "stages.records": {"frames": "every:2", "resolution": 32, "generated_views": 1}},
        "4 recordings of 160x120, augment 2 x 6 at 128x128: a minute with 2 workers"),
    "pipelines/ros2_two_cameras.yaml": (
        {"stages.augment": {"trajectories": 1, "frames": 3, "resolution": 32, "generator": "none"},
         "stages.records": {"frames": "every:4", "resolution": 32, "generated_views": 1}},
        "augment 4 x 25 at 256x256 and records at 256x256: minutes"),
}


@dataclass(frozen=True)
class Block:
    """One fenced code block: where it is, its language, its text and the marker before it."""

    where: str
    line: int
    lang: str
    code: str
    marker: str | None = None
    reason: str = ""

    @property
    def name(self) -> str:
        """``file:line``."""
        return f"{self.where}:{self.line}"


@dataclass
class Command:
    """One command line of a block, as it runs: its words, where its stdout goes, what it must leave behind."""

    text: str
    argv: list[str]
    stdout: str | None = None
    outputs: list[str] = field(default_factory=list)


def blocks(doc: Path) -> list[Block]:
    """Every fenced block of ``doc`` with the docs-test marker on the line before it."""
    text = doc.read_text()
    out = []
    for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.M | re.S):
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        mark = MARKER.search(before)
        out.append(Block(doc.relative_to(ROOT).as_posix(), text[: m.start()].count("\n") + 1, m.group(1), m.group(2),
                         mark.group(1) if mark else None, (mark.group(2) or "") if mark else ""))
    return out


def shell_blocks() -> list[Block]:
    """The shell blocks of every doc, in file order."""
    return [b for d in DOCS for b in blocks(d) if b.lang in SHELL_LANGS]


def chains() -> dict[str, list[Block]]:
    """The runnable blocks as chains run in order, each from a fresh work folder: ``file:line`` of its first block ->
    its blocks. A file is one chain, cut where :data:`FRESH_START` names a block's first command."""
    out: dict[str, list[Block]] = {}
    name = ""
    for b in shell_blocks():
        if b.marker is not None:
            continue
        first = lines(b.code)[0] if lines(b.code) else ""
        if not name.startswith(f"{b.where}:") or (b.where, first) in FRESH_START:
            name = b.name
        out.setdefault(name, []).append(b)
    return out


def lines(code: str) -> list[str]:
    """The command lines of a block: continuations joined, comments and blank lines dropped."""
    out = []
    for raw in code.replace("\\\n", " ").splitlines():
        words = shlex.split(raw, comments=True)
        if words:
            out.append(shlex.join(words))
    return out


def synopsis_options(code: str) -> dict[str, list[str]]:
    """``dynarend VERB [SUB]`` -> the ``--options`` its synopsis lines name."""
    out: dict[str, list[str]] = {}
    verb = ""
    for raw in code.splitlines():
        if raw.startswith("dynarend "):
            words = raw.split()
            verb = " ".join(w for w in words[1:3] if re.fullmatch(r"[a-z]+", w))
        out.setdefault(verb, []).extend(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", raw))
    return out


def commands(block: Block, used: set[int]) -> list[Command]:
    """The commands of a runnable block, shortened by :data:`SHRINK` (indices of the entries used go to ``used``)."""
    out = []
    for text in lines(block.code):
        words = shlex.split(text)
        stdout = None
        if ">" in words:
            i = words.index(">")
            words, stdout = words[:i], words[i + 1]
        extra: list[str] = []
        for k, (where, pattern, args, _why) in enumerate(SHRINK):
            if where == block.where and re.search(pattern, text):
                extra += shlex.split(args)
                used.add(k)
        argv = words + extra
        outputs = [argv[i + 1] for i, w in enumerate(argv[:-1]) if w in ("--out", "--plots")]
        if words[:2] == ["dynarend", "synth"]:
            outputs.append(next(w for w in words[2:] if not w.startswith("-")))
        if stdout:
            outputs.append(stdout)
        out.append(Command(text, argv, stdout, outputs))
    return out
