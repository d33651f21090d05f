"""``deltaflow validate-submission``: check a leaderboard archive before uploading it.

    deltaflow validate-submission out.zip [DATA] [--format v1|v2|v3]

Names, columns and dtypes always; with DATA (the logs it was made from) also that every log and
sweep is there with the right number of rows. Exit status 0 when valid, 1 with one line per problem.
The check itself is ``deltaflow.metrics.check_submission``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


class _IntermixedParser(argparse.ArgumentParser):
    """Options anywhere between the positionals (``ZIP --format v2 DATA``): plain argparse fills the
    optional DATA from the first run of positionals only and calls a later one unrecognized."""

    _inside = False

    def parse_known_args(self, args=None, namespace=None):
        if self._inside:   # parse_known_intermixed_args parses in two passes through this method
            return super().parse_known_args(args, namespace)
        self._inside = True
        try:
            return self.parse_known_intermixed_args(args, namespace)
        finally:
            self._inside = False


def register(sub) -> None:
    p = sub.add_parser("validate-submission", help="check a leaderboard archive (.zip) before uploading it")
    p.__class__ = _IntermixedParser
    p.add_argument("archive", type=Path, metavar="ZIP", help="the archive to check (from `deltaflow submit`)")
    p.add_argument("data", nargs="?", type=Path, default=None, metavar="DATA",
                   help="folder of the preprocessed .h5 logs it was made from: also check files and row counts")
    p.add_argument("--format", choices=("v1", "v2", "v3"), default="v2",
                   help="archive format (default: v2, AV2 2024; v3: leaderboard v3)")
    p.set_defaults(func=run)


def run(args) -> int:
    from deltaflow.metrics.evaluate import check_submission

    path, version = args.archive, args.format
    report = check_submission(path, version, args.data)
    if report.ok:
        print(f"{path}: valid {version} submission: {report.num_files} files of {report.num_logs} logs, "
              f"{report.num_rows} rows" + ("" if args.data is not None else " (row counts not checked: no DATA)"))
        return 0
    for problem in report.problems:
        print(f"{path}: {problem}", file=sys.stderr)
    print(f"{path}: INVALID {version} submission ({len(report.problems)} problems)", file=sys.stderr)
    return 1
