"""Arguments and dispatch of each command. No logic here: each ``run_*`` builds a config and calls the library."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SYNTH_FORMATS = ("ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench")


def positive_int(text: str) -> int:
    """Argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, found {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {value}")
    return value


def _option_error(err: ValueError) -> str:
    """One line for an invalid option: pydantic's field errors as 'field x: msg (found y)', else the message."""
    from pydantic import ValidationError as PydanticValidationError

    from dynarend_data.formats.base import describe_validation_error

    if isinstance(err, PydanticValidationError):
        return describe_validation_error(err)
    return " ".join(str(err).split())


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
    p.add_argument("--episodes", type=positive_int, default=1, help="number of episodes (default 1)")
    p.add_argument("--task", dest="layout", default="pick_and_place", choices=("pick_and_place", "stack", "push",
                                                                              "open_box"),
                   help="task family: pick_and_place (default), stack, push, open_box; layouts, sizes and colours "
                        "vary by seed (docs/synthetic_tasks.md)")
    _add_scene_args(p)
    p.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default="16UC1",
                   help="ROS depth images: uint16 millimetres (default) or float32 metres")
    p.add_argument("--layout", dest="driver_layout", default="dynarend",
                   choices=("dynarend", "realsense-ros", "realsense-ros-unaligned", "azure-kinect", "orbbec", "plain",
                            "librealsense"),
                   help="ROS topic layout: dynarend (default), an RGB-D driver's topics, frames and extrinsics, or "
                        "librealsense (the RealSense Viewer's .bag: one camera, no robot; ros1, ros2-mcap, "
                        "ros2-sqlite)")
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
            driver_layout=getattr(args, "driver_layout", "dynarend"),
            layout=getattr(args, "layout", "pick_and_place"),
        )
    except ValueError as err:
        raise ConfigError(f"synthetic episode options: {_option_error(err)}") from err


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
    if report.metrics:
        m = report.metrics
        print(f"final held-out metrics of the short training run: PSNR {m.get('eval_psnr', float('nan')):.2f} dB "
              f"(constant-colour baseline {m.get('eval_psnr_constant', float('nan')):.2f} dB), depth AbsRel "
              f"{m.get('eval_depth_absrel', float('nan')):.3f}")
    if report.headline():
        print(report.headline())
    return 0


def _floats(text: str, flag: str) -> tuple[float, ...]:
    from dynarend_data.errors import ConfigError

    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"{flag}: expected comma-separated numbers, found {text!r}") from None


def add_ingest(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend ingest``."""
    p.add_argument("sources", nargs="+", type=Path, metavar="SOURCE",
                   help="recordings (.bag, .mcap, ROS2 bag folders, RLBench episode folders) or folders of them")
    p.add_argument("--out", type=Path, help="dataset folder to create")
    p.add_argument("--topics", type=Path, metavar="MAP.yaml", help="topic map (default: proposed from the recording)")
    p.add_argument("--print-topics", action="store_true", help="print the proposed topic map of each recording, stop")
    p.add_argument("--rate", type=float, metavar="HZ",
                   help="resample onto a fixed rate instead of the reference camera (RLBench: its frame rate, 20)")
    p.add_argument("--tolerance-ms", type=float, help="max image stamp offset when matching (default half a period)")
    p.add_argument("--clock-offsets", choices=("report", "correct"),
                   help="report (default) or subtract a detected constant clock offset between streams")
    p.add_argument("--calib", type=Path, action="append", default=[], metavar="FILE",
                   help="calibration file (kalibr camchain, easy_handeye, 4x4 matrix, COLMAP model); repeatable")
    p.add_argument("--instruction", help="language instruction (overrides the recording's)")
    p.add_argument("--undistort", action="store_true", help="undistort images; stored intrinsics have no distortion")
    p.add_argument("--cameras", help="RLBench: comma-separated cameras to keep (default all)")
    p.add_argument("--markers", help="manual keyframe markers: comma-separated seconds after the first frame")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")


def run_ingest(args: argparse.Namespace) -> int:
    """``dynarend ingest``: recordings -> dataset."""
    from dynarend_data.errors import ConfigError
    from dynarend_data.ingest.run import IngestConfig, find_recordings
    from dynarend_data.ingest.run import run_ingest as ingest
    from dynarend_data.ingest.topics import TopicMap

    if args.print_topics:
        from dynarend_data.ingest.rosbag import propose_for_recording

        for rec in find_recordings(args.sources):
            print(f"# {rec.path} ({rec.kind})")
            if rec.kind == "rlbench":
                print("# RLBench episodes need no topic map")
                continue
            print(propose_for_recording(rec.path).to_yaml())
        return 0
    if args.out is None:
        raise ConfigError("--out DATASET is required (unless --print-topics)")
    tmap = TopicMap.load(args.topics) if args.topics else None
    try:
        cfg = IngestConfig(
            topic_map=tmap, rate_hz=args.rate, tolerance_ms=args.tolerance_ms, clock_offsets=args.clock_offsets,
            calibration_files=tuple(str(p) for p in args.calib), instruction=args.instruction,
            undistort=args.undistort, cameras=tuple(args.cameras.split(",")) if args.cameras else None,
            markers_s=_floats(args.markers, "--markers") if args.markers else (),
            overwrite=args.overwrite,
        )
    except ValueError as err:
        raise ConfigError(f"ingest options: {_option_error(err)}") from err
    report = ingest(cfg, args.sources, args.out, log=lambda m: print(m, file=sys.stderr))
    if tmap is None:  # say which topics were read, once per distinct proposed map
        shown: set[str] = set()
        for eid, used in report.topic_maps.items():
            text = used.to_yaml()
            if text not in shown:
                shown.add(text)
                print(f"# topic map proposed for {eid} (save it, edit it, pass it with --topics):\n{text}")
    for ep in report.episodes:
        print(f"{ep.id}: {ep.frame_count} frames from {ep.source}")
    if report.warnings:
        print(f"{len(report.warnings)} warning(s), see above")
    print(f"dataset: {report.out}")
    return 0


def workspace_option(text: str, flag: str) -> object:
    """The ``--workspace`` value parsed (``auto``, ``peract`` or bounds); a ConfigError naming ``flag`` otherwise."""
    from dynarend_data.errors import ConfigError
    from dynarend_data.geometry.workspace import parse_workspace

    try:
        return parse_workspace(text)
    except ValueError as err:
        raise ConfigError(f"{flag}: {str(err).removeprefix('workspace: ')}") from None


def add_augment(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend augment``."""
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset with keyframes (dynarend keyframe)")
    p.add_argument("--trajectories", type=positive_int, default=4, help="trajectories per keyframe (default 4)")
    p.add_argument("--frames", type=int, default=25, help="poses per trajectory (default 25)")
    p.add_argument("--max-angle", type=float, default=30.0, help="largest azimuth/elevation offset, degrees (30)")
    p.add_argument("--generator", default="none",
                   help="novel-view generator that fills the holes (default none: warped views as is; "
                        "built-ins opencv-inpaint, diffusers-inpaint, see3d; `dynarend plugins` lists all)")
    p.add_argument("--generator-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="argument of the generator, repeatable (e.g. method=ns, model=DIR_OR_HUB_ID)")
    p.add_argument("--depth", default="none",
                   help="depth estimator of the completed views (default none: the warped depth; built-ins "
                        "rendered, depth-anything-v2)")
    p.add_argument("--depth-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="argument of the depth estimator, repeatable (e.g. model=DIR_OR_HUB_ID)")
    p.add_argument("--teacher", default="none",
                   help="semantic feature teacher of the keyframes' real views (default none; built-ins dinov2, "
                        "radio)")
    p.add_argument("--teacher-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="argument of the feature teacher, repeatable (e.g. model=DIR_OR_HUB_ID)")
    p.add_argument("--resolution", type=int, default=256, help="rendered views are N x N (default 256)")
    p.add_argument("--base-camera", default="random", help="camera each trajectory starts at (default random)")
    p.add_argument("--center", choices=("cloud", "workspace"), default="cloud", help="orbit centre (default cloud)")
    p.add_argument("--workspace", default="auto", metavar="auto|peract|x0,y0,z0,x1,y1,z1",
                   help="crop box of the fused clouds (base frame, metres): auto (default: fitted to the first "
                        "keyframe, or PerAct's box when the scene lies in it), peract, or explicit bounds")
    p.add_argument("--up", default=None, metavar="X,Y,Z",
                   help="the world's up direction in the base frame, which the orbits turn about (default 0,0,1, or "
                        "0,-1,0 when the base frame is a camera's optical frame, as in camera-only recordings; "
                        "0,-1,0 for a y-down world)")
    p.add_argument("--voxel-size", type=float, default=0.005, help="voxel size of the fused cloud in m (0 = off)")
    p.add_argument("--splat-method", choices=("footprint", "pullpush"), default="pullpush",
                   help="renderer of the warped views: z-buffer + pull-push hole filling (default; 123 vs 17 views/s "
                        "on 2 cores, PSNR -0.04 dB) or footprint splats (fewer holes in close-ups seen from the "
                        "side, more coverage below 128 px; BENCHMARKS.md)")
    p.add_argument("--layout", choices=("default", "see3d"), default="default",
                   help="see3d: also write See3D's input layout (ref + warp_NN.png + mask_NN.png)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--on-error", choices=("raise", "skip"), default="raise",
                   help="skip: record a keyframe that fails (e.g. empty cloud) and go on")
    p.add_argument("--device", default="cpu", help="torch device of the renderer (cpu, cuda)")
    p.add_argument("--overwrite", action="store_true", help="redo every trajectory (default: resume)")


def run_augment(args: argparse.Namespace) -> int:
    """``dynarend augment``: fused clouds and warped perturbed-pose views per keyframe."""
    from pydantic import ValidationError as PydanticValidationError

    from dynarend_data.augment.stage import AugmentConfig
    from dynarend_data.augment.stage import run_augment as augment
    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error
    from dynarend_data.plugins import parse_plugin_args

    workspace = workspace_option(args.workspace, "--workspace")
    up = None if args.up is None else _floats(args.up, "--up")
    if up is not None and len(up) != 3:
        raise ConfigError(f"--up: expected three comma-separated numbers such as 0,0,1, found {args.up!r}")
    try:
        cfg = AugmentConfig(
            trajectories=args.trajectories, frames=args.frames, max_angle_deg=args.max_angle,
            generator=args.generator, resolution=args.resolution, base_camera=args.base_camera, center=args.center,
            workspace=workspace, up=up,
            voxel_size=args.voxel_size or None, layout=args.layout, seed=args.seed, on_error=args.on_error,
            splat_method=args.splat_method,
            device=args.device,
            generator_args=parse_plugin_args(args.generator_arg, "--generator-arg"),
            depth=args.depth, depth_args=parse_plugin_args(args.depth_arg, "--depth-arg"),
            teacher=args.teacher, teacher_args=parse_plugin_args(args.teacher_arg, "--teacher-arg"),
        )
    except PydanticValidationError as err:
        raise ConfigError(f"augment options: {describe_validation_error(err)}") from err
    except ValueError as err:
        raise ConfigError(f"augment options: {err}") from err
    report = augment(cfg, args.dataset, overwrite=args.overwrite, log=lambda m: print(m, file=sys.stderr))
    print(report.summary())
    print(f"outputs: {args.dataset / 'augment'}")
    return 1 if report.failures else 0
