"""``deltaflow simulate OUT_DIR --logs K --frames F --seed S [--preset NAME]``: synthetic AV2 logs."""
from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    from deltaflow.sim.presets import list_presets

    p = subparsers.add_parser(
        "simulate", help="write synthetic LiDAR logs in the Argoverse 2 sensor layout (10 Hz)",
        description="Procedural street scenes ray-cast by a rotating multi-beam LiDAR, written as "
                    "OUT_DIR/<log_id>/ exactly like raw AV2 sensor logs (sweeps, poses, calibration, "
                    "cuboids, map). OUT_DIR is what `deltaflow preprocess av2` takes. Sweeps are 100 ms apart.")
    p.add_argument("out_dir", type=Path, help="folder to write the raw logs to (one AV2-layout folder per log)")
    p.add_argument("--logs", type=int, default=2, help="number of logs (default 2)")
    p.add_argument("--frames", type=int, default=150, help="sweeps per log (default 150 = 15 s)")
    p.add_argument("--seed", type=int, default=0, help="the same seed gives the same logs, byte for byte")
    p.add_argument("--preset", default="av2", choices=list_presets(), help="LiDAR rig and scene (default av2)")
    p.add_argument("--motion-distortion", action="store_true",
                   help="rolling shutter: per-point firing times in offset_ns, moving agents rendered at them")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for logs and CI)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from deltaflow.sim.config import FRAME_INTERVAL_NS
    from deltaflow.sim.simulate import MANIFEST_NAME, simulate_dataset

    dirs = simulate_dataset(args.out_dir, args.logs, args.frames, seed=args.seed, preset=args.preset,
                            motion_distortion=True if args.motion_distortion else None,
                            progress=not args.no_progress)
    print(f"wrote {len(dirs)} log(s) × {args.frames} sweeps ({FRAME_INTERVAL_NS / 1e6:.0f} ms apart, "
          f"preset {args.preset}) to {args.out_dir}:")
    for d in dirs:
        print(f"  {d}")
    print(f"manifest: {args.out_dir / MANIFEST_NAME}")
    print(f"next: deltaflow preprocess av2 {args.out_dir} <H5_DIR>")
    return 0
