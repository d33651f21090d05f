"""``deltaflow submit``: an Argoverse 2 scene-flow leaderboard archive of stored or model predictions.

    deltaflow submit DATA --model CKPT --format v2 -o out.zip --supervised     # AV2 2024 (default format)
    deltaflow submit DATA --predictions NAME --format v1 -o out.zip            # AV2 2023 three-way
    deltaflow submit DATA --model CKPT --format v3 -o out.zip                  # leaderboard v3 (2026)

The archive is validated (names, dtypes, files and row counts of every log of DATA) before it
appears at the output path; on an error there is none. Labels are not needed (test splits). The
run itself is ``deltaflow.metrics.write_submission``.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.cli.eval import add_source_options, source_kwargs


def register(sub) -> None:
    p = sub.add_parser("submit", help="write a leaderboard archive (.zip) of stored or model predictions")
    add_source_options(p)
    p.add_argument("--format", choices=("v1", "v2", "v3"), default="v2",
                   help="v2 = AV2 2024 (every 5th sweep, ego-removed float16 flow; default), "
                        "v3 = leaderboard v3 (eval sweeps by timestamp, all points, ego-removed float16 flow), "
                        "v1 = AV2 2023 three-way (eval-mask points, total flow)")
    p.add_argument("-o", "--out", type=Path, required=True, metavar="OUT.zip", help="path of the archive to write")
    sup = p.add_mutually_exclusive_group()
    sup.add_argument("--supervised", dest="supervised", action="store_true", default=None,
                     help="v2 metadata: the method uses AV2 labels (one of the two is required for v2)")
    sup.add_argument("--unsupervised", dest="supervised", action="store_false",
                     help="v2 metadata: the method uses no AV2 labels")
    p.set_defaults(func=run)


def run(args) -> int:
    from deltaflow.metrics.evaluate import write_submission

    report = write_submission(args.data, args.out, args.format, supervised=args.supervised,
                              progress=True, **source_kwargs(args))
    print(f"wrote {args.out}: {report.num_files} files of {report.num_logs} logs, "
          f"{report.num_rows} rows; validated ({args.format})")
    return 0
