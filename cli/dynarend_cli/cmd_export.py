"""``dynarend export DATASET --to {ply,colmap,rerun,lerobot}``: arguments and dispatch (``dynarend_data.export``)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_export", "run_export"]


def add_export(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend export``."""
    p.add_argument("dataset", type=Path, metavar="DATASET", help="a dataset folder (dataset.json), keyframed")
    p.add_argument("--to", required=True, choices=("ply", "colmap", "rerun", "lerobot"),
                   help="ply: fused cloud per keyframe; colmap: cameras + posed keyframe images + points per "
                        "episode; rerun: one .rrd recording (needs dynarend-data[rerun]); lerobot: one LeRobot "
                        "dataset folder with depth and calibration (needs dynarend-data[lerobot]; docs/lerobot.md)")
    p.add_argument("--out", type=Path, required=True, metavar="PATH",
                   help="output folder (ply, colmap, lerobot) or .rrd file (rerun)")
    p.add_argument("--episode", default=None, metavar="ID", help="only this episode")
    p.add_argument("--voxel-size", type=float, default=0.005, metavar="M",
                   help="voxel size of clouds fused here (when augment has not written cloud.ply); default 0.005")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="rerun: log images of every N-th frame (keyframes always); default 1")
    p.add_argument("--lerobot-version", default="3.0", choices=("3.0", "2.1"),
                   help="lerobot: the dataset layout (default 3.0)")
    p.add_argument("--fps", type=int, default=None, metavar="N",
                   help="lerobot: the integer frame rate written (default the episodes' rate, rounded)")
    p.add_argument("--vcodec", default="h264", choices=("libsvtav1", "h264", "libx264", "hevc", "libx265"),
                   help="lerobot: video codec (default h264 with yuv444p, crf 13: >= 40 dB PSNR; LeRobot's own "
                        "default: --vcodec libsvtav1 --pix-fmt yuv420p --crf 30)")
    p.add_argument("--crf", type=int, default=13, metavar="N",
                   help="lerobot: constant rate factor (default 13; LeRobot's 30; lower keeps more detail)")
    p.add_argument("--pix-fmt", default="yuv444p", choices=("yuv420p", "yuv444p"),
                   help="lerobot: pixel format (default yuv444p, h264 only, as LeRobot allows; LeRobot's yuv420p)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output")


def run_export(args: argparse.Namespace) -> int:
    """``dynarend export``: write the export and print a summary."""
    from dynarend_data.errors import ExportError

    if args.voxel_size <= 0:
        raise ExportError(f"--voxel-size: expected a positive size in metres, found {args.voxel_size}")
    if args.to == "ply":
        from dynarend_data.export.ply import export_ply

        report = export_ply(args.dataset, args.out, episode=args.episode, voxel_size=args.voxel_size,
                            overwrite=args.overwrite)
    elif args.to == "colmap":
        from dynarend_data.export.colmap import export_colmap

        report = export_colmap(args.dataset, args.out, episode=args.episode, voxel_size=args.voxel_size,
                               overwrite=args.overwrite)
    elif args.to == "lerobot":
        from dynarend_data.export.lerobot import export_lerobot

        report = export_lerobot(args.dataset, args.out, episode=args.episode, version=args.lerobot_version,
                                fps=args.fps, vcodec=args.vcodec, crf=args.crf, pix_fmt=args.pix_fmt,
                                overwrite=args.overwrite)
    else:
        from dynarend_data.export.rerun import export_rerun

        report = export_rerun(args.dataset, args.out, episode=args.episode, every=args.every,
                              overwrite=args.overwrite)
    print(report.summary())
    return 0
