"""Ouster recordings → one HDF5 log (``deltaflow preprocess ouster``), decoded by Ouster's own SDK
(``pip install 'deltaflow[ouster]'``: ``ouster-sdk``).

* Input: a ``.pcap`` of the sensor's UDP packets with its metadata ``.json`` (``--meta``; found beside
  the pcap when it has the same stem), or an ``.osf`` (metadata inside). The first sensor of a
  multi-sensor recording unless ``sensor`` says otherwise.
* Points: ``XYZLut(use_extrinsics=False)``: the sensor frame in metres; returns with range 0 (no echo)
  are dropped. Each point's time is its column's timestamp.
* Frames: one per complete scan; group key = the scan's reference time in ns, the middle of its first
  and last valid column (scans with no valid column are skipped and counted).
* Poses, deskewing, the poses check and the file: :mod:`deltaflow.data.recording` (``--poses FILE`` or
  ``--odometry kiss-icp``; deskewed by default, the column times are there; ``lidar_dt`` holds each
  point's time offset).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.data.recording import TimedScan, write_recording


class OusterDataError(ValueError):
    pass


def _sdk():
    try:
        from ouster.sdk import core, open_source
    except ImportError:
        raise OusterDataError("reading Ouster recordings needs Ouster's SDK: pip install 'deltaflow[ouster]' "
                              "(or pip install ouster-sdk)") from None
    return core, open_source


def find_meta(recording: Path, meta: str | Path | None) -> Path | None:
    if meta is not None:
        if not Path(meta).is_file():
            raise FileNotFoundError(f"{meta}: metadata file not found")
        return Path(meta)
    if recording.suffix.lower() == ".osf":
        return None
    candidates = sorted(recording.parent.glob("*.json"))
    same = [c for c in candidates if recording.stem.startswith(c.stem)]
    if len(same) == 1 or len(candidates) == 1:
        return (same or candidates)[0]
    raise OusterDataError(f"{recording}: a pcap needs the sensor's metadata .json: pass --meta FILE"
                          + (f" (several here: {', '.join(c.name for c in candidates[:4])})" if candidates else ""))


def read_scans(recording: str | Path, meta: str | Path | None = None, sensor: int = 0):
    """Yield a :class:`TimedScan` for every scan with a valid column, in order; its reference time is the
    middle of its first and last valid column."""
    core, open_source = _sdk()
    recording = Path(recording)
    if not recording.is_file():
        raise FileNotFoundError(f"{recording}: no such recording (a .pcap with its metadata .json, or an .osf)")
    meta_path = find_meta(recording, meta)
    try:
        src = open_source(str(recording), **({"meta": [str(meta_path)]} if meta_path else {}))
    except Exception as err:  # noqa: BLE001 - the SDK raises RuntimeError/ValueError of its own wording
        raise OusterDataError(f"{recording}: the Ouster SDK cannot open it"
                              + (f" with {meta_path}" if meta_path else "") + f": {' '.join(str(err).split())}") from None
    infos = src.sensor_info
    if not 0 <= sensor < len(infos):
        raise OusterDataError(f"{recording}: no sensor {sensor} (it holds {len(infos)})")
    lut = core.XYZLut(infos[sensor], use_extrinsics=False)
    try:
        for k, frames in enumerate(src):
            scan = frames[sensor]
            if scan is None:
                continue
            rng = scan.field(core.ChanField.RANGE)
            valid = rng > 0
            ts = np.asarray(scan.timestamp, dtype=np.int64)
            cols = np.flatnonzero(valid.any(axis=0) & (ts > 0))
            if not len(cols):
                continue
            stamp = int((int(ts[cols[0]]) + int(ts[cols[-1]])) // 2)
            xyz = lut(scan)
            col = np.broadcast_to(np.arange(valid.shape[1]), valid.shape)[valid]
            yield TimedScan(f"frame {int(scan.frame_id)}", stamp, np.asarray(xyz[valid], dtype=np.float64),
                            (ts[col] - stamp).astype(np.float64) / 1e9)
    except OusterDataError:
        raise
    except Exception as err:  # noqa: BLE001
        raise OusterDataError(f"{recording}: scan {k}: the Ouster SDK failed to decode it: "
                              f"{' '.join(str(err).split())}") from None
    finally:
        close = getattr(src, "close", None)
        if close is not None:
            close()


def preprocess_ouster(recording: str | Path, out_path: str | Path, meta: str | Path | None = None,
                      poses_path: str | Path | None = None, odometry: str | None = None,
                      odometry_max_range_m: float = 100.0, deskew: bool = True, ground: str = "auto",
                      ground_threshold_m: float = 0.3, sensor: int = 0, trust_poses: bool = False,
                      progress: bool = True, seed: int = 0) -> dict:
    """Write one HDF5 log of the recording's scans (:func:`deltaflow.data.recording.write_recording`);
    returns its summary. Exactly one of ``poses_path`` and ``odometry="kiss-icp"``."""
    recording = Path(recording)
    _sdk()   # a missing SDK is said before anything else
    return write_recording(lambda: read_scans(recording, meta, sensor), out_path, source=f"ouster:{recording.name}",
                           where=str(recording), error=OusterDataError, poses_path=poses_path, odometry=odometry,
                           odometry_max_range_m=odometry_max_range_m, deskew=deskew, ground=ground,
                           ground_threshold_m=ground_threshold_m, trust_poses=trust_poses, progress=progress,
                           seed=seed)
