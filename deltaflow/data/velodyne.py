"""Velodyne recordings → one HDF5 log (``deltaflow preprocess velodyne``), decoded by ``velodyne-decoder``
(``pip install 'deltaflow[velodyne]'``).

* Input: a ``.pcap`` of the sensor's UDP data packets, or a ROS 1 / ROS 2 bag of raw
  ``velodyne_msgs/VelodyneScan`` messages (read with rosbags; the message definitions are registered
  here, no ROS install needed). ``model`` names the sensor (VLP-16, VLP-32C, HDL-32E, HDL-64E, VLS-128,
  …; an HDL-64E's exact model and calibration are read from its pcap); ``calibration`` a
  velodyne_driver calibration YAML instead of the model's bundled one.
* Points: the decoder's x, y, z in the sensor frame (returns within its 0.1–200 m range window; both
  returns of a dual-return sensor are kept). Each point's time is its firing time; a scan's reference
  time is the middle of its points' times, on the packets' host clock (the pcap's or the bag's stamps,
  not the sensor's own, which is often not synchronised).
* Poses, deskewing, the poses check and the file: :mod:`deltaflow.data.recording`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.data.recording import TimedScan, mid_scan, write_recording

# velodyne_msgs, as velodyne_driver defines them
VELODYNE_MSGS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
}
SCAN_TYPES = ("velodyne_msgs/msg/VelodyneScan", "velodyne_msgs/VelodyneScan")


class VelodyneDataError(ValueError):
    pass


def _decoder():
    try:
        import velodyne_decoder as vd
    except ImportError:
        raise VelodyneDataError("reading Velodyne recordings needs velodyne-decoder: pip install "
                                "'deltaflow[velodyne]' (or pip install velodyne-decoder)") from None
    return vd


def _key(name: str) -> str:
    return "".join(c for c in name.upper() if c.isalnum())


def model_names() -> list[str]:
    """The decoder's sensor models, as it spells them (VLP16, VLP32C, HDL64E_S3, …)."""
    return list(_decoder().Model.__members__)


def resolve_model(name: str | None):
    """A ``velodyne_decoder.Model`` from a vendor spelling: "VLP-16", "vlp16", "HDL-64E S3", "VLS-128"…
    ``None`` or "HDL-64E" (no S2/S3): left to the decoder to read from the pcap."""
    vd = _decoder()
    if name is None or _key(name) == "HDL64E":
        return None
    by_key = {_key(k): m for k, m in vd.Model.__members__.items()}
    aliases = {"VLP16HIRES": "PUCKHIRES", "VLP16LITE": "PUCKLITE", "VLP32": "VLP32C", "HDL32": "HDL32E"}
    key = aliases.get(_key(name), _key(name))
    if key not in by_key:
        raise VelodyneDataError(f"unknown Velodyne model {name!r}; one of: VLP-16, Puck-Hi-Res, Puck-Lite, VLP-32A, "
                                f"VLP-32B, VLP-32C, HDL-32E, HDL-64E (S1, S2, S3), VLS-128, Alpha-Prime")
    return by_key[key]


def _config(model, calibration: str | Path | None):
    vd = _decoder()
    config = vd.Config(model=model)
    if calibration is not None:
        if not Path(calibration).is_file():
            raise FileNotFoundError(f"{calibration}: calibration file not found")
        try:
            config.calibration = vd.Calibration.read(str(calibration))
        except Exception as err:  # noqa: BLE001 - the decoder's own error types
            raise VelodyneDataError(f"{calibration}: not a velodyne calibration YAML: {' '.join(str(err).split())}") from None
    return config


def _timed(k: int, host_stamp_s: float, pts: np.ndarray) -> TimedScan:
    """Decoder rows (x, y, z, intensity, time, column, ring, return type; time in s from the stamp)."""
    t = pts[:, 4].astype(np.float64)
    mid = mid_scan(t)
    return TimedScan(f"scan {k}", int(round((host_stamp_s + mid) * 1e9)), pts[:, :3].astype(np.float64), t - mid)


def read_scans(recording: str | Path, model: str | None, topic: str | None = None,
               calibration: str | Path | None = None):
    """Yield a :class:`TimedScan` per decoded scan of a pcap or a bag of VelodyneScan messages."""
    vd = _decoder()
    recording = Path(recording)
    if not recording.exists():
        raise FileNotFoundError(f"{recording}: no such recording (a .pcap, or a ROS bag of velodyne_msgs/VelodyneScan)")
    config = _config(resolve_model(model), calibration)
    if recording.is_file() and recording.suffix.lower() in (".pcap", ".pcapng"):
        if config.model is None and model is None:
            raise VelodyneDataError(f"{recording}: give the sensor model (--model VLP-16, VLP-32C, HDL-64E, …)")
        try:
            for k, (stamp, pts) in enumerate(vd.read_pcap(str(recording), config)):
                if len(pts):
                    yield _timed(k, float(stamp.host), pts)
        except (ValueError, RuntimeError) as err:
            raise VelodyneDataError(f"{recording}: {' '.join(str(err).split())}") from None
        return
    if config.model is None:
        raise VelodyneDataError(f"{recording}: give the sensor model (--model …; an HDL-64E's S2/S3 and calibration "
                                f"are only read from a pcap: pass --model HDL-64E-S3 and --calibration for a bag)")
    yield from _bag_scans(recording, config, topic)


def _bag_scans(bag: Path, config, topic: str | None):
    vd = _decoder()
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise VelodyneDataError(f"{bag}: reading bags needs rosbags: pip install 'deltaflow[rosbag]'") from None
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in VELODYNE_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags' reader errors
        raise VelodyneDataError(f"{bag}: not a readable ROS bag ({type(err).__name__}: {' '.join(str(err).split())})") from None
    try:
        scans = [c for c in reader.connections if c.msgtype in SCAN_TYPES]
        topics = sorted({c.topic for c in scans})
        if topic is not None:
            scans = [c for c in scans if c.topic == topic]
        if not scans or (topic is None and len(topics) > 1):
            raise VelodyneDataError(
                f"{bag}: " + (f"no velodyne_msgs/VelodyneScan topic {topic!r}" if topic else
                              "no velodyne_msgs/VelodyneScan topic" if not topics else
                              f"several VelodyneScan topics ({', '.join(topics)}): pass --topic")
                + (f" (has {', '.join(topics)})" if topics and topic else ""))
        decoder = vd.ScanDecoder(config)
        for k, (conn, _, raw) in enumerate(reader.messages(connections=scans)):
            msg = reader.deserialize(raw, conn.msgtype)
            packets = vd.PacketVector([vd.VelodynePacket(p.stamp.sec + p.stamp.nanosec * 1e-9, bytes(p.data))
                                       for p in msg.packets])
            try:
                stamp, pts = decoder.decode(packets)
            except (ValueError, RuntimeError) as err:
                raise VelodyneDataError(f"{bag} {conn.topic} scan {k}: {' '.join(str(err).split())}") from None
            if len(pts):
                yield _timed(k, float(stamp.host), pts)
    finally:
        reader.close()


def preprocess_velodyne(recording: str | Path, out_path: str | Path, model: str | None = None,
                        topic: str | None = None, calibration: str | Path | None = None,
                        poses_path: str | Path | None = None, odometry: str | None = None,
                        odometry_max_range_m: float = 100.0, deskew: bool = True, ground: str = "auto",
                        ground_threshold_m: float = 0.3, trust_poses: bool = False, progress: bool = True,
                        seed: int = 0) -> dict:
    """Write one HDF5 log of the recording's scans (:func:`deltaflow.data.recording.write_recording`);
    returns its summary. Exactly one of ``poses_path`` and ``odometry="kiss-icp"``."""
    recording = Path(recording)
    resolve_model(model)   # an unknown model or a missing decoder is said before anything else
    return write_recording(lambda: read_scans(recording, model, topic, calibration), out_path,
                           source=f"velodyne:{recording.name}", where=str(recording), error=VelodyneDataError,
                           poses_path=poses_path, odometry=odometry, odometry_max_range_m=odometry_max_range_m,
                           deskew=deskew, ground=ground, ground_threshold_m=ground_threshold_m,
                           trust_poses=trust_poses, progress=progress, seed=seed)
