"""Arguments and dispatch of each command. No logic here: each ``run_*`` builds a config and calls the library."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SYNTH_FORMATS = ("ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, found {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {value}")
    return value


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed + i)")
    p.add_argument("--duration", type=float, default=10.0, help="episode length in seconds (default 10)")
    p.add_argument("--width", type=int, default=320, help="image width (default 320)")
    p.add_argument("--height", type=int, default=240, help="image height (default 240)")
    p.add_argument("--cameras", type=int, default=2, choices=range(1, 5), metavar="{1..4}",
                   help="fixed cameras: front, left_shoulder, right_shoulder, overhead (default 2)")
    p.add_argument("--wrist", action="store_true", help="add a wrist camera that moves with the gripper")
    p.add_argument("--rate", type=float, default=None, help="camera rate in Hz (default 30; 20 for rlbench)")
    p.add_argument("--robot-rate", type=float, default=100.0, help="robot state rate in Hz (default 100)")
    p.add_argument("--realistic", action="store_true",
                   help="depth noise and holes, lens distortion, stamp jitter, a 30 ms clock offset on the second "
                        "camera, dropped frames")


def add_synth(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend synth``."""
    p.add_argument("out", type=Path, help="output folder (recordings + ground_truth/)")
    p.add_argument("--format", required=True, choices=SYNTH_FORMATS, dest="fmt", help="recording format")
    p.add_argument("--episodes", type=_positive_int, default=1, help="number of episodes (default 1)")
    _add_scene_args(p)
    p.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default="16UC1",
                   help="ROS depth images: uint16 millimetres (default) or float32 metres")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def _realism(args: argparse.Namespace) -> object:
    from dynarend_data.synthetic.config import RealismConfig

    if not args.realistic:
        return RealismConfig()
    preset = RealismConfig.realistic()
    if getattr(args, "fmt", "") == "rlbench":  # simulated RLBench cameras have no lens distortion
        preset = preset.model_copy(update={"distortion": False})
    return preset


def _synth_config(args: argparse.Namespace, seed: int) -> object:
    from dynarend_data.errors import ConfigError
    from dynarend_data.synthetic.config import SynthConfig

    rate = args.rate if args.rate is not None else (20.0 if getattr(args, "fmt", "") == "rlbench" else 30.0)
    try:
        return SynthConfig(
            seed=seed,
            duration_s=args.duration,
            width=args.width,
            height=args.height,
            num_cameras=args.cameras,
            wrist_camera=args.wrist,
            camera_rate_hz=rate,
            robot_rate_hz=max(args.robot_rate, rate),
            realism=_realism(args),
        )
    except ValueError as err:
        raise ConfigError(f"synthetic episode options: {err}") from err


def run_synth(args: argparse.Namespace) -> int:
    """``dynarend synth``: write synthetic recordings and their ground truth."""
    from dynarend_data.synthetic.run import synthesize

    configs = [_synth_config(args, args.seed + i) for i in range(args.episodes)]
    report = synthesize(configs, args.out, args.fmt, depth_encoding=args.depth_encoding,  # type: ignore[arg-type]
                        overwrite=args.overwrite)
    for item in report.episodes:
        print(f"{item.episode_id}: {item.recording} ({item.frames} camera frames, {item.seconds:.1f} s to write)")
    print(f"ground truth: {report.ground_truth_dir}")
    return 0


def add_demo(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend demo``."""
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def run_demo(args: argparse.Namespace) -> int:
    """``dynarend demo``: run every stage that exists on a synthetic recording."""
    from dynarend_data.demo import run_demo as demo

    report = demo(args.out, overwrite=args.overwrite, log=lambda msg: print(msg, file=sys.stdout, flush=True))
    print()
    print(f"demo finished in {report.seconds:.1f} s; outputs in {report.out}:")
    for what, path in report.outputs:
        print(f"  {what:<28} {path}")
    return 0
