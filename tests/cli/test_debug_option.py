"""``--debug`` (tracebacks instead of one-line errors) is one option of the root parser, accepted where
users put it: before the command (``deltaflow --debug eval …``) and after it, at any depth
(``deltaflow eval … --debug``, ``deltaflow preprocess av2 … --debug``)."""
import argparse

import pytest

from deltaflow.cli.main import build_parser, main


def _leaf_parsers(parser: argparse.ArgumentParser, path=()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
    for action in subs:
        for name, child in action.choices.items():
            yield from _leaf_parsers(child, (*path, name))


@pytest.mark.parametrize("argv, debug", [
    (["info"], False),
    (["--debug", "info"], True),
    (["info", "--debug"], True),
    (["preprocess", "av2", "raw", "out"], False),
    (["--debug", "preprocess", "av2", "raw", "out"], True),
    (["preprocess", "av2", "raw", "out", "--debug"], True),
    (["eval", "data", "--predictions", "p", "--debug"], True),
    (["--debug", "eval", "data", "--predictions", "p"], True),
])
def test_debug_before_or_after_the_command(argv, debug):
    assert build_parser().parse_args(argv).debug is debug


def test_every_command_accepts_debug_after_its_arguments():
    parser = build_parser()
    leaves = list(_leaf_parsers(parser))
    assert len(leaves) > 10
    for path, leaf in leaves:
        assert "--debug" in leaf._option_string_actions, " ".join(path)


def test_debug_shows_the_traceback(tmp_path, capsys):
    missing = str(tmp_path / "nothing")
    assert main(["eval", missing, "--predictions", "p"]) == 1
    assert "deltaflow eval: error:" in capsys.readouterr().err
    for argv in (["--debug", "eval", missing, "--predictions", "p"], ["eval", missing, "--predictions", "p", "--debug"]):
        with pytest.raises(FileNotFoundError):
            main(argv)
