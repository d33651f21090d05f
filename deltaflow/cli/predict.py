"""``deltaflow predict``: flow of one multi-frame sample with a checkpoint or preset.

Input: an ``.npz`` holding ``frame0`` … ``frame{F-1}`` ((N_i, 3) points oldest → newest, each in its own
ego frame), ``pose0`` … (4×4 ego→world) and optionally ``ground0`` … ((N_i,) bool). Output: an ``.npy``
(N_{F−2}, 3) float32 total flow of ``frame{F-2}`` in metres per frame, written atomically.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from deltaflow.atomic_write import atomic_path
from deltaflow.cli.model_options import add_model_options, load_model


def register(sub) -> None:
    p = sub.add_parser("predict", help="predict the flow of one sample (.npz of frames and poses)")
    p.add_argument("model", help="checkpoint file (.ckpt/.pt) or preset name")
    p.add_argument("input", type=Path, help=".npz with frame0..frameK, pose0..poseK (oldest → newest)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .npy of (N, 3) float32 flow")
    add_model_options(p)
    p.add_argument("--num-frames", type=int, default=None, help="override the model's num_frames")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.set_defaults(func=run)


def read_sample_npz(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:   # not a zip, truncated, or a pickle
        raise ValueError(f"{path}: not a readable .npz of frame0…, pose0… arrays ({err})") from None
    if not hasattr(data, "files"):
        raise ValueError(f"{path}: a single .npy array, not an .npz of frame0…, pose0… arrays")
    with data:
        idx = sorted(int(m.group(1)) for k in data.files if (m := re.fullmatch(r"frame(\d+)", k)))
        if not idx:
            raise ValueError(f"{path}: no frame0, frame1, … arrays")
        if idx != list(range(len(idx))):
            raise ValueError(f"{path}: frames must be numbered 0..{len(idx) - 1} without gaps, got {idx}")
        missing = [f"pose{i}" for i in idx if f"pose{i}" not in data.files]
        if missing:
            raise ValueError(f"{path}: missing {', '.join(missing)}")
        try:
            frames = [data[f"frame{i}"] for i in idx]
            poses = [data[f"pose{i}"] for i in idx]
            ground = [data[f"ground{i}"] for i in idx] if all(f"ground{i}" in data.files for i in idx) else None
        except (OSError, ValueError, EOFError) as err:   # a corrupt member (CRC, truncation, object array)
            raise ValueError(f"{path}: unreadable array ({err})") from None
    return frames, poses, ground


def run(args) -> int:
    frames, poses, ground = read_sample_npz(args.input)
    model = load_model(args, args.model, num_frames=args.num_frames)
    try:
        flow = model.predict(frames, poses, ground)
    except ValueError as err:   # the sample's content: name the file it came from
        raise ValueError(f"{args.input}: {err}") from None
    out = args.output if args.output.suffix == ".npy" else args.output.with_suffix(".npy")
    with atomic_path(out) as tmp, open(tmp, "wb") as fh:
        np.save(fh, flow)
    n_moving = int((np.linalg.norm(flow, axis=1) > 0.05).sum()) if len(flow) else 0
    print(f"wrote {out}: flow of {len(flow)} points of frame{len(frames) - 2} "
          f"({model.last_num_delta_voxels} active Δ voxels; {n_moving} points move > 5 cm/frame)")
    return 0
