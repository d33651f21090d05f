"""The README's Python blocks run as written, with their placeholder paths filled by reference fixtures."""
import re

import pytest

from tests.conftest import REPO

# Placeholder → fixture file (relative to ../shared/fixtures).
PLACEHOLDERS = {
    "path/to/checkpoint.ckpt": "deltaflow_lb_small_5f/reference.ckpt",
    "path/to/sample.npz": "deltaflow_lb_small_5f/input.npz",
}


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), flags=re.S)


def test_readme_has_python_blocks():
    assert python_blocks(), "README.md has no ```python blocks"


@pytest.mark.parametrize("index", range(len(python_blocks())))
def test_python_block_runs_as_written(index, fixtures_dir, monkeypatch, tmp_path):
    code = python_blocks()[index]
    for placeholder, fixture in PLACEHOLDERS.items():
        code = code.replace(placeholder, str(fixtures_dir / fixture))
    leftover = re.findall(r"path/to/[\w./-]+", code)
    assert not leftover, f"README block {index} has placeholders without a fixture: {leftover}"
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "readme"})
