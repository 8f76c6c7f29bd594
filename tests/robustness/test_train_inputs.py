"""Training, evaluation and ``inspect RUN`` inputs (issue 17 item 7): broken configs, records, run folders and
checkpoints give exit 1 and one ``error:`` line naming the file (and the field where there is one), never a
traceback or "internal error", and change no input file.

One small run is trained once per module (2 steps on records of the session's ``augmented_dataset``); each case
copies the input it breaks. The contract, the runner and the byte edits are those of
``tests/robustness/test_corpus.py``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

# the corpus's runner and byte edits (names only: importing its test function would collect its cases here)
from test_corpus import _hashes, content, folder, json_edit, one_error_line, remove, setkey, truncate
from test_corpus import _run as _run_traced

CONFIG = """format: dynarend.train
format_version: 1
preset: tiny
model: {coarse_samples: 8, fine_depth_samples: 4, fine_uniform_samples: 4}
train: {steps: 2, batch_size: 2, lr: 0.001, warmup_steps: 1, log_every: 1, eval_every: 0, eval_samples: 1,
        checkpoint_every: 2, rays_per_view: 8, device: cpu}
"""
CKPT = "run/checkpoints/step_00000002"


def _run(argv: list[str]) -> tuple[int, str, str]:
    code, out, err, _peak = _run_traced(argv, False)
    return code, out, err


@pytest.fixture(scope="module")
def base(augmented_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Pristine inputs (read-only): ``records/``, ``train.yaml`` and ``run/`` (trained 2 steps on them)."""
    import torch

    root = tmp_path_factory.mktemp("train_inputs")
    (root / "train.yaml").write_text(CONFIG, encoding="utf-8")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for argv in (["records", str(augmented_dataset), "--out", str(root / "records"), "--resolution", "16",
                      "--max-points", "256", "--generated-views", "1"],
                     ["train", str(root / "records"), "--config", str(root / "train.yaml"), "--out",
                      str(root / "run")]):
            code, out, err = _run(argv)
            assert code == 0, out + err
    finally:
        torch.set_num_threads(threads)
    assert (root / CKPT / "model.safetensors").is_file()
    return root


# ------------------------------------------------------------------------------------------------ byte edits


def flip_at(frac: float, n: int = 16) -> Callable[[Path], None]:
    def edit(p: Path) -> None:
        data = bytearray(p.read_bytes())
        at = int(len(data) * frac)
        for i in range(at, min(at + n, len(data))):
            data[i] ^= 0xFF
        p.write_bytes(bytes(data))

    return edit


def delkey(key: str) -> Callable[[dict], None]:
    def fn(d: dict) -> None:
        d.pop(key)

    return fn


def nothing(p: Path) -> None:
    return None


# ------------------------------------------------------------------------------------------------ the cases


@dataclass(frozen=True)
class Case:
    """Break ``target`` (relative to the copied base) with ``edit``, run ``argv``; ``names`` must be in the error
    line. ``argv`` may hold ``{b}`` (the copied base) and ``{out}`` (a fresh output path)."""

    id: str
    target: str
    edit: Callable[[Path], None]
    argv: tuple[str, ...]
    names: tuple[str, ...]


TRAIN = ("train", "{b}/records", "--config", "{b}/train.yaml", "--out", "{out}")
INIT = (*TRAIN, "--init", "{b}/run")
RESUME = ("train", "{b}/records", "--config", "{b}/train.yaml", "--out", "{b}/run", "--resume", "--steps", "3")
EVAL = ("eval", "{b}/run", "--records", "{b}/records", "--max-samples", "1")
INSPECT = ("inspect", "{b}/run", "--out", "{out}")


def _cases() -> list[Case]:
    cases: list[Case] = []
    # --- the training config (train --config)
    for cid, edit, names in (
        ("missing", remove, ("train.yaml",)),
        ("folder", folder, ("train.yaml",)),
        ("empty", content(""), ("train.yaml",)),
        ("not-utf8", content(b"format: dynarend.train\nname: \xff\xfe\n"), ("train.yaml",)),
        ("not-yaml", content("train: {steps: [1,\n"), ("train.yaml",)),
        ("a-list", content("- 1\n- 2\n"), ("train.yaml",)),
        ("unknown-field", content(CONFIG.replace("preset: tiny", "preset: tiny\nbogus: 1")), ("train.yaml", "bogus")),
        ("wrong-type", content(CONFIG.replace("steps: 2", "steps: many")), ("train.yaml", "steps")),
        ("zero-batch", content(CONFIG.replace("batch_size: 2", "batch_size: 0")), ("train.yaml", "batch_size")),
        ("bad-preset", content(CONFIG.replace("preset: tiny", "preset: huge")), ("train.yaml", "preset")),
        ("bad-model-field", content(CONFIG.replace("coarse_samples: 8", "coarse_sample: 8")),
         ("train.yaml", "coarse_sample")),
    ):
        cases.append(Case(f"config-{cid}", "train.yaml", edit, TRAIN, names))
    # --- the records folder (train, eval)
    for cid, target, edit, names in (
        ("index-missing", "records/index.json", remove, ("index.json",)),
        ("index-not-json", "records/index.json", content("{not json"), ("index.json",)),
        ("index-not-utf8", "records/index.json", content(b'{"format": "\xff"}'), ("index.json",)),
        ("index-folder", "records/index.json", folder, ("index.json",)),
        ("index-a-list", "records/index.json", content("[]"), ("index.json",)),
        ("index-wrong-type", "records/index.json", json_edit(setkey("total_samples", "many")),
         ("index.json", "total_samples")),
        ("index-no-shards", "records/index.json", json_edit(delkey("shards")), ("index.json", "shards")),
        ("shard-missing", "records/shard-000000.tar", remove, ("shard-000000.tar",)),
        ("shard-truncated", "records/shard-000000.tar", truncate(0.5), ("shard-000000.tar",)),
        ("shard-flipped", "records/shard-000000.tar", flip_at(0.6), ("shard-000000.tar",)),
        ("records-missing", "records", remove, ("records",)),
        ("records-a-file", "records", lambda p: (remove(p), p.write_text("x")), ("records",)),
    ):
        cases.append(Case(f"train-{cid}", target, edit, TRAIN, names))
        if cid in ("index-not-json", "index-not-utf8", "index-wrong-type", "shard-truncated", "records-missing"):
            cases.append(Case(f"eval-{cid}", target, edit, EVAL, names))
    # --- checkpoints (eval, inspect, --init, --resume)
    ck = CKPT
    for cid, target, edit, names, commands in (
        ("weights-missing", f"{ck}/model.safetensors", remove, ("model.safetensors",), (EVAL, INIT)),
        ("weights-empty", f"{ck}/model.safetensors", content(b""), ("model.safetensors",), (EVAL, INIT)),
        ("weights-truncated", f"{ck}/model.safetensors", truncate(0.5), ("model.safetensors",), (EVAL, INIT, RESUME)),
        ("weights-header-only", f"{ck}/model.safetensors", truncate(0.02), ("model.safetensors",), (EVAL,)),
        ("weights-garbage", f"{ck}/model.safetensors", content(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage}"),
         ("model.safetensors",), (EVAL, INIT)),
        ("weights-folder", f"{ck}/model.safetensors", folder, ("model.safetensors",), (EVAL,)),
        ("optimizer-truncated", f"{ck}/optimizer.safetensors", truncate(0.5), ("optimizer.safetensors",), (RESUME,)),
        ("optimizer-missing", f"{ck}/optimizer.safetensors", remove, ("optimizer.safetensors",), (RESUME,)),
        ("state-not-json", f"{ck}/state.json", content("{"), ("state.json",), (EVAL, INIT, RESUME)),
        ("state-not-utf8", f"{ck}/state.json", content(b'{"format": "\xff\xfe"}'), ("state.json",), (EVAL,)),
        ("state-a-list", f"{ck}/state.json", content("[1, 2]"), ("state.json",), (EVAL,)),
        ("state-no-job", f"{ck}/state.json", json_edit(delkey("job")), ("state.json", "job"), (EVAL, RESUME)),
        ("state-bad-model", f"{ck}/state.json", json_edit(lambda d: d["model_config"].update(d_model="wide")),
         ("state.json", "model_config"), (EVAL,)),
        ("state-model-a-list", f"{ck}/state.json", json_edit(setkey("model_config", [1])),
         ("state.json", "model_config"), (EVAL, INIT, RESUME)),
        ("state-bad-version", f"{ck}/state.json", json_edit(setkey("format_version", "two")),
         ("state.json", "format_version"), (EVAL,)),
        ("state-bad-step", f"{ck}/state.json", json_edit(setkey("step", "x")), ("state.json", "step"), (RESUME,)),
        ("latest-not-utf8", "run/checkpoints/latest", content(b"\xff\xfe\n"), ("latest",), (EVAL,)),
    ):
        for argv in commands:
            cases.append(Case(f"{argv[0]}{'-init' if argv is INIT else '-resume' if argv is RESUME else ''}-{cid}",
                              target, edit, argv, names))
    # --- the run folder (inspect, eval)
    for cid, target, edit, names, commands in (
        ("not-a-run", "run/checkpoints", remove, ("run",), (EVAL, INIT)),
        ("run-missing", "run", remove, ("run",), (EVAL, INSPECT)),
        ("run-json-not-json", "run/run.json", content("{"), ("run.json",), (EVAL, INSPECT)),
        ("run-json-not-utf8", "run/run.json", content(b'{"records": "\xff"}'), ("run.json",), (EVAL, INSPECT)),
        ("run-json-a-list", "run/run.json", content("[]"), ("run.json",), (EVAL, INSPECT)),
        ("run-json-bad-records", "run/run.json", json_edit(setkey("records", 5)), ("run.json", "records"),
         (INSPECT,)),
        ("metrics-bad-line", "run/metrics.jsonl", lambda p: p.write_text(p.read_text() + "{oops\n"),
         ("metrics.jsonl",), (INSPECT, RESUME)),
        ("metrics-not-utf8", "run/metrics.jsonl", content(b"\xff\xfe\n"), ("metrics.jsonl",), (INSPECT,)),
        ("metrics-a-list-line", "run/metrics.jsonl", content("[1]\n"), ("metrics.jsonl",), (INSPECT, RESUME)),
        ("metrics-folder", "run/metrics.jsonl", folder, ("metrics.jsonl",), (INSPECT,)),
    ):
        for argv in commands:
            cases.append(Case(f"{argv[0]}{'-init' if argv is INIT else '-resume' if argv is RESUME else ''}-{cid}",
                              target, edit, argv, names))
    return cases


CASES = [pytest.param(c, id=c.id) for c in _cases()]


@pytest.mark.parametrize("case", CASES)
def test_broken_train_input(case: Case, base: Path, tmp_path: Path) -> None:
    b = tmp_path / "b"
    shutil.copytree(base, b)
    case.edit(b / case.target)
    out = tmp_path / "outs" / "out"
    out.parent.mkdir()
    argv = [a.replace("{b}", str(b)).replace("{out}", str(out)) for a in case.argv]
    before = _hashes(tmp_path, out)
    code, stdout, stderr = _run(argv)
    text = stdout + stderr
    assert code == 1, f"exit {code}\n{text[-3000:]}"
    assert "Traceback" not in text and "internal error" not in text, text[-3000:]
    one_error_line(stderr, tuple(case.names))
    assert sorted(p.name for p in out.parent.iterdir()) == [], "leftovers beside the output"
    after = _hashes(tmp_path, out)
    if argv[-3:] == ["--resume", "--steps", "3"]:  # a resumed run may append to its own metrics
        after = {k: v for k, v in after.items() if not k.startswith("b/run/")}
        before = {k: v for k, v in before.items() if not k.startswith("b/run/")}
    assert after == before, "an input file changed"


def test_cases_are_many() -> None:
    assert len(CASES) >= 30
    assert len({c.id for c in CASES}) == len(CASES)


def test_train_without_config_uses_the_tiny_preset() -> None:
    """`dynarend train` without --config trains configs/train_tiny.yaml's job (batch 4, 600 steps), not the
    TrainConfig defaults (batch 32, 60000 steps: 10x slower)."""
    from dynarend_cli.cmd_train import default_job

    from dynarend_data.formats.train import TrainJob

    tiny = TrainJob.load(Path(__file__).resolve().parents[2] / "configs" / "train_tiny.yaml")
    job = default_job()
    assert job == tiny
    assert (job.train.batch_size, job.train.steps, job.train.rays_per_view) == (4, 600, 64)
    cfg = job.model_cfg()
    assert (cfg.coarse_samples, cfg.fine_depth_samples, cfg.fine_uniform_samples) == (16, 8, 8)
    assert job.train.losses.termination == pytest.approx(0.01)
