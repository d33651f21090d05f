"""Custom data: point-file readers, poses file, RANSAC ground, folder → HDF5."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.data import schema
from deltaflow.data.folder import FolderDataError, preprocess_folder, read_points, read_poses
from deltaflow.data.ground.fit import fit_ground_plane, ground_mask_ransac
from deltaflow.data.h5io import open_log
from deltaflow.geometry import relative_pose

PTS = np.array([[0.5, -1.25, 2.0], [3.0, 4.0, -0.75], [-7.5, 0.0, 1e3]], dtype=np.float32)


def _write_ply_binary(path, pts):
    header = ("ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 3\n"
              "property float x\nproperty float y\nproperty float z\nproperty uchar intensity\nend_header\n")
    rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1")])
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:, 0], pts[:, 1], pts[:, 2], 7
    path.write_bytes(header.encode() + rec.tobytes())


def test_point_readers(tmp_path):
    np.save(tmp_path / "a.npy", np.c_[PTS, np.ones(3)])
    np.c_[PTS, np.full(3, 0.5, np.float32)].astype(np.float32).tofile(tmp_path / "b.bin")
    _write_ply_binary(tmp_path / "c.ply", PTS)
    (tmp_path / "d.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nend_header\n" + "\n".join(" ".join(map(str, p)) for p in PTS) + "\n")
    (tmp_path / "e.pcd").write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
                                    "COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
                                    + "\n".join(" ".join(map(str, p)) + " 1" for p in PTS) + "\n")
    head = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n"
    (tmp_path / "f.pcd").write_bytes(head + PTS.astype("<f4").tobytes())
    for name in ("a.npy", "b.bin", "c.ply", "d.ply", "e.pcd", "f.pcd"):
        got = read_points(tmp_path / name)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, PTS, err_msg=name)
    (tmp_path / "g.bin").write_bytes(b"\x00" * 10)
    with pytest.raises(FolderDataError, match=r"g.bin: size 10 bytes is not a multiple of 16 \(4 × float32"):
        read_points(tmp_path / "g.bin")


def test_poses_file_formats(tmp_path):
    files = [tmp_path / f"{i}.npy" for i in (1, 2)]
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    (tmp_path / "p.txt").write_text("# kitti style\n" + " ".join(map(str, np.eye(4)[:3].ravel())) + "\n"
                                    + " ".join(map(str, T[:3].ravel())) + "\n")
    np.testing.assert_array_equal(read_poses(tmp_path / "p.txt", files)[1], T)
    (tmp_path / "q.txt").write_text("2 " + " ".join(map(str, T.ravel())) + "\n1 " + " ".join(map(str, np.eye(4).ravel())) + "\n")
    np.testing.assert_array_equal(read_poses(tmp_path / "q.txt", files)[1], T)  # matched by stem
    bad = T.copy()
    bad[0, 0] = 2.0
    np.save(tmp_path / "bad.npy", np.stack([np.eye(4), bad]))
    with pytest.raises(ValueError, match="2.npy.*not a rigid transform"):
        read_poses(tmp_path / "bad.npy", files)
    with pytest.raises(FolderDataError, match=r"1 poses for 2 frames \(one pose per point file or scan\)"):
        np.save(tmp_path / "one.npy", np.eye(4)[None])
        read_poses(tmp_path / "one.npy", files)


def _scene(rng, n_ground=4000, slope=0.05, z0=-1.7):
    xy = rng.uniform(-30, 30, size=(n_ground, 2))
    ground = np.c_[xy, z0 + slope * xy[:, 0] + rng.normal(0, 0.03, n_ground)]
    car = np.c_[rng.uniform(5, 9, (800, 1)), rng.uniform(-1, 1, (800, 1)), rng.uniform(0.5, 1.5, (800, 1))]
    car[:, 2] += z0 + slope * car[:, 0]                       # 0.5–1.5 m above the local ground
    wall = np.c_[rng.uniform(-30, 30, (1500, 1)), np.full((1500, 1), 25.0), rng.uniform(0, 6, (1500, 1)) + z0]
    return np.concatenate([ground, car, wall]).astype(np.float32), n_ground


def test_ransac_ground_on_a_sloped_scene():
    rng = np.random.default_rng(0)
    pts, n_ground = _scene(rng)
    plane = fit_ground_plane(pts, seed=0)
    # True plane z = -1.7 + 0.05 x → normal ∝ (−0.05, 0, 1), offset 1.7 / |(−0.05, 0, 1)|.
    true_n = np.array([-0.05, 0.0, 1.0]) / np.linalg.norm([-0.05, 0.0, 1.0])
    assert np.degrees(np.arccos(plane[:3] @ true_n)) < 0.5
    assert plane[3] == pytest.approx(1.7 * true_n[2], abs=0.02)
    g = ground_mask_ransac(pts, 0.3, seed=0)
    assert g[:n_ground].all()                       # noise 3 cm ≪ 0.3 m
    assert not g[n_ground:n_ground + 800].any()     # car points ≥ 0.5 m above ground
    wall_low = pts[n_ground + 800:, 2] - (-1.7 + 0.05 * pts[n_ground + 800:, 0]) <= 0.3 / true_n[2]
    assert np.array_equal(g[n_ground + 800:], wall_low)


def test_preprocess_folder_end_to_end(tmp_path):
    rng = np.random.default_rng(1)
    world, _ = _scene(rng, n_ground=1500)
    poses = []
    for i in range(3):   # one static scene seen from a sensor moving 1.2 m along x per frame
        pts = (world - [1.2 * i, 0.0, 0.0]).astype(world.dtype)
        np.save(tmp_path / f"{(i + 1) * 100}.npy", pts)  # stems 100, 200, 300: numeric order
        T = np.eye(4)
        T[0, 3] = 1.2 * i
        poses.append(T)
    np.save(tmp_path / "poses.npy", np.stack(poses))
    out = tmp_path / "out" / "custom.h5"
    s = preprocess_folder(tmp_path, out, progress=False, frame_rate_hz=20.0)
    assert s["frames"] == 3
    with open_log(out) as r:
        assert r.timestamps == [100, 200, 300] and r.frame_interval_s == pytest.approx(0.05)
        assert np.array_equal(r.read(100, schema.LIDAR), np.load(tmp_path / "100.npy"))
        np.testing.assert_array_equal(r.read(200, schema.EGO_MOTION), relative_pose(poses[2], poses[1]))
        assert r.read(100, schema.GROUND_MASK)[:1500].mean() > 0.99
    with pytest.raises(FolderDataError, match="no poses.txt or poses.npy"):
        (tmp_path / "poses.npy").unlink()
        preprocess_folder(tmp_path, tmp_path / "x.h5", progress=False)


def test_pcd_in_every_pcl_encoding_and_ply_written_by_their_libraries(tmp_path):
    """Files written by pypcd4 (ascii, binary, binary_compressed) and plyfile read back exactly."""
    from plyfile import PlyData, PlyElement
    from pypcd4 import Encoding, PointCloud

    from deltaflow.data.folder import read_points

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-30, 30, (500, 3)).astype(np.float32)
    cols = np.c_[xyz, rng.uniform(0, 1, 500).astype(np.float32)]
    for enc in (Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED):
        path = tmp_path / f"{enc.value}.pcd"
        PointCloud.from_points(cols, ("x", "y", "z", "intensity"), (np.float32,) * 4).save(path, encoding=enc)
        got = read_points(path)
        assert np.allclose(got, xyz, atol=1e-5 if enc == Encoding.ASCII else 0), enc
    vertex = np.array([tuple(r) + (7,) for r in xyz],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("ring", "u2")])
    for text in (False, True):
        path = tmp_path / f"p{int(text)}.ply"
        PlyData([PlyElement.describe(vertex, "vertex")], text=text).write(str(path))
        assert np.allclose(read_points(path), xyz, atol=1e-5 if text else 0)


@pytest.mark.parametrize("height, slope", [(0.0, 0.0), (-1.73, 0.0), (0.3, 0.04), (-2.5, 0.02)])
def test_linefit_ground_in_any_frame_height(height, slope):
    """linefit finds sloped ground whatever the frame's height above it (ego frame at ground level or a
    sensor frame), and keeps walls and a car above it; the RANSAC plane as the fallback does too."""
    pytest.importorskip("linefit")
    from deltaflow.data.ground import ground_mask, resolve_ground_method

    rng = np.random.default_rng(0)
    r, a = rng.uniform(3, 40, 20000), rng.uniform(-np.pi, np.pi, 20000)
    x, y = r * np.cos(a), r * np.sin(a)
    ground = np.c_[x, y, height + slope * x + rng.normal(0, 0.02, 20000)]
    wall = np.c_[rng.uniform(-20, 20, 5000), np.full(5000, 8.0), height + slope * 8 + rng.uniform(0.3, 3, 5000)]
    car = np.c_[rng.uniform(4, 8, 3000), rng.uniform(-3, -1, 3000), height + slope * 6 + rng.uniform(0.4, 1.6, 3000)]
    pts = np.concatenate([ground, wall, car]).astype(np.float32)
    assert resolve_ground_method("auto") == "linefit"
    for method in ("linefit", "ransac"):
        gm, used = ground_mask(pts, method)
        assert used == method and gm[:20000].mean() > 0.99 and gm[20000:].mean() < 0.03, method
    assert not ground_mask(pts, "none")[0].any()
    # A sparse cloud (too few points per angular segment for linefit): the RANSAC plane instead.
    sparse = pts[::40]
    gm, used = ground_mask(sparse, "linefit")
    assert used == "ransac" and gm[:500].mean() > 0.99
