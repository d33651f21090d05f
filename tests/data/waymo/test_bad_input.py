"""Bad Waymo input → one clear line naming the file, the record and the field; nothing written."""
from __future__ import annotations

import shutil
import struct
import zlib

import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.data.waymo import proto
from deltaflow.data.waymo.frame import decode_frame, encode_matrix
from deltaflow.data.waymo.tfrecord import WaymoDataError, encode_record, masked_crc32c, read_records, write_records


def test_masked_crc_of_known_values():
    # CRC32C("123456789") = 0xE3069283 (RFC 3720 check value); masked = rot15 + 0xa282ead8
    crc = 0xE3069283
    assert masked_crc32c(b"123456789") == (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF
    rec = encode_record(b"abc")
    assert struct.unpack("<Q", rec[:8])[0] == 3 and rec[12:15] == b"abc" and len(rec) == 19


def test_round_trip_truncation_and_corruption(tmp_path):
    path = write_records(tmp_path / "a.tfrecord", [b"first", b"second record" * 10])
    assert list(read_records(path)) == [b"first", b"second record" * 10]
    data = path.read_bytes()
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(data[:-7])
    with pytest.raises(WaymoDataError, match=r"cut\.tfrecord: record 1 \(byte 21\): truncated record"):
        list(read_records(cut))
    bad = bytearray(data)
    bad[40] ^= 0xFF                      # a byte of record 1's data (its header is bytes 21-32)
    (tmp_path / "bad.tfrecord").write_bytes(bytes(bad))
    with pytest.raises(WaymoDataError, match=r"bad\.tfrecord: record 1 \(byte 21\): data CRC mismatch"):
        list(read_records(tmp_path / "bad.tfrecord"))
    bad = bytearray(data)
    bad[0] ^= 0x01                       # record 0's length
    (tmp_path / "len.tfrecord").write_bytes(bytes(bad))
    with pytest.raises(WaymoDataError, match=r"record 0 \(byte 0\): length CRC mismatch"):
        list(read_records(tmp_path / "len.tfrecord"))


def _frame(flow: bool = True, flow_channels: int = 4, flow_class: float = 1.0) -> proto.Frame:
    f = proto.Frame()
    f.context.name = "seg"
    f.timestamp_micros = 1
    f.pose.transform.extend(np.eye(4).reshape(-1).tolist())
    c = f.context.laser_calibrations.add()
    c.name = proto.LASER_TOP
    c.beam_inclinations.extend([-0.1, 0.0])
    c.extrinsic.transform.extend(np.eye(4).reshape(-1).tolist())
    laser = f.lasers.add()
    laser.name = proto.LASER_TOP
    image = np.full((2, 3, 4), -1.0, np.float32)
    image[0, 1, 0] = 10.0
    laser.ri_return1.range_image_compressed = encode_matrix(image)
    if flow:
        fl = np.zeros((2, 3, flow_channels), np.float32)
        fl[..., -1] = flow_class
        laser.ri_return1.range_image_flow_compressed = encode_matrix(fl)
    return f


def test_decode_one_pixel():
    f = decode_frame(_frame().SerializeToString(), "x")
    # row 0 = highest beam (0.0 rad); column 1 of 3 looks along π − 2π·1.5/3 = 0 (straight ahead)
    assert np.allclose(f.points, [[10.0, 0.0, 0.0]], atol=1e-12) and f.flow_class.tolist() == [1]


@pytest.mark.parametrize("frame, message", [
    (_frame(flow=False), "TOP ri_return1.range_image_flow_compressed (field 5) missing: a scene-flow release record"),
    (_frame(flow_channels=3), "range_image_flow is [2, 3, 3]; expected [2, 3, 4] (vx, vy, vz, class)"),
    (_frame(flow_class=7.0), "range_image_flow class 7 is not one of -1..4"),
])
def test_bad_frames_name_the_field(frame, message):
    with pytest.raises(WaymoDataError, match=r"^seg\.tfrecord: record 3: ") as err:
        decode_frame(frame.SerializeToString(), "seg.tfrecord: record 3")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_blobs():
    f = _frame()
    f.lasers[0].ri_return1.range_image_compressed = b"not zlib"
    with pytest.raises(WaymoDataError, match="range_image_compressed: not zlib data"):
        decode_frame(f.SerializeToString(), "r")
    f = _frame()
    f.lasers[0].ri_return1.range_image_compressed = zlib.compress(b"\x0a\x04abcd\x12\x02\x08\x05")
    with pytest.raises(WaymoDataError, match=r"shape \[5\] does not fit 1 values"):
        decode_frame(f.SerializeToString(), "r")
    f = _frame()
    f.ClearField("pose")
    with pytest.raises(WaymoDataError, match="Frame.pose missing"):
        decode_frame(f.SerializeToString(), "r")


def test_cli_reports_each_bad_segment_in_one_line(tmp_path, straight_segment, capsys):
    raw = tmp_path / "raw"
    raw.mkdir()
    good = raw / straight_segment.path.name
    shutil.copy(straight_segment.path, good)
    data = good.read_bytes()
    (raw / "segment-cut.tfrecord").write_bytes(data[: len(data) // 2])
    f0, f1 = _frame(flow=False), _frame(flow=False)
    f1.timestamp_micros = 100_001
    write_records(raw / "segment-noflow.tfrecord", [f0.SerializeToString(), f1.SerializeToString()])
    other = _frame()
    other.context.name, other.timestamp_micros = "other", 100_001
    write_records(raw / "segment-mixed.tfrecord", [_frame().SerializeToString(), other.SerializeToString()])
    out = tmp_path / "out"
    assert main(["preprocess", "waymo", str(raw), str(out), "--no-progress", "--maps", str(straight_segment.maps)]) == 1
    text = capsys.readouterr().out
    failed = {line.split(":")[0].split()[-1]: line for line in text.splitlines() if line.startswith("FAILED")}
    assert set(failed) == {"segment-cut", "segment-noflow", "segment-mixed"}
    assert "truncated record" in failed["segment-cut"] and "segment-cut.tfrecord: record" in failed["segment-cut"]
    assert "record 0 (frame 1): TOP ri_return1.range_image_flow_compressed (field 5) missing" in failed["segment-noflow"]
    assert "record 1: context.name 'other' differs" in failed["segment-mixed"]
    assert "1 written" in text and (out / f"{good.stem}.h5").is_file()
    assert sorted(p.name for p in out.glob("*.h5")) == [f"{good.stem}.h5"]
    # resume: the complete segment is skipped
    assert main(["preprocess", "waymo", str(good), str(out), "--no-progress", "--maps", str(straight_segment.maps)]) == 0
    assert "1 already complete" in capsys.readouterr().out
