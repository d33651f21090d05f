"""``deltaflow preprocess ouster`` and ``… velodyne`` on real recordings (../shared/data/real): the vendors'
decoders through our pipeline, checked against the recordings' own published references."""
from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.geometry import inverse_se3
from deltaflow.sim.kitti_writer import KITTI_00_TR

OS_PCAP = "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
OS_POSES = "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"
VLP16 = "vlp16/1673400471837873222"


@pytest.fixture(scope="module")
def ouster_dir(real_recordings):
    pytest.importorskip("ouster.sdk", reason="ouster-sdk not installed (ouster extra)")
    return real_recordings / "ouster_os1_128"


@pytest.fixture(scope="module")
def velodyne_dir(real_recordings):
    pytest.importorskip("velodyne_decoder", reason="velodyne-decoder not installed (velodyne extra)")
    pytest.importorskip("rosbags", reason="rosbags not installed (rosbag extra)")
    return real_recordings / "velodyne_packets"


# --- Ouster ---------------------------------------------------------------------------------------

def test_ouster_pcap_and_osf_give_the_sdks_points(ouster_dir, tmp_path):
    from deltaflow.data.ouster import preprocess_ouster

    derived = [np.load(ouster_dir / "derived" / f"scan_{i:02d}.npz") for i in range(3)]
    for rec in (OS_PCAP, OS_PCAP.replace(".pcap", ".osf")):   # the pcap's metadata .json is found beside it
        out = tmp_path / f"{rec}.h5"
        s = preprocess_ouster(ouster_dir / rec, out, poses_path=ouster_dir / OS_POSES, deskew=False, progress=False)
        assert s["scans"] == 3 and s["pose_check"].startswith("poses check: ok")
        with open_log(out) as r:
            for t, d in zip(r.timestamps, derived):
                np.testing.assert_allclose(r.read(t, schema.LIDAR), d["points"], atol=1e-5)
                np.testing.assert_allclose(r.read(t, schema.POSE), d["pose_kitti"], atol=1e-9)
                dt = r.read(t, schema.LIDAR_DT)
                assert dt.min() > -0.055 and dt.max() < 0.055          # a 10 Hz scan around its middle
            assert r.frame_interval_s == pytest.approx(0.1, abs=1e-3)


def test_ouster_deskew_moves_points_by_the_motion_within_a_scan(ouster_dir, tmp_path):
    from deltaflow.data.ouster import preprocess_ouster

    kw = dict(poses_path=ouster_dir / OS_POSES, progress=False)
    s = preprocess_ouster(ouster_dir / OS_PCAP, tmp_path / "d.h5", **kw)
    preprocess_ouster(ouster_dir / OS_PCAP, tmp_path / "raw.h5", deskew=False, **kw)
    with open_log(tmp_path / "d.h5") as d, open_log(tmp_path / "raw.h5") as raw:
        t = d.timestamps[1]
        shift = np.linalg.norm(d.read(t, schema.LIDAR) - raw.read(t, schema.LIDAR), axis=1)
        dt = np.abs(d.read(t, schema.LIDAR_DT))
    # ≈ 2.5 m/s: a point 0.05 s from the middle of the scan moves ≈ 0.12 m; the middle stays
    assert 0.2 < s["max_skew_m"] < 0.3
    assert shift[dt < 0.002].max() < 0.01 and 0.08 < np.median(shift[dt > 0.045]) < 0.2


def test_ouster_camera_frame_poses_are_refused(ouster_dir, tmp_path, capsys):
    poses = np.loadtxt(ouster_dir / OS_POSES).reshape(-1, 3, 4)
    P = np.tile(np.eye(4), (len(poses), 1, 1))
    P[:, :3] = poses
    cam = KITTI_00_TR @ P @ inverse_se3(KITTI_00_TR)
    np.savetxt(tmp_path / "cam.txt", cam[:, :3].reshape(len(cam), 12))
    rc = main(["preprocess", "ouster", str(ouster_dir / OS_PCAP), str(tmp_path / "o.h5"), "--poses",
               str(tmp_path / "cam.txt"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "camera-frame poses" in err
    assert not list(tmp_path.glob("*.h5")) and not list(tmp_path.glob(".o.h5*"))


def test_ouster_pcap_without_metadata_is_one_line(ouster_dir, tmp_path, capsys):
    shutil.copy(ouster_dir / OS_PCAP, tmp_path / OS_PCAP)
    rc = main(["preprocess", "ouster", str(tmp_path / OS_PCAP), str(tmp_path / "o.h5"), "--odometry", "kiss-icp",
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "needs the sensor's metadata .json: pass --meta FILE" in err


def test_ouster_kiss_icp_cli(ouster_dir, tmp_path, capsys):
    pytest.importorskip("kiss_icp")
    assert main(["preprocess", "ouster", str(ouster_dir / OS_PCAP), str(tmp_path), "--odometry", "kiss-icp",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "kiss-icp (max range 100 m, deskewed)" in out and "poses check: ok" in out
    with h5py.File(tmp_path / OS_PCAP.replace(".pcap", ".h5")) as h5:
        assert h5.attrs["source"] == f"ouster:{OS_PCAP}" and len(h5.keys()) == 3


# --- Velodyne -------------------------------------------------------------------------------------

def _nebula_reference(velodyne_dir, sensor: str) -> np.ndarray:
    from pypcd4 import PointCloud

    (pcd,) = (velodyne_dir / sensor).glob("*.pcd")
    return PointCloud.from_path(pcd).numpy(("x", "y", "z")).astype(np.float64)


@pytest.mark.parametrize("sensor, model", [("vlp16", "VLP-16"), ("vlp32", "VLP-32C")])
def test_velodyne_bag_decodes_like_the_nebula_reference(velodyne_dir, sensor, model):
    """velodyne-decoder's points of the bag's scans against TIER IV nebula's decoded cloud of one of them:
    two independent decoders agree to millimetres."""
    from scipy.spatial import cKDTree

    from deltaflow.data.velodyne import read_scans

    (bag,) = [p for p in (velodyne_dir / sensor).iterdir() if p.is_dir()]
    scans = list(read_scans(bag, model))
    ref = _nebula_reference(velodyne_dir, sensor)
    dist = [cKDTree(s.points).query(ref)[0] for s in scans]
    best = min(dist, key=np.median)
    assert np.median(best) < 0.01 and np.quantile(best, 0.99) < 0.05
    other = _nebula_reference(velodyne_dir, "vlp32" if sensor == "vlp16" else "vlp16")
    assert np.median(cKDTree(scans[0].points).query(other)[0]) > 0.05       # the test can fail


def _bag_as_pcap(bag: Path, pcap: Path) -> None:
    """The bag's raw packets in a pcap, as the sensor sends them (Ethernet/IPv4/UDP to port 2368)."""
    import dpkt
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from deltaflow.data.velodyne import VELODYNE_MSGS

    store, types = get_typestore(Stores.ROS2_HUMBLE), {}
    for name, text in VELODYNE_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    with AnyReader([bag], default_typestore=store) as r, open(pcap, "wb") as fh:
        w = dpkt.pcap.Writer(fh)
        for conn, _, raw in r.messages():
            for p in r.deserialize(raw, conn.msgtype).packets:
                udp = dpkt.udp.UDP(sport=2368, dport=2368, data=bytes(p.data))
                udp.ulen = len(udp)
                ip = dpkt.ip.IP(src=bytes([192, 168, 1, 201]), dst=bytes([255] * 4), p=dpkt.ip.IP_PROTO_UDP, data=udp)
                ip.len = len(ip)
                eth = dpkt.ethernet.Ethernet(src=b"\x60\x76\x88\x00\x00\x01", dst=b"\xff" * 6,
                                             type=dpkt.ethernet.ETH_TYPE_IP, data=ip)
                w.writepkt(bytes(eth), ts=p.stamp.sec + p.stamp.nanosec * 1e-9)


def test_velodyne_pcap_and_bag_give_the_same_points(velodyne_dir, tmp_path, capsys):
    from scipy.spatial import cKDTree

    bag = velodyne_dir / VLP16
    _bag_as_pcap(bag, tmp_path / "vlp16.pcap")
    np.savetxt(tmp_path / "still.txt", np.tile(np.eye(4)[:3].ravel(), (4, 1)))   # the sensor stood still
    for src, name in ((bag, "bag.h5"), (tmp_path / "vlp16.pcap", "pcap.h5")):
        assert main(["preprocess", "velodyne", str(src), str(tmp_path / name), "--model", "VLP-16", "--poses",
                     str(tmp_path / "still.txt"), "--no-progress"]) == 0
        assert "poses check: ok" in capsys.readouterr().out
    with open_log(tmp_path / "bag.h5") as a, open_log(tmp_path / "pcap.h5") as b:
        assert len(a.timestamps) == len(b.timestamps) == 4
        assert np.abs(np.array(a.timestamps) - np.array(b.timestamps)).max() < 2e6      # ns: scan cuts differ a little
        pa = np.concatenate([a.read(t, schema.LIDAR) for t in a.timestamps])
        pb = np.concatenate([b.read(t, schema.LIDAR) for t in b.timestamps])
    assert abs(len(pa) - len(pb)) < 0.01 * len(pa)
    assert cKDTree(pa).query(pb)[0].max() < 1e-6          # every point of one is a point of the other


def test_velodyne_slips_are_one_line(velodyne_dir, tmp_path, capsys):
    bag = velodyne_dir / VLP16
    for argv, words in ((["--model", "VLP-99", "--odometry", "kiss-icp"], "unknown Velodyne model 'VLP-99'"),
                        (["--model", "VLP-16"], "give exactly one pose source"),
                        (["--model", "VLP-16", "--topic", "/points", "--odometry", "kiss-icp"],
                         "no velodyne_msgs/VelodyneScan topic '/points' (has /velodyne_packets)")):
        assert main(["preprocess", "velodyne", str(bag), str(tmp_path / "o.h5"), *argv, "--no-progress"]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, err
    assert not (tmp_path / "o.h5").exists()
