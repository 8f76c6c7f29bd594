"""The shipped demo checkpoint (issue 21): it loads, it is small, it beats a flat colour on an episode it never saw,
and its build script gives the same bytes twice."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dynarend_data.train.run import DEMO_CHECKPOINT

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "build_demo_checkpoint.py"

#: Held-out PSNR minus the constant-colour baseline measured on the test's episode (seed 0, 4 s, 6 samples) for the
#: shipped checkpoint (300 + 450 + 450 + 900 steps, rebuilt 2026-12-20 with the model's C kernels; BENCHMARKS.md):
#: +0.34 dB (21.64 vs 21.31 dB); the assertion asks for half of it. After 300 / 750 / 1200 steps it was -0.33 /
#: -0.17 / -0.16 dB, and the build before (torch's kernels) ended at +0.11 dB: a thin gain, not a wide one.
MEASURED_GAIN_DB = 0.34


def test_shipped_checkpoint_loads_and_is_small():
    from dynarend_data.model.dynarend import parameter_counts
    from dynarend_data.train.run import load_run_model

    size = sum(p.stat().st_size for p in DEMO_CHECKPOINT.iterdir())
    assert size < 5_000_000
    model, _lang, job, state, _ck = load_run_model(DEMO_CHECKPOINT)
    assert parameter_counts(model)["total"] == 242_824  # the tiny preset (docs/trainer.md)
    assert job.preset == "tiny" and state["phase"] == "pretrain"
    assert 0 not in state["built_by"]["seeds"]  # the demo's episode (seed 0) is held out of it


@pytest.fixture(scope="module")
def held_out_metrics(tmp_path_factory):
    """The shipped checkpoint on a held-out episode built like the demo's (its seed 0, 4 s instead of 10 s)."""
    import torch

    from dynarend_data.demo import DEMO_SEED, build_demo_records
    from dynarend_data.train.run import evaluate_checkpoint

    tmp = tmp_path_factory.mktemp("held_out")
    records = build_demo_records(tmp, [DEMO_SEED], synth={"duration_s": 4.0}, log=lambda _m: None)[-1][1]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return evaluate_checkpoint(DEMO_CHECKPOINT, records, samples=6)
    finally:
        torch.set_num_threads(threads)


def test_shipped_checkpoint_beats_the_constant_colour_on_a_held_out_episode(held_out_metrics):
    m = held_out_metrics
    assert m["samples"] == 6
    assert m["psnr"] - m["psnr_constant"] > MEASURED_GAIN_DB / 2, m
    assert m["depth_absrel"] < 0.08, m  # measured 0.038 (0.049 for the build before)


@pytest.mark.slow
def test_build_script_is_deterministic(tmp_path):
    def build(*args: str) -> subprocess.CompletedProcess[str]:
        r = subprocess.run([sys.executable, str(SCRIPT), "--quick", *args], capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    first = build("--asset", str(tmp_path / "a"), "--work", str(tmp_path / "wa"))
    # the same records trained again (the records' own byte stability is tests/records' business)
    build("--asset", str(tmp_path / "b"), "--work", str(tmp_path / "wb"), "--records", str(tmp_path / "wa" / "records"))
    for name in ("model.safetensors", "state.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert "sha256 " in first.stdout
    state = json.loads((tmp_path / "a" / "state.json").read_text())
    assert state["step"] == 1 and state["built_by"]["seeds"] == [1] and state["built_by"]["stages"] == [2, 1]
    assert "tmp" not in json.dumps(state["job"])  # no path of the build machine in the asset
