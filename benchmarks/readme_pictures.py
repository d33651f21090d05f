"""The README's two pictures, rendered by this build from a finished ``deltaflow demo`` run.

    python benchmarks/readme_pictures.py [--demo demo_output] [--sweep 20]

1. ``docs/demo.png``: the demo's own picture (``demo_output/bev_flow.png``: ground truth, prediction and error of
   the held-out frame with the most moving points), copied;
2. ``docs/view_frame.png``: one frame of ``deltaflow view --video`` on the demo's held-out log, predicted by the
   demo's fine-tuned checkpoint (``deltaflow predict`` → ``deltaflow view``), the frame of sweep ``--sweep``.
Prints the log id and sweep each picture shows, for the captions.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    from PIL import Image, ImageSequence

    from deltaflow.cli.main import main as cli

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=REPO / "demo_output")
    ap.add_argument("--sweep", type=int, default=20)
    args = ap.parse_args()
    picture, ckpt, val = args.demo / "bev_flow.png", args.demo / "runs" / "demo" / "checkpoints" / "last.ckpt", \
        args.demo / "data" / "val"
    for p in (picture, ckpt, val):
        if not p.exists():
            raise SystemExit(f"{p}: missing; run `deltaflow demo --out {args.demo}` first")
    docs = REPO / "docs"
    shutil.copyfile(picture, docs / "demo.png")
    print(f"docs/demo.png ← {picture}")
    with tempfile.TemporaryDirectory() as tmp:
        flows, gif = Path(tmp) / "flows.h5", Path(tmp) / "bev.gif"
        if cli(["predict", str(val), "--model", str(ckpt), "-o", str(flows), "--no-progress"]) or \
                cli(["view", str(flows), "--video", str(gif)]):
            raise SystemExit("predict / view failed")
        with Image.open(gif) as im:
            frames = [f.convert("RGB") for f in ImageSequence.Iterator(im)]
        k = min(args.sweep, len(frames) - 1)
        frames[k].save(docs / "view_frame.png")
    logs = sorted(p.stem for p in val.glob("*.h5"))
    print(f"docs/view_frame.png ← frame {k} of {len(frames)} (sweep {k}) of log {logs[0] if logs else '?'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
