"""``dynarend export DATASET --to {ply,colmap,rerun}``: arguments and dispatch only (``dynarend_data.export``)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_export", "run_export"]


def add_export(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend export``."""
    p.add_argument("dataset", type=Path, metavar="DATASET", help="a dataset folder (dataset.json), keyframed")
    p.add_argument("--to", required=True, choices=("ply", "colmap", "rerun"),
                   help="ply: fused cloud per keyframe; colmap: cameras + posed keyframe images + points per "
                        "episode; rerun: one .rrd recording (needs dynarend-data[rerun])")
    p.add_argument("--out", type=Path, required=True, metavar="PATH",
                   help="output folder (ply, colmap) or .rrd file (rerun)")
    p.add_argument("--episode", default=None, metavar="ID", help="only this episode")
    p.add_argument("--voxel-size", type=float, default=0.005, metavar="M",
                   help="voxel size of clouds fused here (when augment has not written cloud.ply); default 0.005")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="rerun: log images of every N-th frame (keyframes always); default 1")
    p.add_argument("--overwrite", action="store_true", help="replace existing output")


def run_export(args: argparse.Namespace) -> int:
    """``dynarend export``: write the export and print a summary."""
    from dynarend_data.errors import ExportError

    if args.voxel_size <= 0:
        raise ExportError(f"--voxel-size: expected a positive size in metres, found {args.voxel_size}")
    if args.to == "ply":
        from dynarend_data.export.ply import export_ply

        report = export_ply(args.dataset, args.out, episode=args.episode, voxel_size=args.voxel_size)
    elif args.to == "colmap":
        from dynarend_data.export.colmap import export_colmap

        report = export_colmap(args.dataset, args.out, episode=args.episode, voxel_size=args.voxel_size,
                               overwrite=args.overwrite)
    else:
        from dynarend_data.export.rerun import export_rerun

        report = export_rerun(args.dataset, args.out, episode=args.episode, every=args.every,
                              overwrite=args.overwrite)
    print(report.summary())
    return 0
