"""atomic_write: the one way outputs are written; failures are one OutputError naming the path."""
import pytest

from deltaflow.atomic_write import OutputError, atomic_path, write_text


def test_a_completed_block_commits_and_a_failed_one_leaves_nothing(tmp_path):
    out = tmp_path / "a" / "report.json"
    write_text(out, "{}")
    assert out.read_text() == "{}" and not list(out.parent.glob(".*"))
    with pytest.raises(ZeroDivisionError):
        with atomic_path(out) as tmp:
            tmp.write_text("half")
            1 / 0
    assert out.read_text() == "{}" and not list(out.parent.glob(".*"))   # the earlier file kept, no temporary


def test_writer_errors_become_one_output_error(tmp_path):
    out = tmp_path / "model.pt"
    with pytest.raises(OutputError, match=f"cannot write {out}"):
        with atomic_path(out, writer_errors=(RuntimeError,)):
            raise RuntimeError("[enforce fail at inline_container.cc] PytorchStreamWriter failed writing file")
    with pytest.raises(RuntimeError):   # not a declared writer error: as it is
        with atomic_path(out):
            raise RuntimeError("a bug")
    assert not out.exists() and not list(tmp_path.glob(".*"))


def test_a_file_in_the_way_is_named(tmp_path):
    blocker = tmp_path / "runs"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="exists as a file"):
        write_text(blocker / "eval.json", "{}")


def test_a_suffixed_temporary_keeps_the_pid_and_is_found_as_stale(tmp_path):
    import os

    from deltaflow.atomic_write import stale_temporaries, suffixed_temp_path

    out = tmp_path / "bev.gif"
    tmp = suffixed_temp_path(out)
    assert tmp.name == f".bev.gif.tmp-{os.getpid()}.gif" and tmp.suffix == ".gif"
    tmp.write_bytes(b"partial")
    assert stale_temporaries(out) == [tmp]
