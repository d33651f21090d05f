"""One sample in a file: an ``.npz`` holding ``frame0`` … ``frame{F-1}`` ((N_i, 3) points oldest → newest, each
in its own ego frame), ``pose0`` … (4×4 ego→world) and optionally ``ground0`` … ((N_i,) bool), as
``deltaflow predict MODEL sample.npz`` reads it. Every problem is a one-line error naming the file."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def read_sample_npz(path: str | Path):
    """(frames, poses, ground masks or None) of the sample file ``path``, in frame order."""
    path = Path(path)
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
