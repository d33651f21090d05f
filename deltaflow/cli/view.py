"""``deltaflow view FLOWS.h5 [--data DATA] -o scene.rrd [--video out.gif]``: a predicted sequence to look at."""
from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("view", help="a Rerun recording (.rrd) and a bird's-eye-view animation of predicted flows")
    p.add_argument("flows", type=Path, help="FLOWS.h5 written by `deltaflow predict DATA --model M -o FLOWS.h5`")
    p.add_argument("--data", type=Path, default=None,
                   help="the folder of preprocessed logs the flows were predicted from (default: recorded in FLOWS.h5)")
    p.add_argument("-o", "--output", type=Path, default=None, help="Rerun recording to write (.rrd; rerun-sdk)")
    p.add_argument("--video", type=Path, default=None, help="bird's-eye-view animation to write (.gif, or .mp4 with ffmpeg)")
    p.add_argument("--max-magnitude", type=float, default=1.0,
                   help="motion (m per frame) shown at full colour saturation (default 1.0)")
    p.set_defaults(func=run)


def run(args) -> int:
    from deltaflow.viz.recording import write_animation, write_recording

    if args.output is None and args.video is None:
        raise ValueError("give -o scene.rrd (Rerun recording) and/or --video out.gif")
    if not args.max_magnitude > 0:
        raise ValueError(f"--max-magnitude must be > 0, got {args.max_magnitude}")
    if args.output is not None:
        r = write_recording(args.flows, args.output, args.data, args.max_magnitude)
        print(f"wrote {r['out']}: {r['sweeps']} sweeps of {r['logs']} log(s); open it with `rerun {r['out']}`")
    if args.video is not None:
        v = write_animation(args.flows, args.video, args.data, max_magnitude=args.max_magnitude)
        print(f"wrote {v['out']}: {v['frames']} frames")
    return 0
