"""Bad nuScenes input → one clear line naming the file, record and field; no half-written output."""
import json

import pytest

from deltaflow.sim.nuscenes_writer import simulate_nuscenes
from tests.data.nuscenes.helpers import copy_root, run_preprocess


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root, logs = simulate_nuscenes(tmp_path_factory.mktemp("nus_bad") / "root", 2, 11, seed=9, progress=False)
    return root


def run(capsys, *argv):
    return run_preprocess(capsys, "nuscenes", *argv)


def test_missing_table(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    (root / "v1.0-mini" / "sample_data.json").unlink()
    code, _, err = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "sample_data.json: missing table 'sample_data'" in err
    assert not (tmp_path / "out").exists()


def test_wrong_version(source, tmp_path, capsys):
    code, _, err = run(capsys, source, tmp_path / "out", "--version", "v1.0-trainval")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "no v1.0-trainval/ folder of tables (wrong --version?); found: v1.0-mini" in err


def test_missing_field(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    path = root / "v1.0-mini" / "ego_pose.json"
    rows = json.loads(path.read_text())
    del rows[3]["translation"]
    path.write_text(json.dumps(rows))
    code, _, err = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"ego_pose.json: record {rows[3]['token']}: missing field 'translation'" in err


def test_missing_pcd_bin_fails_that_scene_only(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    first_scene = sorted(p for p in (root / "sweeps" / "LIDAR_TOP").iterdir() if "sim-0000" in p.name)
    first_scene[0].unlink()            # sweep 1: dropped by the 20 → 10 Hz resampling, so never read
    victim = first_scene[1]            # sweep 2: a 10 Hz frame
    victim.unlink()
    code, out, err = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini")
    assert code == 1
    failed = [ln for ln in out.splitlines() if ln.startswith("FAILED")]
    assert len(failed) == 1 and f"{victim}: missing LIDAR_TOP point file" in failed[0]
    assert "1 written" in out and "1 failed" in out
    h5s = sorted(p.name for p in (tmp_path / "out").rglob("*.h5"))
    assert len(h5s) == 1                                              # the other scene; no partial file


def test_truncated_pcd_bin(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = sorted((root / "samples" / "LIDAR_TOP").iterdir())[0]
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data[:-7])
    code, out, _ = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini", "--split",
                       "train" if "sim-0000" in victim.name else "val")
    assert code == 1
    assert f"{victim}: {len(data) - 7} bytes is not a whole number of 5-float32 records" in out


def test_pcd_bin_cut_at_a_whole_record(source, tmp_path, capsys):
    """Cut after 50 points: a whole number of records, but only the sweep's first firings."""
    root = copy_root(source, tmp_path / "root")
    victim = sorted((root / "samples" / "LIDAR_TOP").iterdir())[0]
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data[:50 * 20])
    code, out, _ = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini", "--split",
                       "train" if "sim-0000" in victim.name else "val")
    assert code == 1
    assert f"{victim}: its 50 points cover " in out and "of the 360° turn of a LIDAR_TOP sweep: a truncated file?" in out


def test_unknown_category(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    path = root / "v1.0-mini" / "category.json"
    rows = json.loads(path.read_text())
    used = json.loads((root / "v1.0-mini" / "instance.json").read_text())[0]["category_token"]
    for r in rows:
        if r["token"] == used:
            r["name"] = "vehicle.spaceship"
    path.write_text(json.dumps(rows))
    code, _, err = run(capsys, root, tmp_path / "out", "--version", "v1.0-mini")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "sample_annotation.json: sample_annotation" in err and "unknown nuScenes category 'vehicle.spaceship'" in err
