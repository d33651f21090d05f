"""``deltaflow predict``: the flow of one sample, or of every sweep of a preprocessed folder.

    deltaflow predict MODEL sample.npz -o flow.npy         # one sample
    deltaflow predict DATA --model MODEL -o flows.h5       # every sweep of every log of DATA

One sample: an ``.npz`` holding ``frame0`` … ``frame{F-1}`` ((N_i, 3) points oldest → newest, each in its
own ego frame), ``pose0`` … (4×4 ego→world) and optionally ``ground0`` … ((N_i,) bool); output an ``.npy``
(N_{F−2}, 3) float32 total flow of ``frame{F-2}`` in metres per frame. A folder: a FLOWS.h5 that
``deltaflow eval DATA --predictions flows.h5`` and ``deltaflow submit`` read (deltaflow/inference/sequence.py);
resumable. Both are written atomically.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.atomic_write import atomic_path
from deltaflow.cli.model_options import add_model_options, load_model
from deltaflow.data.sample_file import read_sample_npz


def register(sub) -> None:
    p = sub.add_parser("predict", help="predict the flow of one sample (.npz), or of every sweep of a folder of logs")
    p.add_argument("inputs", nargs="+", metavar="[MODEL] INPUT",
                   help="MODEL sample.npz (a checkpoint file or preset, then an .npz with frame0..frameK, "
                        "pose0..poseK oldest → newest), or DATA with --model (a folder of preprocessed .h5 logs)")
    p.add_argument("--model", default=None, help="checkpoint file or preset for a whole folder (DATA)")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="output: .npy of (N, 3) float32 flow for one sample; FLOWS.h5 for a folder")
    p.add_argument("--batch-size", type=int, default=1, help="samples per forward for a folder (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_options(p)
    p.add_argument("--num-frames", type=int, default=None, help="override the model's num_frames")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.model is not None:
        if len(args.inputs) != 1:
            raise ValueError(f"with --model give one DATA folder, got {' '.join(args.inputs)}")
        return run_sequence(args, Path(args.inputs[0]))
    if len(args.inputs) != 2:
        raise ValueError("give MODEL sample.npz (one sample) or DATA --model MODEL (a folder of logs)")
    args.input = Path(args.inputs[1])
    if args.output.suffix != ".npy":   # never write another name than the one asked for
        raise ValueError(f"-o {args.output}: one sample's flow is written as an .npy array ((N, 3) float32); give a "
                         f"name ending in .npy (FLOWS.h5 is the output of DATA --model MODEL)")
    frames, poses, ground = read_sample_npz(args.input)
    model = load_model(args, args.inputs[0], num_frames=args.num_frames)
    try:
        flow = model.predict(frames, poses, ground)
    except ValueError as err:   # the sample's content: name the file it came from
        raise ValueError(f"{args.input}: {err}") from None
    out = args.output
    with atomic_path(out) as tmp, open(tmp, "wb") as fh:
        np.save(fh, flow)
    n_moving = int((np.linalg.norm(flow, axis=1) > 0.05).sum()) if len(flow) else 0
    print(f"wrote {out}: flow of {len(flow)} points of frame{len(frames) - 2} "
          f"({model.last_num_delta_voxels} active Δ voxels; {n_moving} points move > 5 cm/frame)")
    return 0


def run_sequence(args, data: Path) -> int:
    from deltaflow.inference.sequence import predict_logs

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be ≥ 1, got {args.batch_size}")
    if not data.exists():
        raise FileNotFoundError(f"{data}: no such folder of preprocessed logs")
    if data.is_file() and data.suffix == ".npz":
        raise ValueError(f"{data} is one sample: give it as `deltaflow predict MODEL {data} -o flow.npy`")
    model = load_model(args, args.model, num_frames=args.num_frames)
    summary = predict_logs(model, data, args.output, batch_size=args.batch_size, progress=not args.no_progress)
    resumed = f" ({summary.resumed_logs} log(s) from an earlier run)" if summary.resumed_logs else ""
    from deltaflow.data.index import build_index

    labelled = any(any(lf.has_flow) for lf in build_index(data).logs)
    following = (f"deltaflow eval {data} --predictions {summary.path}" if labelled else
                 f"deltaflow view {summary.path} -o scene.rrd (the logs have no ground truth to evaluate against)")
    print(f"wrote {summary.path}: flow of {summary.sweeps} sweeps of {summary.logs} log(s){resumed}; next: {following}")
    return 0
