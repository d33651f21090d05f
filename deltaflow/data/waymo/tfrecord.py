"""TFRecord files without TensorFlow: each record is

    uint64 length (little-endian) | uint32 masked CRC32C of those 8 bytes | data | uint32 masked CRC32C of data

(masked = rotate right by 15 bits, plus 0xa282ead8, mod 2³²). Reading checks both CRCs and reports a
truncated or corrupted record in one line naming the file, the record index and the byte offset.
"""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Iterable, Iterator

import google_crc32c

from deltaflow.atomic_write import atomic_path

_MASK_DELTA = 0xA282EAD8


class WaymoDataError(ValueError):
    """Unreadable or inconsistent Waymo data; the message names the file, the frame and the field."""


def masked_crc32c(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


def write_records(path: str | Path, records: Iterable[bytes]) -> Path:
    """Write a TFRecord file atomically (a temp file renamed into place once complete)."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        for data in records:
            fh.write(encode_record(data))
    return path


def read_records(path: str | Path, verify: bool = True) -> Iterator[bytes]:
    """Yield the records of ``path`` in order; a bad length or data CRC or a cut record is an error."""
    path = Path(path)
    with open(path, "rb") as fh:
        index = 0
        while True:
            offset = fh.tell()
            header = fh.read(12)
            if not header:
                return
            where = f"{path}: record {index} (byte {offset})"
            if len(header) < 12:
                raise WaymoDataError(f"{where}: truncated record header ({len(header)} of 12 bytes); "
                                     f"the file is cut short (an interrupted download or copy?)")
            length, length_crc = struct.unpack("<QI", header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise WaymoDataError(f"{where}: length CRC mismatch: not a TFRecord file, or corrupted")
            data = fh.read(length)
            footer = fh.read(4)
            if len(data) < length or len(footer) < 4:
                raise WaymoDataError(f"{where}: truncated record ({len(data) + len(footer)} of {length + 4} bytes "
                                     f"after the header); the file is cut short (an interrupted download or copy?)")
            if verify and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                raise WaymoDataError(f"{where}: data CRC mismatch: the record is corrupted")
            yield data
            index += 1


def count_records(path: str | Path) -> int:
    """Number of records, from the length headers alone (no CRC check; for progress bars)."""
    n = 0
    with open(path, "rb") as fh:
        while len(header := fh.read(12)) == 12:
            fh.seek(struct.unpack("<Q", header[:8])[0] + 4, 1)
            n += 1
    return n
