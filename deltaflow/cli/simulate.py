"""``deltaflow simulate OUT_DIR --logs K --frames F --seed S [--preset NAME] [--format av2|waymo|waymo-v2|nuscenes|truckscenes|zod|kitti]``: synthetic logs."""
from __future__ import annotations

import argparse
from pathlib import Path

ZOD_VERSIONS = ("mini", "full")
FORMATS = ["av2", "waymo", "waymo-v2", "nuscenes", "truckscenes", "zod", "kitti"]
DEFAULT_PRESET = {"av2": "av2", "waymo": "waymo", "waymo-v2": "waymo", "nuscenes": "av2", "truckscenes": "av2", "zod": "av2",
                  "kitti": "hdl64"}


def register(subparsers) -> None:
    from deltaflow.sim.presets import list_presets

    p = subparsers.add_parser(
        "simulate", help="write synthetic LiDAR logs in the Argoverse 2 sensor layout (10 Hz), or --format waymo",
        description="Procedural street scenes ray-cast by a rotating multi-beam LiDAR, written as "
                    "OUT_DIR/<log_id>/ exactly like raw AV2 sensor logs (sweeps, poses, calibration, "
                    "cuboids, map). OUT_DIR is what `deltaflow preprocess av2` takes. Sweeps are 100 ms apart. "
                    "--format waymo writes Waymo Open v1.4 scene-flow TFRecords instead (`deltaflow preprocess waymo`); "
                    "--format nuscenes a nuScenes dataroot (JSON tables, samples/ and sweeps/ LIDAR_TOP .pcd.bin at "
                    "20 Hz, keyframes with boxes at 2 Hz; `deltaflow preprocess nuscenes`); --format truckscenes a MAN "
                    "TruckScenes dataroot (LIDAR_LEFT and LIDAR_RIGHT .pcd at 10 Hz, keyframes with boxes at 2 Hz; "
                    "`deltaflow preprocess truckscenes`); --format zod a ZOD Sequences root (VLS-128 .npy scans at 10 Hz, "
                    "ego motion, one annotated keyframe; `deltaflow preprocess zod`); --format kitti SemanticKITTI "
                    "sequences (OUT_DIR/00, 01, …: velodyne/, labels/, cam0 poses.txt, calib.txt, times.txt; "
                    "`deltaflow preprocess kitti`).")
    p.add_argument("out_dir", type=Path, help="folder to write the raw logs to (one AV2-layout folder per log)")
    p.add_argument("--logs", type=int, default=2, help="number of logs (default 2)")
    p.add_argument("--frames", type=int, default=150, help="sweeps per log (default 150 = 15 s; nuscenes: 7.5 s at 20 Hz)")
    p.add_argument("--seed", type=int, default=0, help="the same seed gives the same logs, byte for byte")
    p.add_argument("--format", default="av2", choices=FORMATS,
                   help="av2 (default): raw AV2 sensor logs; waymo: Waymo Open v1.4 scene-flow TFRecords "
                        "(segment-<id>_with_camera_labels.tfrecord, TOP LiDAR range images, flow labels, boxes); "
                        "waymo-v2: the same in the v2 Parquet layout (<tag>/<id>.parquet, flow in lidar_flow/); "
                        "nuscenes: a nuScenes dataroot, --logs scenes of --frames sweeps at 20 Hz each (every 10th a "
                        "keyframe), the preset's street seen by an HDL-32E-like LIDAR_TOP; truckscenes: a MAN TruckScenes "
                        "dataroot, --logs scenes of --frames 10 Hz sweeps of two side LiDARs (every 5th a keyframe); zod: a ZOD Sequences root, --logs sequences of --frames 10 Hz "
                        "scans of the VLS-128 and two short-range LiDARs (one annotated keyframe each); kitti: SemanticKITTI "
                        "sequences in KITTI's conventions (camera-frame poses, Tr in calib.txt, moving classes "
                        "252-259), the hdl64 preset by default")
    p.add_argument("--version", default=None, choices=["v1.0-mini", "v1.0-trainval", *ZOD_VERSIONS],
                   help="--format nuscenes/truckscenes: the table version to write; scenes take its official scene names, "
                        "train and val alternately (default v1.0-mini); --format zod: mini (default) or full")
    p.add_argument("--preset", default=None, choices=list_presets(),
                   help="LiDAR rig and scene (default: av2; waymo for --format waymo, hdl64 for --format kitti)")
    p.add_argument("--motion-distortion", action="store_true",
                   help="rolling shutter: per-point firing times in offset_ns, moving agents rendered at them")
    p.add_argument("--randomise", action="store_true",
                   help="av2 format: every log with its own sensor and traffic drawn around the preset (beams and "
                        "returns lost, range noise, point density, mounting height, moving-object mix; "
                        "deltaflow.sim.randomise), recorded in the manifest")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for logs and CI)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from deltaflow.sim.config import FRAME_INTERVAL_NS
    from deltaflow.sim.randomise import DomainRandomisation
    from deltaflow.sim.simulate import MANIFEST_NAME, simulate_dataset

    if args.preset is None:
        args.preset = DEFAULT_PRESET[args.format]
    zod_version = args.version in ZOD_VERSIONS
    if args.version is not None and zod_version != (args.format == "zod"):
        raise ValueError(f"--version {args.version} is not a version of --format {args.format} "
                         f"({'mini or full' if args.format == 'zod' else 'v1.0-mini or v1.0-trainval'})")
    if args.version is None:
        args.version = "mini" if args.format == "zod" else "v1.0-mini"
    if args.randomise and args.format != "av2":
        raise ValueError(f"--randomise is for --format av2 (the logs any training reads), not {args.format}")
    if args.format in ("waymo", "waymo-v2"):
        return _run_waymo(args)
    if args.format == "nuscenes":
        return _run_nuscenes(args)
    if args.format == "truckscenes":
        return _run_truckscenes(args)
    if args.format == "zod":
        return _run_zod(args)
    if args.format == "kitti":
        return _run_kitti(args)
    dirs = simulate_dataset(args.out_dir, args.logs, args.frames, seed=args.seed, preset=args.preset,
                            motion_distortion=True if args.motion_distortion else None,
                            progress=not args.no_progress, randomise=DomainRandomisation() if args.randomise else None)
    print(f"wrote {len(dirs)} log(s) × {args.frames} sweeps ({FRAME_INTERVAL_NS / 1e6:.0f} ms apart, "
          f"preset {args.preset}) to {args.out_dir}:")
    for d in dirs:
        print(f"  {d}")
    print(f"manifest: {args.out_dir / MANIFEST_NAME}")
    print(f"next: deltaflow preprocess av2 {args.out_dir} <H5_DIR>")
    return 0


def _run_waymo(args: argparse.Namespace) -> int:
    from deltaflow.sim.simulate import MANIFEST_NAME
    from deltaflow.sim.waymo_writer import simulate_waymo_dataset

    if args.motion_distortion:
        raise ValueError(f"--format {args.format}: --motion-distortion is not supported (per-pixel poses are the "
                         f"frame pose)")
    paths = simulate_waymo_dataset(args.out_dir, args.logs, args.frames, seed=args.seed, preset=args.preset,
                                   progress=not args.no_progress, layout="v2" if args.format == "waymo-v2" else "v1")
    print(f"wrote {len(paths)} Waymo segment(s) × {args.frames} frames (100 ms apart, preset {args.preset}) "
          f"to {args.out_dir}:")
    for path in paths:
        print(f"  {path}")
    print(f"ground rasters: {args.out_dir / 'maps'}; manifest: {args.out_dir / MANIFEST_NAME}")
    print(f"next: deltaflow preprocess waymo {args.out_dir} <H5_DIR>")
    return 0


def _run_nuscenes(args: argparse.Namespace) -> int:
    from deltaflow.sim.nuscenes_writer import KEYFRAME_EVERY, SWEEP_INTERVAL_US, simulate_nuscenes

    what = _keyframed("nuScenes", "LIDAR_TOP sweeps", SWEEP_INTERVAL_US, KEYFRAME_EVERY, args)
    return _run_scene_dataroot(args, simulate_nuscenes, what, no_distortion_why="nuScenes has no per-point times")


def _run_truckscenes(args: argparse.Namespace) -> int:
    from deltaflow.sim.truckscenes_writer import KEYFRAME_EVERY, LIDARS, SWEEP_INTERVAL_US, simulate_truckscenes

    what = _keyframed("TruckScenes", f"sweeps of {' + '.join(LIDARS)}", SWEEP_INTERVAL_US, KEYFRAME_EVERY, args)
    return _run_scene_dataroot(args, simulate_truckscenes, what, no_distortion_why="the sweeps are written deskewed")


def _run_zod(args: argparse.Namespace) -> int:
    from deltaflow.sim.zod_writer import simulate_zod

    what = (f"ZOD sequence(s) × {args.frames} scans (100 ms apart, one annotated keyframe each; street of preset "
            f"{args.preset})")
    return _run_scene_dataroot(args, simulate_zod, what, no_distortion_why="ZOD's scans are pointwise compensated")


def _keyframed(dataset: str, sweeps_what: str, sweep_interval_us: int, keyframe_every: int,
               args: argparse.Namespace) -> str:
    return (f"{dataset} scene(s) × {args.frames} {sweeps_what} ({sweep_interval_us / 1000:.0f} ms apart, a keyframe "
            f"every {keyframe_every}; street of preset {args.preset})")


def _run_scene_dataroot(args: argparse.Namespace, simulate, what: str, no_distortion_why: str) -> int:
    """--format nuscenes / truckscenes / zod: ``simulate`` writes a dataroot of scenes (``what``: of which kind)."""
    if args.motion_distortion:
        raise ValueError(f"--format {args.format}: --motion-distortion is not supported ({no_distortion_why})")
    root, logs = simulate(args.out_dir, args.logs, args.frames, seed=args.seed, preset=args.preset,
                          version=args.version, progress=not args.no_progress)
    print(f"wrote {len(logs)} {what} to {root} ({args.version}):")
    for log in logs:
        print(f"  {log.log_id}")
    print(f"next: deltaflow preprocess {args.format} {root} <H5_DIR> --version {args.version}")
    return 0


def _run_kitti(args: argparse.Namespace) -> int:
    from deltaflow.sim.kitti_writer import simulate_kitti

    if args.motion_distortion:
        raise ValueError("--format kitti: --motion-distortion is not supported (KITTI scans are deskewed, without "
                         "per-point times)")
    seqs = simulate_kitti(args.out_dir, args.logs, args.frames, seed=args.seed, preset=args.preset,
                          progress=not args.no_progress)
    print(f"wrote {len(seqs)} SemanticKITTI sequence(s) × {args.frames} scans (preset {args.preset}) to {args.out_dir}:")
    for d in seqs:
        print(f"  {d}")
    print(f"next: deltaflow preprocess kitti {args.out_dir} <H5_DIR>")
    return 0
