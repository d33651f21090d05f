"""Bad TruckScenes input → one clear line naming the file, frame and field; no half-written output."""
import numpy as np
import pytest

from deltaflow.sim.truckscenes_writer import simulate_truckscenes
from tests.data.nuscenes.helpers import copy_root, run_preprocess


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root, _ = simulate_truckscenes(tmp_path_factory.mktemp("ts_bad") / "root", 2, 6, seed=4, progress=False)
    return root


def run(capsys, *argv):
    return run_preprocess(capsys, "truckscenes", *argv)


def test_missing_table(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    (root / "v1.0-mini" / "ego_motion_cabin.json").unlink()
    code, _, err = run(capsys, root, tmp_path / "out")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "ego_motion_cabin.json: missing table 'ego_motion_cabin' (a TruckScenes v1.0-mini folder has" in err
    assert not (tmp_path / "out").exists()


def test_missing_sweep_fails_that_scene_only(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = sorted((root / "sweeps" / "LIDAR_RIGHT").iterdir())[0]
    victim.unlink()
    code, out, _ = run(capsys, root, tmp_path / "out")
    failed = [ln for ln in out.splitlines() if ln.startswith("FAILED")]
    assert code == 1 and len(failed) == 1 and f"{victim}: missing LiDAR point file (sample_data" in failed[0]
    assert "1 written" in out and "1 failed" in out
    assert len(list((tmp_path / "out").rglob("*.h5"))) == 1


def test_non_finite_point(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = sorted((root / "samples" / "LIDAR_LEFT").iterdir())[0]
    data = bytearray(victim.read_bytes())
    victim.unlink()
    start = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    data[start + 24 * 3 + 4: start + 24 * 3 + 8] = np.float32(np.nan).tobytes()    # point 3, field y
    victim.write_bytes(bytes(data))
    code, out, _ = run(capsys, root, tmp_path / "out")
    stamp = victim.stem.split("_")[-1]
    assert code == 1
    assert f"{victim} (frame {stamp}): 1 of " in out and "NaN/Inf in field x, y or z (first: point 3)" in out


def test_lidar_sweeps_too_far_apart(source, tmp_path, capsys):
    """A second LiDAR whose sweeps are 60 ms off the first's belongs to no frame: one line, no file."""
    import json

    root = copy_root(source, tmp_path / "root")
    path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    for r in rows:
        if "LIDAR_RIGHT" in r["filename"]:
            r["timestamp"] += 60_000
    path.write_text(json.dumps(rows))
    code, out, _ = run(capsys, root, tmp_path / "out", "--split", "train")
    assert code == 1
    assert "the closest LIDAR_RIGHT sweep is 60.0 ms away (> 50 ms)" in out
    assert not list((tmp_path / "out").rglob("*.h5"))


def test_unknown_lidar(source, tmp_path, capsys):
    code, _, err = run(capsys, source, tmp_path / "out", "--lidars", "LIDAR_LEFT,LIDAR_FRONT")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "--lidars LIDAR_LEFT,LIDAR_FRONT: give distinct names of LIDAR_LEFT, LIDAR_RIGHT, LIDAR_TOP_FRONT" in err
