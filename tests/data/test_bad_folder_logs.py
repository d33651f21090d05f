"""Messy point folders: .bin files of another layout than declared, NaN and implausible points, one
frame, duplicated or missing frames (gaps → segments), conflicting poses; the CLI's one-line errors,
its help, and no output left behind by a failed run."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deltaflow.cli.main import build_parser, main
from deltaflow.data import schema
from deltaflow.data.dataset import SceneFlowDataset
from deltaflow.data.folder import BinLayout, FolderDataError, preprocess_folder, read_points
from deltaflow.data.h5io import open_log

EYE = " ".join(map(str, np.eye(4)[:3].ravel()))


def scan(n_rings: int = 32, per_ring: int = 250, seed: int = 0) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring in scan order (ring by ring, by azimuth), as sensors write."""
    rng = np.random.default_rng(seed)
    az = np.tile(np.linspace(-np.pi, np.pi, per_ring, endpoint=False), n_rings)
    ring = np.repeat(np.arange(n_rings), per_ring)
    rng_m = 8.0 + 3.0 * np.sin(3 * az) + 0.2 * ring
    elev = np.deg2rad(-15 + ring * 0.5)
    xyz = np.c_[rng_m * np.cos(az), rng_m * np.sin(az), rng_m * np.tan(elev)]
    return np.c_[xyz, rng.integers(0, 256, len(az)), ring].astype(np.float32)


def _folder(tmp_path: Path, frames: dict[str, np.ndarray], poses: str | None = None) -> Path:
    src = tmp_path / "scans"
    src.mkdir()
    for name, arr in frames.items():
        (np.save(src / name, arr) if name.endswith(".npy") else arr.tofile(src / name))
    (src / "poses.txt").write_text(poses if poses is not None else "\n".join([EYE] * len(frames)) + "\n")
    return src


def _cli_error(argv: list[str], capsys) -> str:
    """Run the CLI: exit status 1 and exactly one stderr line, ``deltaflow preprocess: error: …``."""
    rc = main(argv + ["--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and err.startswith("deltaflow preprocess: error: "), err
    return err


# --- .bin layouts -------------------------------------------------------------------------------
def test_float64_bin_read_as_float32_names_the_likely_layout(tmp_path, capsys):
    pts = scan()[:, :4].astype(np.float64)
    src = _folder(tmp_path, {"000000.bin": pts, "000001.bin": pts})
    out = tmp_path / "out.h5"
    err = _cli_error(["preprocess", "folder", str(src), str(out)], capsys)
    assert f"{src / '000000.bin'}: " in err and "beyond 5,000 m" in err
    assert "looks like float64 × 4 (32 bytes per point): pass --bin-layout x,y,z,intensity:float64" in err
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))
    assert main(["preprocess", "folder", str(src), str(out), "--bin-layout", "x,y,z,intensity:float64",
                 "--ground", "none", "--no-progress"]) == 0
    with open_log(out) as r:
        np.testing.assert_array_equal(r.read(0, schema.LIDAR), pts[:, :3].astype(np.float32))


def test_float64_bin_of_unordered_points_too(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "a.bin"
    np.c_[rng.uniform(-50, 50, (3000, 3)), rng.uniform(0, 1, 3000)].tofile(path)
    with pytest.raises(FolderDataError, match=r"a\.bin: .* looks like float64 × 4 \(32 bytes per point\)"):
        read_points(path)


def test_five_column_bin_whose_size_does_not_fit(tmp_path):
    path = tmp_path / "a.bin"
    data = scan()[:-1]                     # 7,999 points × 20 bytes: not a multiple of 16
    data.tofile(path)
    with pytest.raises(FolderDataError) as err:
        read_points(path)
    assert str(err.value) == (f"{path}: size 159,980 bytes is not a multiple of 16 (4 × float32, layout "
                              f"x,y,z,intensity:float32); looks like float32 × 5 (20 bytes per point): "
                              f"pass --bin-layout x,y,z,intensity,_:float32")
    np.testing.assert_array_equal(read_points(path, "x,y,z,intensity,ring"), data[:, :3])


def test_five_column_bin_whose_size_happens_to_fit(tmp_path):
    path = tmp_path / "a.bin"
    scan().tofile(path)                    # 8,000 points × 20 bytes = 10,000 records of 16 bytes
    with pytest.raises(FolderDataError, match=r"a\.bin: its records do not look like 4 × float32 .* looks like "
                                              r"float32 × 5 \(20 bytes per point\)"):
        read_points(path)


def test_five_column_bin_of_unordered_points_whose_size_happens_to_fit(tmp_path):
    # The reported case: 100,000 points of 5 float32 columns read as 125,000 points of 4.
    rng = np.random.default_rng(2)
    n = 100_000
    np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 3, n), rng.uniform(0, 1, n),
          rng.integers(0, 32, n)].astype(np.float32).tofile(tmp_path / "a.bin")
    with pytest.raises(FolderDataError, match=r"a\.bin: its records do not look like 4 × float32 \(layout "
                                              r"x,y,z,intensity:float32\): its columns hold the same mix of values"):
        read_points(tmp_path / "a.bin")
    assert len(read_points(tmp_path / "a.bin", "x,y,z,intensity,ring")) == n


@pytest.mark.parametrize("columns, layout", [(4, "x,y,z,intensity"), (3, "x,y,z"), (6, "x,y,z,intensity,ring,_"),
                                             (5, "x,y,z,intensity,ring")])
def test_declared_layouts_of_scan_ordered_files_are_accepted(tmp_path, columns, layout):
    data = np.c_[scan(), np.zeros(8000)][:, :columns].astype(np.float32)
    data.tofile(tmp_path / "a.bin")
    np.testing.assert_array_equal(read_points(tmp_path / "a.bin", layout), data[:, :3])


@pytest.mark.parametrize("seed", range(4))
def test_declared_layouts_of_unordered_files_are_accepted(tmp_path, seed):
    # No scan order and look-alike columns leave little evidence: a correct layout must never be refused.
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1024, 6000))
    for cols in (3, 4, 5, 6):
        data = np.c_[rng.uniform(-50, 50, (n, 3)), rng.choice([rng.uniform(0, 1, (n, 8)), rng.normal(size=(n, 8)),
                                                               rng.uniform(-50, 50, (n, 8)), np.zeros((n, 8))])]
        data = data[:, :cols].astype(np.float32)
        data.tofile(tmp_path / "a.bin")
        layout = ",".join(["x", "y", "z", *[f"c{k}" for k in range(3, cols)]])
        np.testing.assert_array_equal(read_points(tmp_path / "a.bin", layout), data[:, :3])
        data.astype(np.float64).tofile(tmp_path / "b.bin")
        np.testing.assert_array_equal(read_points(tmp_path / "b.bin", layout + ":float64"), data[:, :3])


def test_bin_layout_syntax():
    assert BinLayout.parse("x,y,z,i,t:float64").record_bytes == 40
    layout = BinLayout.parse("intensity, x, y, z")        # x, y, z need not come first
    assert layout.xyz_columns == [1, 2, 3] and str(layout) == "intensity,x,y,z:float32"
    assert BinLayout.coerce(5) == BinLayout.parse("x,y,z,_,_")
    for bad, why in (("x,y,intensity", "including x, y and z"), ("x,y,z:int8", "unknown type 'int8'"),
                     ("x,y,z,x", "column\\(s\\) x named twice"), ("x,,y,z", "including x, y and z")):
        with pytest.raises(ValueError, match=why):
            BinLayout.parse(bad)
    with pytest.raises(ValueError, match="at least 3 columns"):
        BinLayout.coerce(2)


def test_layout_column_order_is_respected(tmp_path):
    data = scan()
    np.c_[data[:, 3], data[:, :3]].astype(np.float32).tofile(tmp_path / "a.bin")
    np.testing.assert_array_equal(read_points(tmp_path / "a.bin", "intensity,x,y,z"), data[:, :3])


def test_cli_bad_bin_layout_options(tmp_path, capsys):
    src = _folder(tmp_path, {"0.bin": scan()[:, :4], "1.bin": scan()[:, :4]})
    err = _cli_error(["preprocess", "folder", str(src), str(tmp_path / "o.h5"), "--bin-layout", "x,y:float32"], capsys)
    assert "bin layout 'x,y:float32': name the columns" in err
    err = _cli_error(["preprocess", "folder", str(src), str(tmp_path / "o.h5"), "--bin-layout", "x,y,z,i",
                      "--bin-columns", "4"], capsys)
    assert "give --bin-layout or --bin-columns, not both" in err
    assert main(["preprocess", "folder", str(src), str(tmp_path / "o.h5"), "--bin-columns", "4", "--ground", "none",
                 "--no-progress"]) == 0


# --- points -------------------------------------------------------------------------------------
def test_nan_points_are_dropped_and_counted_unless_nearly_all(tmp_path, capsys):
    a = scan(n_rings=4)[:, :3].copy()
    b = a.copy()
    b[::10, 2] = np.nan                       # 10 % no-return points: dropped and counted
    src = _folder(tmp_path, {"0.npy": a, "1.npy": b})
    s = preprocess_folder(src, tmp_path / "o.h5", ground="none", progress=False)
    assert s["nan_points_dropped"] == 100 and s["points"] == 1900
    b = a.copy()
    b[np.arange(len(b)) % 20 != 0, 0] = np.nan   # 95 %: a broken frame
    np.save(src / "1.npy", b)
    err = _cli_error(["preprocess", "folder", str(src), str(tmp_path / "o.h5")], capsys)
    assert f"{src / '1.npy'}: 950 of 1,000 points (95%) have NaN/Inf in x, y or z" in err
    assert not (tmp_path / "o.h5").exists()   # the earlier output of this folder is gone too


def test_implausible_and_zero_points_are_errors(tmp_path):
    millimetres = scan(n_rings=4)[:, :3] * 1000
    np.save(tmp_path / "mm.npy", millimetres)
    with pytest.raises(FolderDataError, match=r"mm\.npy: 860 of 1,000 points beyond 5,000 m \(column y, largest "
                                              r"\|value\| 1\.16e\+04\): not metres in the sensor frame\?"):
        read_points(tmp_path / "mm.npy")
    np.zeros((64, 4), np.float32).tofile(tmp_path / "zero.bin")
    with pytest.raises(FolderDataError, match=r"zero\.bin: every point is \(0, 0, 0\)"):
        read_points(tmp_path / "zero.bin")


def test_structured_npy_and_bad_npy(tmp_path):
    rec = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("i", "u1")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    np.save(tmp_path / "s.npy", rec)
    np.testing.assert_array_equal(read_points(tmp_path / "s.npy"), [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    np.save(tmp_path / "b.npy", np.ones((5, 2)))
    with pytest.raises(FolderDataError, match=r"b\.npy: expected an \(N, >=3\) array, got shape \(5, 2\)"):
        read_points(tmp_path / "b.npy")
    (tmp_path / "c.pcd").write_text("VERSION 0.7\nFIELDS x y z\nPOINTS 1\n")
    with pytest.raises(FolderDataError, match=r"c\.pcd: not a PCD file"):
        read_points(tmp_path / "c.pcd")


# --- frames, timing, poses ----------------------------------------------------------------------
def test_a_single_frame_folder_is_an_error(tmp_path, capsys):
    src = _folder(tmp_path, {"000000.bin": scan()[:, :4]})
    err = _cli_error(["preprocess", "folder", str(src), str(tmp_path)], capsys)
    assert f"{src}: a single frame (000000.bin) gives no flow pair; a log needs at least two frames" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scans"]


def test_missing_frame_numbers_split_the_log(tmp_path, capsys, caplog):
    pts = scan(n_rings=4)[:, :4]
    names = ["000000.bin", "000001.bin", "000002.bin", "000004.bin", "000005.bin"]   # 000003 dropped
    poses = []
    for i, _ in enumerate(names):
        T = np.eye(4)
        T[0, 3] = float(i)
        poses.append(" ".join(map(str, T[:3].ravel())))
    # the sensor moves 1 m along x per frame: the points, in its frame, move back as much
    src = _folder(tmp_path, {n: pts - np.float32([i, 0, 0, 0]) for i, n in enumerate(names)}, "\n".join(poses) + "\n")
    assert main(["preprocess", "folder", str(src), str(tmp_path), "--ground", "none", "--no-progress"]) == 0
    assert "frames: 5, points: 5,000, 2 segments (split at gaps)" in capsys.readouterr().out
    assert "scans: gap of 2 between sweeps 000002.bin and 000004.bin (nominal 1: about 1 missing)" in caplog.text
    with open_log(tmp_path / "scans.h5") as r:
        assert r.segment_starts == [0, 3] and list(r.attrs[schema.ATTR_SEGMENT_STARTS]) == ["0", "4"]
        assert [r.has(t, schema.EGO_MOTION) for t in r.timestamps] == [True, True, False, True, False]
    ds = SceneFlowDataset(tmp_path / "scans.h5", num_frames=3, index="all")
    assert [[f.timestamp for f in ds[i].frames] for i in range(len(ds))] == [[0, 0, 1], [0, 1, 2], [4, 4, 5]]


def test_duplicated_and_too_close_frame_numbers(tmp_path):
    pts = scan(n_rings=4)[:, :4]
    src = _folder(tmp_path, {"1.bin": pts, "01.npy": pts[:, :3], "2.bin": pts})
    with pytest.raises(FolderDataError, match=r"scans: point files 01\.npy and 1\.bin have the same frame number 1"):
        preprocess_folder(src, tmp_path / "o.h5", progress=False)
    for stale in ("01.npy", "1.bin", "2.bin"):
        (src / stale).unlink()
    for n in (10, 20, 30, 31, 40, 50):     # steps 10 10 1 9 10: 31 is a stray frame
        pts.tofile(src / f"{n}.bin")
    (src / "poses.txt").write_text("\n".join([EYE] * 6) + "\n")
    with pytest.raises(FolderDataError, match=r"scans: sweeps 30\.bin and 31\.bin are 1 apart, under half the "
                                              r"nominal 10 \(the median interval\)"):
        preprocess_folder(src, tmp_path / "o.h5", progress=False)
    assert not (tmp_path / "o.h5").exists()


def test_numbered_names_are_ordered_by_number(tmp_path):
    pts = scan(n_rings=4)[:, :3]
    src = _folder(tmp_path, {f"scan_{i}.npy": pts + i for i in (8, 9, 10, 11)})
    # a test of the order only: the scans move under constant poses
    preprocess_folder(src, tmp_path / "o.h5", ground="none", progress=False, trust_poses=True)
    with open_log(tmp_path / "o.h5") as r:  # scan_10 after scan_9, not after scan_1…
        assert [float(r.read(k, schema.LIDAR)[0, 0] - pts[0, 0]) for k in r.timestamps] == [8, 9, 10, 11]


def test_pose_lines_matched_by_stem(tmp_path):
    pts = scan(n_rings=4)[:, :3]
    T = np.eye(4)
    T[1, 3] = 2.5
    line = {0: f"0 {EYE}", 1: "1 " + " ".join(map(str, T[:3].ravel()))}
    src = _folder(tmp_path, {"0.npy": pts, "1.npy": pts - [0, 2.5, 0]}, f"{line[1]}\n{line[0]}\n{line[1]}\n")
    preprocess_folder(src, tmp_path / "o.h5", ground="none", progress=False)  # a repeated identical line merges
    with open_log(tmp_path / "o.h5") as r:
        np.testing.assert_array_equal(r.read(1, schema.POSE), T)
    (src / "poses.txt").write_text(f"{line[0]}\n{line[1]}\n1 {EYE}\n")
    with pytest.raises(FolderDataError, match=r"poses\.txt: frame 1 has two different poses \(lines 2 and 3\)"):
        preprocess_folder(src, tmp_path / "o.h5", progress=False)
    assert not (tmp_path / "o.h5").exists()
    (src / "poses.txt").write_text(f"{line[0]}\n")
    with pytest.raises(FolderDataError, match=r"poses\.txt: no pose for 1 frame\(s\): 1"):
        preprocess_folder(src, tmp_path / "o.h5", progress=False)
    (src / "poses.txt").write_text(f"{EYE}\n{EYE.replace('0.0', 'zero', 1)}\n")
    with pytest.raises(FolderDataError, match=r"poses\.txt: line 2: pose lines hold 12 or 16 numbers"):
        preprocess_folder(src, tmp_path / "o.h5", progress=False)


# --- CLI ----------------------------------------------------------------------------------------
def _subparsers(parser):
    return next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices


def test_every_preprocess_option_has_help():
    pre = _subparsers(build_parser())["preprocess"]
    assert all(action.help for action in pre._actions)
    for name, sub in _subparsers(pre).items():
        for action in sub._actions:
            assert action.help, f"preprocess {name}: {action.dest} has no help"


def test_folder_help_documents_point_and_pose_formats(capsys):
    with pytest.raises(SystemExit) as done:
        main(["preprocess", "folder", "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for word in (".npy", ".bin", ".ply", ".pcd", "binary_compressed", "--bin-layout", "x,y,z,i,t:float64",
                 "(F, 4, 4)", "12 numbers", "frame stem", "gap", "90 %", "5 km"):
        assert word in text, word


def test_an_output_name_ending_in_a_slash_is_a_folder(tmp_path, capsys):
    pts = scan(n_rings=4)[:, :3]
    src = _folder(tmp_path, {"0.npy": pts, "1.npy": pts})
    assert main(["preprocess", "folder", str(src), f"{tmp_path / 'new'}/", "--ground", "none", "--no-progress"]) == 0
    assert (tmp_path / "new" / "scans.h5").is_file()          # not a file named "new"
    assert main(["preprocess", "folder", str(src), str(tmp_path / "one.h5"), "--ground", "none", "--no-progress"]) == 0
    assert (tmp_path / "one.h5").is_file()
