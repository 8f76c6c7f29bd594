"""Feedback on long commands: a rich bar and "what happens next" lines on a terminal, nothing but results in CI.

The commands run in a real pseudo-terminal (``pty``), as a person would run them, and again with ``CI=1``.
"""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import sys
from pathlib import Path

import pytest

from dynarend_data.progress import StepProgress, note, track

CLI = [sys.executable, "-m", "dynarend_cli"]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "DYNAREND_NO_PROGRESS")}
    return {**env, "TERM": "xterm-256color", "COLUMNS": "140", **extra}


def _in_terminal(args: list[str], timeout: float = 300) -> tuple[int, str]:
    """Run ``args`` with stdout and stderr on a pseudo-terminal; return the exit code and everything shown."""
    master, slave = pty.openpty()
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=_env(), close_fds=True)
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], timeout)
        if not ready:
            proc.kill()
            pytest.fail(f"{args}: no output for {timeout} s")
        try:
            data = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return proc.wait(timeout=60), b"".join(chunks).decode("utf-8", "replace")


@pytest.fixture(scope="module")
def records(augmented_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    out = tmp_path_factory.mktemp("progress") / "rec"
    build_records(RecordsConfig(resolution=32, max_points=1000, generated_views=1), augmented_dataset, out)
    return out


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.config import TrainConfig

    job = TrainJob(preset="tiny", model=dict(coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4),
                   train=TrainConfig(steps=3, batch_size=2, warmup_steps=1, log_every=1, eval_samples=1,
                                     checkpoint_every=3, rays_per_view=16, device="cpu"))
    path = tmp_path_factory.mktemp("progress_cfg") / "train.json"
    job.save(path)
    return path


def test_step_progress_draws_step_fields_rate_and_eta_on_a_terminal() -> None:
    from rich.console import Console

    buf = io.StringIO()
    with StepProgress("training", 10, start=2, enabled=True,
                      console=Console(file=buf, force_terminal=True, width=140)) as bar:
        for step in range(3, 6):
            bar.update(step, loss=0.25 / step)
    shown = buf.getvalue()
    assert "training" in shown and "5/10" in shown and "loss 0.05" in shown and "ETA" in shown
    assert "steps/s" in shown
    with StepProgress("training", 10, enabled=False) as quiet:  # CI: nothing at all
        quiet.update(3, loss=1.0)
    assert quiet._bar is None


def test_quiet_without_a_terminal(capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("DYNAREND_NO_PROGRESS", raising=False)
    note("loading the model")  # captured stderr is not a terminal
    assert list(track([1, 2], "x")) == [1, 2]
    assert capsys.readouterr() == ("", "")


@pytest.mark.slow
def test_train_eval_validate_show_progress_in_a_terminal_and_only_results_in_ci(
        records: Path, config: Path, tmp_path: Path) -> None:
    code, shown = _in_terminal([*CLI, "train", str(records), "--config", str(config), "--out", str(tmp_path / "r")])
    assert code == 0, shown
    assert "... opening records" in shown and "verifying the shard checksums" in shown
    assert "... building the model" in shown and "... evaluating 1 held-out sample(s)" in shown
    assert "training" in shown and "3/3" in shown and "loss" in shown and "ETA" in shown  # the bar
    assert "step 3/3 loss" in shown  # the results are still printed

    res = subprocess.run([*CLI, "train", str(records), "--config", str(config), "--out", str(tmp_path / "ci")],
                         capture_output=True, text=True, env=_env(CI="1"), timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stderr == "" and "..." not in res.stdout and "ETA" not in res.stdout
    assert "step 3/3 loss" in res.stdout

    code, shown = _in_terminal([*CLI, "eval", str(tmp_path / "r"), "--records", str(records)])
    assert code == 0, shown
    assert "... loading the model of" in shown and "evaluating" in shown and "psnr" in shown.lower()

    code, shown = _in_terminal([*CLI, "validate", str(records)])
    assert "... checking the records" in shown, shown
    res = subprocess.run([*CLI, "validate", str(records)], capture_output=True, text=True, env=_env(CI="1"),
                         timeout=300, check=False)
    assert res.returncode == code and "..." not in res.stdout + res.stderr
