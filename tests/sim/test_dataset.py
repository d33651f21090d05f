"""simulate_dataset / CLI: layout and dtypes like real AV2 logs, determinism, UUIDs, resume, errors."""
import json
import uuid

import numpy as np
import pyarrow.feather as feather
import pytest

from deltaflow.cli.main import main
from deltaflow.sim import FRAME_INTERVAL_NS, simulate_dataset
from deltaflow.sim.presets import get_preset


def _files(log_dir):
    return sorted(p.relative_to(log_dir) for p in log_dir.rglob("*") if p.is_file())


def test_layout_and_schemas_match_a_real_av2_log(tmp_path, av2_sample):
    (log_dir,) = simulate_dataset(tmp_path, 1, 3, seed=0, preset="tiny", progress=False)
    real = av2_sample / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    for rel in ["annotations.feather", "city_SE3_egovehicle.feather", "calibration/egovehicle_SE3_sensor.feather",
                "calibration/intrinsics.feather"]:
        ours, theirs = feather.read_table(log_dir / rel).schema, feather.read_table(real / rel).schema
        assert ours.names == theirs.names, rel
        assert [f.type for f in ours] == [f.type for f in theirs], rel
    sweep = next((real / "sensors" / "lidar").glob("*.feather"))
    ours = feather.read_table(next((log_dir / "sensors" / "lidar").glob("*.feather"))).schema
    theirs = feather.read_table(sweep).schema
    assert ours.names == theirs.names == ["x", "y", "z", "intensity", "laser_number", "offset_ns"]
    # x, y, z are float32 (the public files use float16); the rest as in AV2.
    assert [str(f.type) for f in ours] == ["float", "float", "float", "uint8", "uint8", "int32"]
    assert [str(f.type) for f in theirs][3:] == ["uint8", "uint8", "int32"]
    maps = sorted(p.name for p in (log_dir / "map").iterdir())
    lid = log_dir.name
    assert maps[0] == f"{lid}___img_Sim2_city.json" and maps[1] == f"{lid}_ground_height_surface____SIM.npy"
    assert maps[2].startswith(f"log_map_archive_{lid}____SIM_city_") and maps[2].endswith(".json")
    raster = np.load(log_dir / "map" / maps[1])
    assert raster.dtype == np.load(next((real / "map").glob("*.npy"))).dtype == np.float16
    sim2 = json.loads((log_dir / "map" / maps[0]).read_text())
    assert sim2["R"] == [1.0, 0.0, 0.0, 1.0] and sim2["s"] == pytest.approx(1 / 0.3)


def test_ids_timestamps_and_determinism(tmp_path):
    a = simulate_dataset(tmp_path / "a", 2, 3, seed=7, preset="tiny", progress=False)
    b = simulate_dataset(tmp_path / "b", 2, 3, seed=7, preset="tiny", progress=False)
    c = simulate_dataset(tmp_path / "c", 1, 3, seed=8, preset="tiny", progress=False)
    assert [d.name for d in a] == [d.name for d in b] and a[0].name != a[1].name != c[0].name
    for d in a:
        assert str(uuid.UUID(d.name)) == d.name and uuid.UUID(d.name).version == 4
    for da, db in zip(a, b):
        assert _files(da) == _files(db)
        for rel in _files(da):
            assert (da / rel).read_bytes() == (db / rel).read_bytes(), rel
    stamps = sorted(int(p.stem) for p in (a[0] / "sensors" / "lidar").glob("*.feather"))
    assert np.all(np.diff(stamps) == FRAME_INTERVAL_NS) and FRAME_INTERVAL_NS == 100_000_000
    poses = feather.read_table(a[0] / "city_SE3_egovehicle.feather").to_pandas()
    assert poses.timestamp_ns.tolist() == stamps
    ann = feather.read_table(a[0] / "annotations.feather").to_pandas()
    assert set(ann.timestamp_ns) == set(stamps)
    # Log k does not depend on how many logs were asked for.
    assert simulate_dataset(tmp_path / "d", 1, 3, seed=7, preset="tiny", progress=False)[0].name == a[0].name


def test_resume_keeps_complete_logs_and_rejects_other_arguments(tmp_path):
    out = tmp_path / "out"
    first = simulate_dataset(out, 2, 2, seed=1, preset="tiny", progress=False)
    marker = first[0] / "sensors" / "lidar"
    before = {p.name: p.stat().st_mtime_ns for p in marker.iterdir()}
    import shutil
    shutil.rmtree(first[1])                                  # as if the run died during log 2
    again = simulate_dataset(out, 2, 2, seed=1, preset="tiny", progress=False)
    assert again == first and first[1].is_dir()
    assert {p.name: p.stat().st_mtime_ns for p in marker.iterdir()} == before   # log 1 untouched
    assert not (out / ".partial").exists()
    assert sorted(p.name for p in out.iterdir()) == sorted([first[0].name, first[1].name, "simulation.json"])
    with pytest.raises(ValueError, match="simulation.json.*seed"):
        simulate_dataset(out, 2, 2, seed=2, preset="tiny", progress=False)
    with pytest.raises(ValueError, match="num_frames"):
        simulate_dataset(out, 2, 3, seed=1, preset="tiny", progress=False)


def test_bad_arguments_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="num_frames must be ≥ 2"):
        simulate_dataset(tmp_path, 1, 1, progress=False)
    with pytest.raises(ValueError, match="num_logs must be ≥ 1"):
        simulate_dataset(tmp_path, 0, 5, progress=False)
    with pytest.raises(ValueError, match="unknown simulation preset 'nope'; available: av2, hdl64, os128, tiny, vlp16, waymo"):
        simulate_dataset(tmp_path, 1, 2, preset="nope", progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        simulate_dataset(tmp_path / "file", 1, 2, progress=False)
    with pytest.raises(Exception, match="azimuth_step_deg"):
        get_preset("tiny").lidar.units[0].__class__(name="u", elevations_deg=[0.0], azimuth_step_deg=-1)


def test_cli_simulate(tmp_path, capsys):
    rc = main(["simulate", str(tmp_path / "o"), "--logs", "1", "--frames", "2", "--seed", "5", "--preset", "tiny",
               "--no-progress", "--motion-distortion"])
    assert rc == 0
    out = capsys.readouterr().out
    (log_dir,) = [p for p in (tmp_path / "o").iterdir() if p.is_dir()]
    assert log_dir.name in out and "100 ms apart" in out
    sweep = feather.read_table(next((log_dir / "sensors" / "lidar").glob("*.feather"))).to_pandas()
    assert sweep.offset_ns.max() > 50_000_000            # rolling shutter: firing times over the 100 ms spin
    manifest = json.loads((tmp_path / "o" / "simulation.json").read_text())
    assert manifest["config"]["lidar"]["motion_distortion"] is True and manifest["seed"] == 5
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(tmp_path / "o"), "--preset", "nope"])
    assert exc.value.code == 2 and "invalid choice: 'nope'" in capsys.readouterr().err
    # Resuming into the same folder with another seed: a one-line error naming the manifest, exit 1.
    assert main(["simulate", str(tmp_path / "o"), "--logs", "1", "--frames", "2", "--seed", "6",
                 "--preset", "tiny", "--no-progress", "--motion-distortion"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("deltaflow simulate: error:") and "simulation.json" in err
