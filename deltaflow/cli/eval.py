"""``deltaflow eval``: official AV2 metrics of stored or model predictions over preprocessed logs,
and the leaderboard archives.

    deltaflow eval DATA --predictions NAME [--out DIR]            # a dataset in each timestamp group
    deltaflow eval DATA --model CKPT_OR_PRESET [--out DIR]        # predict with deltaflow.load(...)
    deltaflow eval DATA --model CKPT --write-submission v2 --submission out.zip --supervised
    deltaflow eval --validate-submission out.zip --submission-format v2 [DATA]

Prints the paper-style tables (bucket-normalized per class and per speed bucket, three-way) and
writes ``<out>/<name>.json`` and ``<out>/<name>.csv``. Resumable: with ``--out`` the accumulated
state is saved every 50 frames to ``<out>/<name>.state.pkl``; a rerun with the same options
continues (``--restart`` discards it).
"""
from __future__ import annotations

import sys
from pathlib import Path

from deltaflow.cli.model_options import add_model_options, load_model

SAVE_EVERY = 50


def register(sub) -> None:
    p = sub.add_parser("eval", help="official AV2 three-way and bucket-normalized EPE; leaderboard archives")
    p.add_argument("data", nargs="?", type=Path, help="folder of preprocessed .h5 logs (or one .h5 file)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--predictions", metavar="NAME", help="prediction dataset stored in each timestamp group")
    src.add_argument("--model", metavar="SOURCE", help="checkpoint file or preset name (deltaflow.load)")
    p.add_argument("--flow-convention", choices=("with_ego", "ego_removed"), default="with_ego",
                   help="what the stored predictions hold: total flow (default, like 'flow') or ego-removed")
    p.add_argument("--index", choices=("eval", "flow"), default="eval",
                   help="frames to score: eval (official eval masks, else every 5th; default) or every labelled frame")
    p.add_argument("--mask", choices=("auto", "eval_mask", "non_ground", "all"), default="auto",
                   help="points to score: auto = the stored eval_mask when every scored frame has one, "
                        "else the non-ground points of every frame")
    p.add_argument("--protocol", choices=("official", "reference"), default="official",
                   help="official aggregation (default) or the OpenSceneFlow local evaluator's")
    p.add_argument("--float16", action="store_true",
                   help="three-way on float16 flows, as the av2 annotation/submission files store them")
    p.add_argument("--limit", type=int, default=None, help="score only the first N frames")
    p.add_argument("--out", type=Path, default=None, help="folder for <name>.json, <name>.csv and the resume state")
    p.add_argument("--name", default="eval", help="base name of the output files (default: eval)")
    p.add_argument("--restart", action="store_true", help="ignore a saved state and start over")
    p.add_argument("--no-bucket-table", action="store_true", help="do not print the per-bucket table")
    add_model_options(p)
    p.add_argument("--write-submission", choices=("v1", "v2"), default=None,
                   help="also write a leaderboard archive: v2 = AV2 2024 (every 5th sweep, ego-removed "
                        "float16 flow), v1 = AV2 2023 three-way (eval-mask points, total flow)")
    p.add_argument("--submission", type=Path, default=None, help="path of the archive to write or validate (.zip)")
    sup = p.add_mutually_exclusive_group()
    sup.add_argument("--supervised", dest="supervised", action="store_true", default=None,
                     help="v2 metadata: the method uses AV2 labels")
    sup.add_argument("--unsupervised", dest="supervised", action="store_false",
                     help="v2 metadata: the method uses no AV2 labels")
    p.add_argument("--validate-submission", type=Path, default=None, metavar="ZIP",
                   help="only check an archive (names, dtypes, columns; row counts too when DATA is given)")
    p.add_argument("--submission-format", choices=("v1", "v2"), default="v2", help="format for --validate-submission")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.validate_submission is not None:
        return _validate(args.validate_submission, args.submission_format, args.data)
    if args.data is None:
        raise ValueError("give the folder of preprocessed logs (DATA)")
    if args.predictions is None and args.model is None:
        raise ValueError("give --predictions NAME (a stored dataset) or --model SOURCE")
    if args.write_submission:
        return _write_submission(args)
    return _evaluate(args)


def _settings(args) -> dict:
    return {"data": str(Path(args.data).resolve()), "predictions": args.predictions, "model": args.model,
            "flow_convention": args.flow_convention, "index": args.index, "mask": args.mask,
            "protocol": args.protocol, "float16": bool(args.float16), "limit": args.limit,
            # only when given: state files of runs before this option stay resumable
            **({"ego_precision": args.ego_precision} if args.ego_precision else {})}


def _load_model(args):
    if args.model is None:
        return None
    return load_model(args, args.model)


def _evaluate(args) -> int:
    from tqdm import tqdm

    from deltaflow.data.index import build_index
    from deltaflow.metrics import SceneFlowEvaluator
    from deltaflow.metrics.report import format_tables, write_csv, write_json
    from deltaflow.metrics.runner import iter_frames, load_state, save_state, select_entries

    index = build_index(args.data)
    entries = select_entries(index, args.index)
    if args.limit is not None:
        entries = entries[: args.limit]
    if not entries:
        raise ValueError(f"{args.data}: no frames in the {args.index!r} index")
    # Stored predictions are converted to total flow on reading, so the evaluator sees with-ego flows.
    ev = SceneFlowEvaluator(flow_convention="with_ego", protocol=args.protocol, threeway_float16=args.float16)
    settings = _settings(args)
    state_path = None if args.out is None else args.out / f"{args.name}.state.pkl"
    done: set[str] = set()
    if state_path is not None and state_path.exists() and not args.restart:
        done = load_state(state_path, ev, settings)
        print(f"resuming: {len(done)} frames already scored ({state_path})", file=sys.stderr)
    mask_mode = args.mask
    if mask_mode == "auto":  # one mask kind for the whole run, never a mix
        mask_mode = "eval_mask" if all(index.logs[li].has_eval_mask[fi] for li, fi in entries) else "non_ground"
    ids = [f"{index.logs[li].log_id}/{index.logs[li].timestamps[fi]}" for li, fi in entries]
    todo = [e for e, i in zip(entries, ids) if i not in done]
    model = _load_model(args)
    mask_kinds: set[str] = set()
    finished = list(done)
    frames = iter_frames(index, todo, predictions=args.predictions, model=model,
                         flow_convention=args.flow_convention, mask_mode=mask_mode)
    if state_path is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    try:
        for k, f in enumerate(tqdm(frames, total=len(todo), desc="eval", unit="frame", file=sys.stderr)):
            ev.add_frame(f.points, f.pred_flow_total, f.gt_flow, f.ego_motion, f.category, f.is_valid, f.mask,
                         frame_id=f.frame_id)
            mask_kinds.add(f.mask_kind)
            finished.append(f.frame_id)
            if state_path is not None and (k + 1) % SAVE_EVERY == 0:
                save_state(state_path, ev, finished, settings)
    except BaseException:
        # Keep what was scored (add_frame changes nothing on a frame it rejects): a rerun resumes.
        if state_path is not None and finished:
            save_state(state_path, ev, finished, settings)
        raise
    res = ev.compute()
    print(f"points scored with mask: {', '.join(sorted(mask_kinds)) or 'from the saved state'}")
    rate = 1.0 / index.logs[entries[0][0]].frame_interval_s
    print(format_tables(res, per_bucket=not args.no_bucket_table, frame_rate_hz=rate))
    if args.out is not None:
        extra = {"settings": settings, "mask_kinds": sorted(mask_kinds)}
        js = write_json(res, args.out / f"{args.name}.json", extra=extra)
        cs = write_csv(res, args.out / f"{args.name}.csv")
        save_state(state_path, ev, finished, settings)
        print(f"wrote {js} and {cs}")
    return 0


def _write_submission(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from deltaflow.data.index import build_index
    from deltaflow.metrics.leaderboard import V2_EVERY, SubmissionV1Writer, SubmissionV2Writer, validate_submission
    from deltaflow.metrics.runner import expected_submission_rows, iter_frames, select_entries

    version = args.write_submission
    if args.submission is None:
        raise ValueError("--write-submission needs --submission PATH.zip")
    if version == "v2" and args.supervised is None:
        raise ValueError("the v2 archive records whether the method is supervised: pass --supervised or --unsupervised")
    index = build_index(args.data)
    if version == "v2":
        entries = select_entries(index, "all", positions=lambda i: i % V2_EVERY == 0)
        writer = SubmissionV2Writer(args.submission, is_supervised=args.supervised)
        mask_mode = "all"
    else:
        entries = [(li, fi) for li, fi in select_entries(index, "all")
                   if index.logs[li].has_eval_mask[fi]]
        if not entries:
            raise ValueError(f"{args.data}: no frame has an {'eval_mask'!r}: the v1 archive needs the official masks")
        writer = SubmissionV1Writer(args.submission)
        mask_mode = "eval_mask"
    model = _load_model(args)
    with writer:
        frames = iter_frames(index, entries, predictions=args.predictions, model=model,
                             flow_convention=args.flow_convention, mask_mode=mask_mode, need_labels=False)
        for f in tqdm(frames, total=len(entries), desc=f"submission {version}", unit="frame", file=sys.stderr):
            p = f.points.astype(np.float64)
            T = f.ego_motion
            ego = p @ T[:3, :3].T + T[:3, 3] - p
            pred = np.asarray(f.pred_flow_total, dtype=np.float64)
            if not np.isfinite(pred[f.mask]).all():
                raise ValueError(f"{f.frame_id}: prediction has NaN/Inf values")
            if version == "v2":
                writer.add(f.log_id, f.position, pred - ego)
            else:
                residual = pred[f.mask] - ego[f.mask]
                writer.add(f.log_id, f.timestamp, pred[f.mask],
                           np.linalg.norm(residual, axis=1) >= 0.05)
    report = validate_submission(args.submission, version, expected_submission_rows(index, version))
    report.raise_if_invalid()
    print(f"wrote {args.submission}: {report.num_files} files of {report.num_logs} logs, "
          f"{report.num_rows} rows; validated ({version})")
    return 0


def _validate(path: Path, version: str, data: Path | None) -> int:
    from deltaflow.metrics.leaderboard import validate_submission

    expected = None
    if data is not None:
        from deltaflow.data.index import build_index
        from deltaflow.metrics.runner import expected_submission_rows

        expected = expected_submission_rows(build_index(data), version)
    report = validate_submission(path, version, expected)
    if report.ok:
        print(f"{path}: valid {version} submission: {report.num_files} files of {report.num_logs} logs, "
              f"{report.num_rows} rows" + ("" if expected is not None else " (row counts not checked: no DATA)"))
        return 0
    for problem in report.problems:
        print(f"{path}: {problem}", file=sys.stderr)
    print(f"{path}: INVALID {version} submission ({len(report.problems)} problems)", file=sys.stderr)
    return 1
