"""``deltaflow preprocess rosbag``: ROS 2 bags written with rosbags' writer, read without ROS."""
import h5py
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags not installed (rosbag extra)")

from deltaflow.cli.main import main  # noqa: E402
from deltaflow.data import schema  # noqa: E402
from tests.data.bags import MOUNT, write_bag  # noqa: E402


def read_log(path):
    with h5py.File(path, "r") as h5:
        keys = sorted(h5.keys(), key=int)
        return keys, {k: {n: h5[k][n][()] for n in h5[k]} for k in keys}, dict(h5.attrs)


@pytest.mark.parametrize("float64, extra", [(False, True), (True, False)])
def test_odometry_topic_interpolated_and_points_in_the_base_frame(tmp_path, capsys, float64, extra):
    bag = tmp_path / "run"
    world, truth = write_bag(bag, float64=float64, extra_field=extra)
    out = tmp_path / "log.h5"
    rc = main(["preprocess", "rosbag", str(bag), str(out), "--lidar-topic", "/points", "--pose-topic", "/odom",
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    keys, frames, attrs = read_log(out)
    assert [int(k) for k in keys] == sorted(truth)                      # keyed by header stamp (ns)
    for k in keys:
        pose = frames[k][schema.POSE]
        assert np.allclose(pose, truth[int(k)], atol=1e-9)               # interpolated to the scan stamp
        # base-frame points mapped by the base pose land back on the world room (within the noise)
        back = frames[k][schema.LIDAR].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        assert np.abs(np.sort(back[:, 2]) - np.sort(world[:, 2])).max() < 0.02
    assert "interpolated" in attrs["pose_source"]
    assert "/tf_static" in capsys.readouterr().out


def test_tf_edge_gives_the_same_poses(tmp_path, capsys):
    bag = tmp_path / "run"
    _, truth = write_bag(bag, odometry=False)
    out = tmp_path / "log.h5"
    assert main(["preprocess", "rosbag", str(bag), str(out), "--lidar-topic", "/points", "--tf", "world:base_link",
                 "--no-progress"]) == 0
    keys, frames, _ = read_log(out)
    assert all(np.allclose(frames[k][schema.POSE], truth[int(k)], atol=1e-9) for k in keys)


def test_list_topics(tmp_path, capsys):
    bag = tmp_path / "run"
    write_bag(bag)
    assert main(["preprocess", "rosbag", str(bag), "--list-topics"]) == 0
    out = capsys.readouterr().out
    assert "/points" in out and "sensor_msgs/msg/PointCloud2" in out and "/odom" in out and "nav_msgs/msg/Odometry" in out


def test_nan_rows_dropped_and_a_dropped_scan_splits_the_log(tmp_path, capsys):
    bag = tmp_path / "run"
    write_bag(bag, scans=7, nan_rows=10, drop=(4,))
    out = tmp_path / "log.h5"
    assert main(["preprocess", "rosbag", str(bag), str(out), "--lidar-topic", "/points", "--pose-topic", "/odom",
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "2 segments" in text and "NaN/Inf points dropped" in text
    keys, frames, attrs = read_log(out)
    assert len(keys) == 6 and len(attrs[schema.ATTR_SEGMENT_STARTS]) == 2
    assert schema.EGO_MOTION not in frames[keys[3]]                    # no ego motion across the gap


def test_kiss_icp_odometry(tmp_path, capsys):
    pytest.importorskip("kiss_icp")
    bag = tmp_path / "run"
    write_bag(bag, odometry=False, tf=False)
    out = tmp_path / "log.h5"
    rc = main(["preprocess", "rosbag", str(bag), str(out), "--lidar-topic", "/points", "--odometry", "kiss-icp",
               "--odometry-max-range", "30", "--no-progress"])
    assert rc == 0 and "odometry (KISS-ICP)" in capsys.readouterr().out
    keys, frames, _ = read_log(out)
    steps = np.diff(np.stack([frames[k][schema.POSE][:3, 3] for k in keys]), axis=0)
    assert np.abs(steps - [0.3, 0, 0]).max() < 0.03


@pytest.mark.parametrize("args, words", [
    (["--lidar-topic", "/lidar", "--pose-topic", "/odom"], ["no topic '/lidar'", "PointCloud2 topics: /points"]),
    (["--lidar-topic", "/odom", "--pose-topic", "/odom"], ["/odom is nav_msgs/msg/Odometry, not sensor_msgs/msg/PointCloud2"]),
    (["--lidar-topic", "/points"], ["exactly one pose source"]),
    (["--lidar-topic", "/points", "--pose-topic", "/odom", "--tf", "world:base_link"], ["exactly one pose source"]),
    (["--lidar-topic", "/points", "--pose-topic", "/points"], ["pose topic '/points' is sensor_msgs/msg/PointCloud2"]),
    (["--lidar-topic", "/points", "--tf", "world"], ["give PARENT:CHILD"]),
])
def test_slips_are_one_line(tmp_path, capsys, args, words):
    bag = tmp_path / "run"
    write_bag(bag)
    out = tmp_path / "log.h5"
    rc = main(["preprocess", "rosbag", str(bag), str(out), *args, "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err
    assert not out.exists()


def test_missing_bag_and_poses_not_covering_the_scans(tmp_path, capsys):
    rc = main(["preprocess", "rosbag", str(tmp_path / "nope"), str(tmp_path / "x.h5"), "--lidar-topic", "/points",
               "--pose-topic", "/odom"])
    assert rc == 1 and "no such bag" in capsys.readouterr().err
    bag = tmp_path / "run"
    write_bag(bag, tf=False)
    # /tf edge that the bag does not have: no poses at all
    rc = main(["preprocess", "rosbag", str(bag), str(tmp_path / "x.h5"), "--lidar-topic", "/points",
               "--tf", "world:base_link", "--no-progress"])
    assert rc == 1 and "needs a /tf topic" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_extrinsic_applied(tmp_path):
    from deltaflow.data.rosbag import read_bag

    bag = tmp_path / "run"
    write_bag(bag, scans=2)
    with_static = read_bag(bag, "/points", pose_topic="/odom")
    bag2 = tmp_path / "run2"
    write_bag(bag2, scans=2, tf_static=False)
    without = read_bag(bag2, "/points", pose_topic="/odom")
    assert with_static.stamps == without.stamps and len(with_static.stamps) == 2
    first_with, first_without = next(iter(with_static))[1], next(iter(without))[1]   # scans read on demand
    moved = first_without @ MOUNT[:3, :3].T + MOUNT[:3, 3]
    assert np.allclose(first_with, moved, atol=1e-6)
    assert "with /tf_static" in with_static.notes[0] and "is the base frame" in without.notes[0]


def test_a_preprocessed_log_written_as_a_bag_reads_back_the_same(simulated_training_data, tmp_path):
    """deltaflow/sim/rosbag_writer.py (the own-LiDAR benchmark's bags): a log → a ROS 2 bag with /odom →
    preprocess rosbag gives the same stamps, points and poses."""
    from deltaflow.data.h5io import open_log
    from deltaflow.data.rosbag import preprocess_rosbag
    from deltaflow.sim.rosbag_writer import LIDAR_TOPIC, ODOM_TOPIC, write_log_as_bag

    log = next((simulated_training_data / "train").glob("*.h5"))
    bag = tmp_path / "bag"
    n = write_log_as_bag(log, bag)
    out = tmp_path / "back.h5"
    preprocess_rosbag(bag, out, LIDAR_TOPIC, pose_topic=ODOM_TOPIC, progress=False)
    with open_log(log) as a, open_log(out) as b:
        assert list(a.timestamps) == list(b.timestamps) and len(a.timestamps) == n
        for t in a.timestamps:
            assert np.array_equal(a.read(t, schema.LIDAR), b.read(t, schema.LIDAR))
            assert np.allclose(a.read(t, schema.POSE), b.read(t, schema.POSE), atol=1e-9)


def test_a_wrong_extrinsic_fails_the_poses_check(tmp_path, capsys):
    """The LiDAR is mounted turned 90° about z, but /tf_static says it looks forward: its points reach the
    base frame turned, and the odometry's motion no longer fits them."""
    from deltaflow.geometry import se3_from_rt
    from deltaflow.sim.scene import rotation_z

    bag = tmp_path / "run"
    write_bag(bag, scans=4, mount=se3_from_rt(rotation_z(np.pi / 2), MOUNT[:3, 3]), static_mount=MOUNT)
    argv = ["preprocess", "rosbag", str(bag), str(tmp_path / "x.h5"), "--lidar-topic", "/points",
            "--pose-topic", "/odom", "--ground", "none", "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the poses do not fit the scans" in err
    assert "in another frame" in err and "extrinsic" in err, err
    assert not (tmp_path / "x.h5").exists()
    assert main(argv + ["--trust-poses"]) == 0
    assert "poses check: FAILED (trusted)" in capsys.readouterr().out
    with h5py.File(tmp_path / "x.h5") as h5:
        assert h5.attrs["pose_check"].startswith("poses check: FAILED (trusted)")


@pytest.mark.parametrize("kind, words", [
    ("nan_scan", "scan 1700000000050000000: 14,300 of 14,300 points have NaN/Inf in x, y or z (more than 90 %)"),
    ("nan_pose", "/odom message 2 (stamp 1700000000200000000): pose has NaN/Inf (position 0.6, nan, 0.0"),
])
def test_nan_scans_and_poses_are_one_line_errors(tmp_path, capsys, kind, words):
    bag = tmp_path / "run"
    write_bag(bag, scans=3, **({"nan_rows": 10**6} if kind == "nan_scan" else {"nan_pose_at": 2}))
    rc = main(["preprocess", "rosbag", str(bag), str(tmp_path / "x.h5"), "--lidar-topic", "/points",
               "--pose-topic", "/odom", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and words in err, err
    assert not (tmp_path / "x.h5").exists()


def test_a_bag_is_written_whole_or_not_at_all(simulated_training_data, tmp_path, monkeypatch):
    from deltaflow.atomic_write import OutputError
    from deltaflow.sim import rosbag_writer

    log = next((simulated_training_data / "train").glob("*.h5"))
    out = tmp_path / "bags"
    (out / "taken").mkdir(parents=True)
    with pytest.raises(OutputError, match="taken: it exists"):
        rosbag_writer.write_log_as_bag(log, out / "taken")

    def fail(*args):
        raise RuntimeError("disk full")

    monkeypatch.setattr(rosbag_writer, "_write_bag", fail)
    with pytest.raises(RuntimeError):
        rosbag_writer.write_log_as_bag(log, out / "bag")
    assert sorted(p.name for p in out.iterdir()) == ["taken"]     # no bag, no staging folder
