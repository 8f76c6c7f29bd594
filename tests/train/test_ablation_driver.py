"""The pretraining ablation driver (benchmarks/ablation_pretraining.py, issue 21) at its smallest settings."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytestmark = pytest.mark.integration

DRIVER = Path(__file__).resolve().parents[2] / "benchmarks" / "ablation_pretraining.py"


def _driver() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ablation_pretraining", DRIVER)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


SMALL = ["--seeds", "0", "--families", "push", "--episodes", "2", "--held-out", "1", "--duration", "3",
         "--width", "48", "--height", "36", "--camera-rate", "4", "--every", "2", "--resolution", "16",
         "--max-points", "1024", "--generated-views", "1", "--frames", "2", "--pretrain-steps", "2",
         "--finetune-steps", "2", "--batch-size", "2", "--rays", "8", "--samples", "4", "2", "2", "--quiet"]


def test_driver_writes_a_table_of_every_arm_with_finite_figures_and_resumes_from_its_cache(tmp_path: Path) -> None:
    mod = _driver()
    out = tmp_path / "abl"
    doc = mod.main(["--out", str(out), *SMALL])
    arms = ["scratch", "real", "generated", "generated_nopred"]
    assert list(doc["summary"]) == arms
    # the held-out episode is the family's last one, and no finetuning or pretraining run trained on it
    assert doc["split"] == {"train": ["push_00"], "held_out": ["push_01"]}
    for arm in arms:
        for m in ("trans_err_m", "rot_err_deg", "gripper_acc", "success"):
            s = doc["summary"][arm][m]
            assert s["n"] == 1 and all(math.isfinite(s[k]) for k in ("mean", "std", "min", "max"))
            assert s["min"] <= s["mean"] <= s["max"]
        assert 0 <= doc["summary"][arm]["success"]["mean"] <= 1
        assert 0 <= doc["summary"][arm]["gripper_acc"]["mean"] <= 1
        rows = doc["per_sample"][arm]["0"]
        assert len(rows) == doc["per_seed"][arm]["0"]["samples"] >= 1
        # success is the conjunction of the three thresholds, per sample
        for r in rows:
            want = r["trans_err_m"] < 0.02 and r["rot_err_deg"] < 10.0 and r["gripper_ok"] == 1.0
            assert r["success"] == float(want)
    md = (out / "ablation.md").read_text()
    table = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(table) == 1 + 4 + 2  # header, one row per arm, the two no-model baselines
    assert [row.split(" | ")[0] for row in table[1:5]] == [f"| {mod.ARM_LABELS[arm]}" for arm in arms]
    for row in table[1:]:
        figures = [c.split(" ")[0] for c in row.strip("| ").split(" | ")[1:] if c != "-"]
        assert len(figures) >= 3 and all(math.isfinite(float(f)) for f in figures), row
    base = doc["baselines"]
    assert 0 <= base["nn_gripper_acc"] <= 1 and base["nn_trans_err_m"] >= 0 and base["mode_rot_err_deg"] >= 0
    assert json.loads((out / "ablation.json").read_text())["summary"] == doc["summary"]
    for run in ("scratch/finetune", "real/pretrain", "real/finetune", "generated/pretrain",
                "generated_nopred/pretrain"):
        assert (out / "runs" / "seed0" / run / "ablation_done.json").is_file()
    # the no-prediction arm's pretraining really ran with the prediction weight at 0, the others at 1
    cfg = json.loads((out / "runs" / "seed0" / "generated_nopred" / "pretrain" / "config.json").read_text())
    assert cfg["train"]["losses"]["pred"] == 0.0
    cfg = json.loads((out / "runs" / "seed0" / "generated" / "pretrain" / "config.json").read_text())
    assert cfg["train"]["losses"]["pred"] == 1.0
    # a rerun reads every stage and run from the cache (no marker or checkpoint rewritten), same figures
    cached = sorted(p for p in out.rglob("*") if p.is_file() and p.suffix in (".json", ".safetensors")
                    and p.name not in ("ablation.json", "heldout_eval.json"))
    before = {p: p.stat().st_mtime_ns for p in cached}
    again = mod.main(["--out", str(out), *SMALL])
    assert again["summary"] == doc["summary"]
    assert {p: p.stat().st_mtime_ns for p in cached} == before
    # --report-only trains nothing: a seed not run yet is left out, the finished one is reported as before
    partial = mod.main(["--out", str(out), *SMALL, "--seeds", "0", "1", "--report-only"])
    assert partial["summary"] == doc["summary"]
    assert not (out / "runs" / "seed1").exists()
