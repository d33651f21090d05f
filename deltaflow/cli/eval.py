"""``deltaflow eval``: official AV2 metrics of stored or model predictions over preprocessed logs.

    deltaflow eval DATA --predictions NAME [--out DIR]            # a dataset in each timestamp group
    deltaflow eval DATA --model CKPT_OR_PRESET [--out DIR]        # predict with deltaflow.load(...)

Prints the paper-style tables (bucket-normalized per class and per speed bucket, three-way) and
writes ``<out>/<name>.json`` and ``<out>/<name>.csv``. Resumable: with ``--out`` the accumulated
state is saved every 50 frames to ``<out>/<name>.state.pkl``; a rerun with the same options
continues (``--restart`` discards it). The run itself is ``deltaflow.metrics.evaluate_logs``;
leaderboard archives are ``deltaflow submit`` and ``deltaflow validate-submission``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deltaflow.cli.model_options import add_model_options, model_spec


def positive_int(text: str) -> int:
    """argparse type of a count that must be ≥ 1 (0 or −1 would silently mean "none" or "all but one")."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number ≥ 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1 (the number of frames to score; leave it out to score "
                                         f"every frame), got {value}")
    return value


def add_source_options(p) -> None:
    """Where the predictions come from (``eval`` and ``submit``), and the model's options."""
    p.add_argument("data", type=Path, help="folder of preprocessed .h5 logs (or one .h5 file)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", metavar="NAME", help="prediction dataset stored in each timestamp group, or a FLOWS.h5 of `deltaflow predict DATA`")
    src.add_argument("--model", metavar="SOURCE", help="checkpoint file or preset name (deltaflow.load)")
    p.add_argument("--flow-convention", choices=("with_ego", "ego_removed"), default="with_ego",
                   help="what the stored predictions hold: total flow (default, like 'flow') or ego-removed")
    add_model_options(p)


def source_kwargs(args) -> dict:
    """The prediction source of parsed options, as the evaluate/submission functions take it."""
    return dict(predictions=args.predictions, model=None if args.model is None else model_spec(args, args.model),
                flow_convention=args.flow_convention)


class _Moved(argparse.Action):
    """An option of an earlier ``eval`` that is now a command of its own: say which, not "unrecognized"."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is now its own command: {self.const}")


def register(sub) -> None:
    p = sub.add_parser("eval", help="official AV2 three-way and bucket-normalized EPE of stored or model predictions")
    add_source_options(p)
    p.add_argument("--index", choices=("eval", "flow"), default="eval",
                   help="frames to score: eval (official eval masks, else every 5th; default) or every labelled frame")
    p.add_argument("--mask", choices=("auto", "eval_mask", "non_ground", "all"), default="auto",
                   help="points to score: auto = the stored eval_mask when every scored frame has one, "
                        "else the non-ground points of every frame")
    p.add_argument("--protocol", choices=("official", "reference"), default="official",
                   help="official aggregation (default) or the OpenSceneFlow local evaluator's")
    p.add_argument("--float16", action="store_true",
                   help="three-way on float16 flows, as the av2 annotation/submission files store them")
    p.add_argument("--limit", type=positive_int, default=None, metavar="N",
                   help="score only the first N frames (N ≥ 1; default: every frame)")
    p.add_argument("--out", type=Path, default=None, help="folder for <name>.json, <name>.csv and the resume state")
    p.add_argument("--name", default="eval", help="base name of the output files (default: eval)")
    p.add_argument("--restart", action="store_true", help="ignore a saved state and start over")
    p.add_argument("--no-bucket-table", action="store_true", help="do not print the per-bucket table")
    p.add_argument("--write-submission", action=_Moved, nargs="?", metavar="VERSION",
                   const="deltaflow submit DATA --predictions NAME|--model SOURCE --format v1|v2 -o OUT.zip",
                   help="moved: use `deltaflow submit` (this option only says so)")
    p.add_argument("--validate-submission", action=_Moved, nargs="?", metavar="ZIP",
                   const="deltaflow validate-submission ZIP [DATA] --format v1|v2",
                   help="moved: use `deltaflow validate-submission` (this option only says so)")
    p.set_defaults(func=run)


def run(args) -> int:
    from deltaflow.metrics.evaluate import evaluate_logs
    from deltaflow.metrics.report import format_tables

    res = evaluate_logs(args.data, **source_kwargs(args), index=args.index, mask=args.mask,
                        protocol=args.protocol, float16=args.float16, limit=args.limit, out=args.out,
                        name=args.name, restart=args.restart, progress=True,
                        echo=lambda line: print(line, file=sys.stderr))
    print(f"points scored with mask: {', '.join(res['mask_kinds']) or 'from the saved state'}")
    print(format_tables(res, per_bucket=not args.no_bucket_table, frame_rate_hz=res["frame_rate_hz"]))
    if res["files"]:
        print(f"wrote {' and '.join(map(str, res['files']))}")
    return 0
