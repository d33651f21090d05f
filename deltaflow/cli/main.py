"""``deltaflow`` command line. Each sub-command lives in its own module with ``register(subparsers)``."""
from __future__ import annotations

import argparse
import importlib
import sys

# Module names under deltaflow.cli; each defines register(subparsers) and sets a `func` default.
COMMANDS = [
    "info",
    "preprocess",
    "label",
    "predict",
    "view",
    "train",
    "eval",
    "submit",
    "validate_submission",
    "simulate",
    "demo",
]


DEBUG_HELP = "show tracebacks"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deltaflow",
        description="Multi-frame LiDAR scene flow (ΔFlow and baselines): data, training, evaluation.",
    )
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"deltaflow.cli.{name}").register(sub)
    accept_debug_everywhere(parser)
    return parser


def accept_debug_everywhere(parser: argparse.ArgumentParser) -> None:
    """``--debug`` is the root parser's option (``deltaflow --debug COMMAND``); every command parser, at any
    depth, accepts it too where users put it (``deltaflow COMMAND … --debug``). It is declared here only: a
    command parser's copy has no default, so it never resets the root's ``--debug`` to False."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in set(action.choices.values()):
                if "--debug" not in child._option_string_actions:
                    child.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
                accept_debug_everywhere(child)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as err:
        # User-facing errors carry a message naming the file/frame/field; no traceback for them.
        if getattr(args, "debug", False):
            raise
        print(f"deltaflow {args.command}: error: {one_line(err)}", file=sys.stderr)
        return 1
    except Exception as err:  # noqa: BLE001 - a bug, still no traceback unless asked for
        if getattr(args, "debug", False):
            raise
        print(f"deltaflow {args.command}: internal error: {type(err).__name__}: {one_line(err)} "
              f"(a bug in deltaflow: rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 3


def one_line(err: BaseException) -> str:
    """The message of ``err`` on one line (multi-line messages, e.g. strict-load key lists, joined)."""
    out = ""
    for line in (ln.strip() for ln in str(err).splitlines()):
        if line:
            out += (" " if not out or out.endswith(":") else "; ") + line
    return out.strip() or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
