"""``preprocess folder --odometry kiss-icp``: poses from the scans when there are none."""
import h5py
import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.data.odometry import trajectory_summary


def room(rng):
    """A static room (walls, floor, clutter) that constrains every direction."""
    parts = [
        np.c_[rng.uniform(-8, 8, 4000), np.full(4000, 6.0), rng.uniform(-1, 2, 4000)],
        np.c_[np.full(4000, 9.0), rng.uniform(-6, 6, 4000), rng.uniform(-1, 2, 4000)],
        np.c_[rng.uniform(-8, 8, 4000), np.full(4000, -5.0), rng.uniform(-1, 2, 4000)],
        np.c_[rng.uniform(-8, 8, 3000), rng.uniform(-5, 6, 3000), np.full(3000, -1.5)],
        np.c_[np.full(3000, -7.0), rng.uniform(-5, 6, 3000), rng.uniform(-1, 2, 3000)],
        rng.uniform([-6, -4, -1], [6, 5, 2], (400, 3)),
    ]
    return np.concatenate(parts)


@pytest.fixture
def scans(tmp_path):
    pytest.importorskip("kiss_icp", reason="kiss-icp not installed (odometry extra)")
    rng = np.random.default_rng(0)
    world = room(rng)
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(6):   # the sensor moves +0.3 m per frame in x
        local = world - [0.3 * i, 0.0, 0.0] + rng.normal(0, 0.005, world.shape)
        np.save(folder / f"{i:06d}.npy", local.astype(np.float32))
    return folder


def test_poses_from_odometry_are_stored_and_summarised(scans, tmp_path, capsys):
    out = tmp_path / "log.h5"
    rc = main(["preprocess", "folder", str(scans), str(out), "--odometry", "kiss-icp", "--odometry-max-range", "30",
               "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0 and "odometry (KISS-ICP): 6 frames, path 1.5" in text
    with h5py.File(out, "r") as h5:
        assert h5.attrs["pose_source"].startswith("kiss-icp")
        keys = sorted(h5.keys(), key=int)
        poses = np.stack([h5[k][schema.POSE][()] for k in keys])
    steps = np.diff(poses[:, :3, 3], axis=0)
    assert np.abs(steps - [0.3, 0.0, 0.0]).max() < 0.03
    assert np.allclose(poses[0], np.eye(4))


def test_odometry_and_a_poses_file_are_exclusive(scans, tmp_path, capsys):
    (scans / "poses.txt").write_text("\n".join(" ".join(["1 0 0 0 0 1 0 0 0 0 1 0"]) for _ in range(6)))
    rc = main(["preprocess", "folder", str(scans), str(tmp_path / "log.h5"), "--odometry", "kiss-icp",
               "--poses", str(scans / "poses.txt"), "--no-progress"])
    assert rc == 1 and "not both" in capsys.readouterr().err
    assert not (tmp_path / "log.h5").exists()


def test_no_poses_names_the_odometry_option(tmp_path, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        np.save(folder / f"{i}.npy", rng.uniform(-5, 5, (500, 3)).astype(np.float32))
    rc = main(["preprocess", "folder", str(folder), str(tmp_path / "log.h5"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "--odometry kiss-icp" in err and not (tmp_path / "log.h5").exists()


def test_trajectory_summary_flags_a_lost_registration():
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    for i in range(6):
        poses[i, 0, 3] = 0.5 * i
    poses[4:, 0, 3] += 4.0     # a jump between frames 3 and 4
    s = trajectory_summary(poses)
    assert s["suspicious_frames"] == [4] and abs(s["median_step_m"] - 0.5) < 1e-9 and abs(s["path_m"] - 6.5) < 1e-9
