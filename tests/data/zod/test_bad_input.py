"""Bad ZOD input → one clear line naming the file, frame and field; no half-written output."""
import json
import shutil

import numpy as np
import pytest

from deltaflow.sim.zod_writer import simulate_zod
from tests.data.nuscenes.helpers import copy_root, run_preprocess


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root, _ = simulate_zod(tmp_path_factory.mktemp("zod_bad") / "root", 2, 4, seed=4, progress=False)
    return root


def run(capsys, *argv):
    return run_preprocess(capsys, "zod", *argv)


def first_scan(root, seq="000000"):
    return sorted((root / "sequences" / seq / "lidar_velodyne").iterdir())[0]


def rewrite_scan(path, edit):
    """Replace a (linked) scan by an edited copy of its records."""
    rows = np.load(path)
    path.unlink()
    np.save(path, edit(rows))


def failed_line(out):
    failed = [ln for ln in out.splitlines() if ln.startswith("FAILED")]
    assert len(failed) == 1
    return failed[0]


def check_one_failed(code, out, tmp_path, text):
    line = failed_line(out)
    assert code == 1 and text in line, line
    assert "1 written" in out and "1 failed" in out
    assert [p.stem for p in (tmp_path / "out").rglob("*.h5")] == ["000001"]   # nothing of the failed one
    return line


def test_missing_sequence_list(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    (root / "trainval-sequences-mini.json").unlink()
    code, _, err = run(capsys, root, tmp_path / "out")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "trainval-sequences-mini.json: missing sequence list (a ZOD sequences dataroot of version mini has it)" in err
    assert not (tmp_path / "out").exists()


def test_missing_sequence_folder(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    shutil.rmtree(root / "sequences" / "000000")
    code, out, _ = run(capsys, root, tmp_path / "out")
    check_one_failed(code, out, tmp_path, "sequences/000000: missing sequence folder (sequence 000000, listed in ")


def test_missing_scan(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = first_scan(root)
    victim.unlink()
    code, out, _ = run(capsys, root, tmp_path / "out")
    check_one_failed(code, out, tmp_path, f"{victim}: missing LiDAR scan (sequence 000000, frame ")


def test_non_finite_point(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = first_scan(root)

    def nan_y(rows):
        rows["y"][3] = np.nan
        return rows

    rewrite_scan(victim, nan_y)
    code, out, _ = run(capsys, root, tmp_path / "out")
    line = check_one_failed(code, out, tmp_path, f"{victim} (sequence 000000, frame ")
    assert "): 1 of " in line and "points have NaN/Inf in field x, y or z (first: point 3)" in line


def test_unknown_scan_field(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = first_scan(root)

    def add_ring(rows):
        out = np.zeros(len(rows), dtype=rows.dtype.descr + [("ring", "u1")])
        for name in rows.dtype.names:
            out[name] = rows[name]
        return out

    rewrite_scan(victim, add_ring)
    code, out, _ = run(capsys, root, tmp_path / "out")
    check_one_failed(code, out, tmp_path, f"{victim}: unknown field 'ring' (sequence 000000, frame ")


def test_wrong_dtype(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = first_scan(root)
    rewrite_scan(victim, lambda rows: rows.astype([(n, "<f8" if n == "x" else rows.dtype[n]) for n in rows.dtype.names]))
    code, out, _ = run(capsys, root, tmp_path / "out")
    line = check_one_failed(code, out, tmp_path, f"{victim}: field 'x' is float64, ZOD writes float32 (sequence 000000, ")
    assert "frame " in line


def test_truncated_scan(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = first_scan(root)
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data[: len(data) // 2])
    code, out, _ = run(capsys, root, tmp_path / "out")
    check_one_failed(code, out, tmp_path, f"{victim}: not a readable .npy scan (sequence 000000, frame ")


def test_truncated_ego_motion(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = root / "sequences" / "000000" / "ego_motion.json"
    victim.write_text(victim.read_text()[:500])
    code, out, _ = run(capsys, root, tmp_path / "out")
    check_one_failed(code, out, tmp_path, f"{victim}: not readable JSON (ego motion; truncated?)")


def test_unknown_info_field(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    path = root / "trainval-sequences-mini.json"
    listing = json.loads(path.read_text())
    listing["val"][0]["lidar_frame"] = []
    path.write_text(json.dumps(listing))
    code, _, err = run(capsys, root, tmp_path / "out")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert f"{path}: val[0]: unknown field 'lidar_frame' (known: id, start_time" in err
    assert not (tmp_path / "out").exists()


def test_unknown_object_class(source, tmp_path, capsys):
    root = copy_root(source, tmp_path / "root")
    victim = root / "sequences" / "000000" / "annotations" / "object_detection.json"
    objects = json.loads(victim.read_text())
    objects[0]["properties"]["class"] = "Spaceship"
    victim.write_text(json.dumps(objects))
    code, out, _ = run(capsys, root, tmp_path / "out", "--labels", "keyframe")
    line = check_one_failed(code, out, tmp_path, f"{victim}: object {objects[0]['properties']['annotation_uuid']}: ")
    assert "field 'class'/'type': unknown ZOD class 'Spaceship'" in line
