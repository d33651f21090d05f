"""``deltaflow preprocess kitti`` on simulated SemanticKITTI sequences written in KITTI's own conventions
(cam0 poses, Tr in calib.txt, moving classes 252–259; deltaflow/sim/kitti_writer.py), where the truth is
known: Velodyne poses, moving points, flows."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.kitti import KittiDataError, preprocess_kitti
from deltaflow.sim import get_preset
from deltaflow.sim.kitti_writer import KITTI_00_TR, semantic_labels, sensor_frame_poses, write_sequence
from deltaflow.sim.simulate import log_rng, simulate_log


@pytest.fixture(scope="module")
def sim_log():
    return simulate_log(get_preset("hdl64"), 5, log_rng(7, 0))


@pytest.fixture(scope="module")
def sequence(sim_log, tmp_path_factory):
    return write_sequence(sim_log, tmp_path_factory.mktemp("kitti") / "08")


@pytest.fixture(scope="module")
def written(sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "08.h5"
    (result,) = preprocess_kitti(sequence, out, progress=False)
    return out, result


def _copy(sequence, tmp_path, name="08"):
    dst = tmp_path / name
    shutil.copytree(sequence, dst)
    return dst


def test_poses_become_the_velodyne_poses(sim_log, sequence, written):
    out, result = written
    truth = sensor_frame_poses(sim_log)
    with open_log(out) as r:
        assert r.timestamps == [0, 1, 2, 3, 4]
        poses = np.stack([r.read(t, schema.POSE) for t in r.timestamps])
        assert r.attrs[schema.ATTR_POSE_SOURCE] == "poses.txt (cam0) with Tr of calib.txt"
        assert r.frame_interval_s == pytest.approx(0.1)
    # inv(Tr)·P_cam·Tr undoes the writer's Tr·W·inv(Tr), up to the published Tr's 1e-7 non-orthonormality
    np.testing.assert_allclose(poses, truth, atol=1e-6)
    cam = np.loadtxt(sequence / "poses.txt").reshape(-1, 3, 4)
    assert not np.allclose(cam[1:, :, 3], truth[1:, :3, 3], atol=0.05)   # the file's own poses are not these
    assert result["pose_check"].startswith("poses check: ok")


def test_labels_give_static_flow_and_the_moving_mask(sim_log, written):
    out, result = written
    with open_log(out) as r:
        total_moving = 0
        for i, t in enumerate(r.timestamps[:-1]):
            f = r.read_frame(t)
            labels = semantic_labels(sim_log, i)
            moving = (labels & 0xFFFF) >= 252
            np.testing.assert_array_equal(f[schema.MOVING_MASK], moving)
            np.testing.assert_array_equal(f[schema.FLOW_IS_VALID], ~moving)      # every simulated point is labelled
            # static points: ground-truth flow = ego flow, equal to the simulator's own analytic flow
            # (the hdl64 mount is not rotated, so sensor- and ego-frame vectors are the same)
            analytic = sim_log.analytic_flow(i)["flow"]
            scene = labels >> 16 == 0      # not an agent (agents creeping under 0.5 m/s are static, not still)
            np.testing.assert_allclose(f[schema.FLOW][scene], analytic[scene], atol=2e-4)
            cars = (labels & 0xFFFF) == 252
            assert (f[schema.FLOW_CATEGORY][cars] == 19).all()                    # REGULAR_VEHICLE
            assert (f[schema.FLOW_INSTANCE][moving] > 0).all() and (f[schema.FLOW_INSTANCE][labels >> 16 == 0] == 0).all()
            total_moving += int(moving.sum())
        assert not r.has(r.timestamps[-1], schema.FLOW)                            # no successor: no label
    assert total_moving > 100 and result["moving_points"] == total_moving and result["labelled_frames"] == 4


def test_rerun_resumes_and_overwrite_rewrites(sequence, written):
    out, _ = written
    mtime = out.stat().st_mtime_ns
    (again,) = preprocess_kitti(sequence, out, progress=False)
    assert again["skipped"] and out.stat().st_mtime_ns == mtime
    (changed,) = preprocess_kitti(sequence, out, progress=False, ground_threshold_m=0.25)   # other options
    assert not changed.get("skipped") and out.stat().st_mtime_ns != mtime


def test_a_folder_of_sequences_with_one_broken(sequence, tmp_path):
    root = tmp_path / "sequences"
    root.mkdir()
    _copy(sequence, root, "00")
    _copy(sequence, root, "01")
    (root / "01" / "calib.txt").unlink()
    results = preprocess_kitti(root, tmp_path / "out", progress=False)
    assert [r["sequence"] for r in results] == ["00", "01"]
    assert (tmp_path / "out" / "00.h5").is_file() and not (tmp_path / "out" / "01.h5").exists()
    assert "calib.txt: missing: KITTI poses are the left camera's" in results[1]["error"]


@pytest.mark.parametrize("breakage, message", [
    ("no_calib", r"calib\.txt: missing: KITTI poses are the left camera's \(cam0\)"),
    ("no_tr", r"calib\.txt: no 'Tr:' line"),
    ("short_tr", r"calib\.txt: line 5: Tr must be 12 numbers \(3x4 row-major\), got 11"),
    ("no_poses", r"no poses\.txt here .* pass --poses FILE, or --odometry kiss-icp"),
    ("times", r"times\.txt: 4 times for 5 scans"),
    ("label_length", r"000002\.label: 400 bytes = 100\.00 labels for a scan of [\d,]+ points"),
    ("label_id", r"000001\.label: semantic label id\(s\) 7 are not SemanticKITTI classes"),
    ("label_missing", r"labels: no label file for 1 scan\(s\): 000003\.label"),
])
def test_bad_sequences_are_one_line_and_leave_no_file(sequence, tmp_path, breakage, message):
    seq = _copy(sequence, tmp_path)
    if breakage == "no_calib":
        (seq / "calib.txt").unlink()
    elif breakage in ("no_tr", "short_tr"):
        lines = (seq / "calib.txt").read_text().splitlines()
        lines[4] = "Tr: " + " ".join(["0"] * 11) if breakage == "short_tr" else "X: 1"
        (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    elif breakage == "no_poses":
        (seq / "poses.txt").unlink()
    elif breakage == "times":
        (seq / "times.txt").write_text("".join(f"{0.1 * i}\n" for i in range(4)))
    elif breakage == "label_length":
        np.zeros(100, "<u4").tofile(seq / "labels" / "000002.label")
    elif breakage == "label_id":
        lab = np.fromfile(seq / "labels" / "000001.label", "<u4")
        lab[5] = 7
        lab.tofile(seq / "labels" / "000001.label")
    elif breakage == "label_missing":
        (seq / "labels" / "000003.label").unlink()
    out = tmp_path / "o.h5"
    with pytest.raises((KittiDataError, FileNotFoundError), match=message) as err:
        preprocess_kitti(seq, out, progress=False)
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_camera_poses_given_to_the_folder_reader_are_refused(sequence, tmp_path):
    """The issue's case: KITTI scans + poses.txt through the generic reader."""
    from deltaflow.data.folder import FolderDataError, preprocess_folder

    with pytest.raises(FolderDataError, match="camera-frame poses") as err:
        preprocess_folder(sequence / "velodyne", tmp_path / "o.h5", sequence / "poses.txt", progress=False)
    assert "worse than no motion" in str(err.value)
    assert not (tmp_path / "o.h5").exists()


def test_kiss_icp_odometry_instead_of_poses(sim_log, sequence, tmp_path):
    pytest.importorskip("kiss_icp")
    seq = _copy(sequence, tmp_path)
    (seq / "poses.txt").unlink()
    (seq / "calib.txt").unlink()     # not needed without KITTI's poses
    (result,) = preprocess_kitti(seq, tmp_path / "o.h5", odometry="kiss-icp", progress=False)
    truth = sensor_frame_poses(sim_log)
    with open_log(tmp_path / "o.h5") as r:
        got = np.stack([r.read(t, schema.POSE) for t in r.timestamps])
    # KISS-ICP from a standing start over 5 scans: within a few % of the 3.8 m driven
    assert np.abs(got[:, :3, 3] - truth[:, :3, 3]).max() < 0.05 * result["odometry"]["path_m"]
    assert result["odometry"]["frames"] == 5 and result["pose_check"].startswith("poses check: ok")


def test_kitti_tr_is_the_published_extrinsic():
    # KITTI velodyne → cam0: the camera looks along the LiDAR's x axis, its y axis points down.
    np.testing.assert_allclose(KITTI_00_TR[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=0.01)
    np.testing.assert_allclose(KITTI_00_TR[:3, :3] @ [0, 0, 1], [0, -1, 0], atol=0.01)


def test_an_out_ending_in_a_slash_is_a_folder_whatever_its_name(sequence, tmp_path):
    (result,) = preprocess_kitti(sequence, f"{tmp_path / 'o.h5'}/", progress=False, ground="none")
    assert result["out"] == str(tmp_path / "o.h5" / "08.h5") and (tmp_path / "o.h5" / "08.h5").is_file()
    assert preprocess_kitti(sequence, tmp_path / "x.h5", progress=False, shard=(1, 2)) == []   # shard 0's log
