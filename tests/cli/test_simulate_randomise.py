"""``deltaflow simulate --randomise``: per-log sensors and traffic, recorded in the manifest."""
from __future__ import annotations

import json

from deltaflow.cli.main import main
from deltaflow.sim.randomise import DomainRandomisation


def test_randomise_records_its_ranges(tmp_path, capsys):
    out = tmp_path / "raw"
    assert main(["simulate", str(out), "--logs", "1", "--frames", "2", "--preset", "tiny", "--randomise",
                 "--no-progress"]) == 0
    assert json.loads((out / "simulation.json").read_text())["randomise"] == DomainRandomisation().model_dump(mode="json")
    capsys.readouterr()


def test_randomise_is_for_the_av2_format_only(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "w"), "--format", "waymo", "--randomise"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--randomise is for --format av2" in err[0]
