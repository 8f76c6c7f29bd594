"""Batch pipeline speed: the local executor at 1 and 2 workers on 4 recordings, beside plain serial stage calls.

Inputs: 4 synthetic recordings (ROS1, ROS2 sqlite3, ROS2 mcap, bare MCAP), each `--duration` s of 2 fixed RGB-D
cameras at 10 Hz (`--width` x `--height`) and robot state at 100 Hz. Stages: ingest (defaults), keyframe
(defaults), augment with generator `none` (`--trajectories` x `--frames` warped views at `--resolution`), records
(every frame, `--resolution`, up to 4 generated views per sample).

- peer: the four stage functions called one after the other on one dataset holding all 4 recordings (what a user
  would script without `dynarend run`): `run_ingest`, `run_keyframes`, `run_augment`, `build_records(workers=2)`,
  in this process with `OMP_NUM_THREADS=1` (unless set), the math-library threading of the pipeline's workers.
- ours: `dynarend run` (local executor) with `--workers 1` and `--workers 2`, each into a fresh output folder; the
  speed-up is the 1-worker wall time over the 2-worker one. The two runs' records are checked to be byte-identical.
- ratio: processing time over recording time, (a) of one recording alone (one task: its stages run one after the
  other; records uses both cores) and (b) of the 4-recording batch at 2 workers; with the per-stage split of (a).
  Below 1 is faster than real time.

Run: .venv/bin/python benchmarks/bench_pipeline.py [--duration 10] [--width 320 --height 240]
     [--trajectories 1 --frames 6 --resolution 128]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

import yaml

FORMATS = ("ros1", "ros2-sqlite", "ros2-mcap", "mcap")


def synth(root: Path, args: argparse.Namespace) -> Path:
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    rec = root / "recordings"
    for i, fmt in enumerate(FORMATS):
        cfg = SynthConfig(seed=i, episode_id=f"rec{i}", duration_s=args.duration, width=args.width,
                          height=args.height, num_cameras=2, camera_rate_hz=10.0, robot_rate_hz=100.0)
        synthesize([cfg], rec / f"{i}_{fmt}", fmt)
    return rec


def stages(args: argparse.Namespace) -> dict[str, dict[str, object]]:
    return {
        "ingest": {},
        "keyframe": {},
        "augment": {"trajectories": args.trajectories, "frames": args.frames, "resolution": args.resolution,
                    "generator": "none"},
        "records": {"resolution": args.resolution, "generated_views": 4},
    }


def job_file(root: Path, name: str, sources: list[str], args: argparse.Namespace) -> Path:
    path = root / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "sources": sources, "stages": stages(args), "output": name}))
    return path


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


CPU: dict[str, float] = {}


def run_ours(job: Path, workers: int) -> tuple[float, object]:
    from dynarend_data.pipeline import RunOptions, load_job, run_job

    c0, t0 = cpu_seconds(), time.perf_counter()
    result = run_job(load_job(job), RunOptions(workers=workers, progress=False))
    wall = time.perf_counter() - t0
    CPU[job.stem] = cpu_seconds() - c0
    assert result.exit_code == 0, result.report
    return wall, result.report


def run_peer(rec: Path, out: Path, args: argparse.Namespace) -> float:
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    st = stages(args)
    c0, t0 = cpu_seconds(), time.perf_counter()
    run_ingest(IngestConfig(), [rec], out / "dataset")
    run_keyframes(KeyframeConfig(), out / "dataset")
    run_augment(AugmentConfig(**st["augment"]), out / "dataset")  # type: ignore[arg-type]
    build_records(RecordsConfig(**st["records"]), out / "dataset", out / "records", workers=2)  # type: ignore[arg-type]
    CPU["peer"] = cpu_seconds() - c0
    return time.perf_counter() - t0


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--trajectories", type=int, default=1)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    args = ap.parse_args()
    os.environ.setdefault("DYNAREND_NO_PROGRESS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # the peer gets the threading the pipeline's workers use
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; load average at start {os.getloadavg()[0]:.1f}")
    print(f"4 recordings: {args.duration:g} s, 2 cameras {args.width}x{args.height} @ 10 Hz, robot 100 Hz; "
          f"augment {args.trajectories}x{args.frames} views at {args.resolution}, generator none; records every "
          f"frame at {args.resolution}")
    try:
        rec = synth(root, args)
        peer = run_peer(rec, root / "peer", args)
        w1, _ = run_ours(job_file(root, "w1", ["recordings"], args), 1)
        w2, rep2 = run_ours(job_file(root, "w2", ["recordings"], args), 2)
        same = tree(root / "w1" / "records") == tree(root / "w2" / "records")
        one, rep1 = run_ours(job_file(root, "one", [f"recordings/0_{FORMATS[0]}"], args), 1)
        rows = [("peer: serial stage calls, one dataset", peer, "peer"), ("ours: dynarend run --workers 1", w1, "w1"),
                ("ours: dynarend run --workers 2", w2, "w2")]
        print(f"{'4 recordings':<42} {'wall s':>8} {'cpu s':>8} {'cores busy':>10}")
        for name, t, key in rows:
            print(f"{name:<42} {t:8.1f} {CPU[key]:8.1f} {CPU[key] / t:10.2f}")
        print(f"speed-up 2 workers over 1: {w1 / w2:.2f}x; over the serial peer: {peer / w2:.2f}x; records of the "
              f"1- and 2-worker runs byte-identical: {same}")
        total = 4 * args.duration
        print(f"processing / recording time: one recording alone {one / args.duration:.2f} ({one:.1f} s for "
              f"{args.duration:g} s), the batch at 2 workers {w2 / total:.2f} ({w2:.1f} s for {total:g} s)")
        per = {s.stage: s.seconds for s in rep1.recordings[0].stages}  # type: ignore[attr-defined]
        print("  one recording, per stage (s per recorded s): " + ", ".join(
            f"{k} {v:.1f} s ({v / args.duration:.2f})" for k, v in per.items()))
        rest = one - per.get("augment", 0.0)
        print(f"  one recording without the augment stage (ingest + keyframe + records + overhead): "
              f"{rest / args.duration:.2f}")
        samples = rep2.samples  # type: ignore[attr-defined]
        print(f"  batch: {samples} samples in {rep2.shards} shards; load average at end "  # type: ignore[attr-defined]
              f"{os.getloadavg()[0]:.1f}")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
