"""``deltaflow preprocess av2 RAW_DIR OUT_DIR``, ``… waymo RAW_DIR OUT_DIR``, ``… kitti SEQ OUT``, ``… folder DIR OUT``
and ``… rosbag BAG OUT``."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from deltaflow.data.ground import GROUND_METHODS

CHECKS_HELP = """\
checks (every error is one line naming the file, the frame and the field; a log that fails leaves no
output file):
  sweeps must have strictly increasing times, no two closer than half the log's nominal period (the
  median interval); a step over 1.5 x the nominal period is a gap (dropped sweeps): the log is split
  into segments there and no pair, flow label, ego motion or history window crosses a gap (the last
  sweep before a gap gets no label, like the last sweep of a log). Points with coordinates beyond
  5 km, or all zero, are an error.
  poses are checked against the scans on up to 3 consecutive pairs spread over the log: the median
  distance of each (non-ground, 2-50 m) point to its nearest neighbour in the next scan, moved by the
  poses, by no motion, and by point-to-plane ICP started from the poses. Poses fitting far worse than
  no motion (2x + 5 cm), or that ICP moves away from to a fit better by more than max(3 cm, 50 % of its
  residual), are an error naming the likely cause (inverted, camera-frame, another frame's or another
  log's poses); --trust-poses proceeds anyway."""

AV2_EPILOG = CHECKS_HELP + """
  AV2 poses: identical repeated rows of city_SE3_egovehicle.feather are merged; two different rows for
  one timestamp, a non-unit quaternion, or a sweep without a pose row are errors (a pose file that
  lacks a sweep is truncated or from another log: nothing is guessed). A sweep with NaN/Inf points
  is an error."""

FOLDER_DESCRIPTION = """\
Your own point files + poses -> one HDF5 log (points, ground mask, poses, ego motion; no flow labels).

point files (one per frame, points in that frame's sensor/ego frame, metres):
  .npy   (N, >=3) array, columns x, y, z first (any float or int type), or a structured array with
         fields x, y, z
  .bin   raw little-endian records, one float type, as --bin-layout says (default KITTI: x, y, z,
         intensity as float32 = 16 bytes per point); the file size must be a whole number of records
         and the records must look like the layout (a 5-column file is not read as 4 columns); the
         error says which layout the bytes look like instead
  .ply   ascii or binary_little/big_endian (plyfile), vertex properties x, y, z (others ignored)
  .pcd   every PCL encoding: DATA ascii, binary or binary_compressed (pypcd4), fields x, y, z (others ignored)
  Rows with NaN/Inf (no-return points) are dropped and counted; a frame with more than 90 % of them
  is an error.

frame order: numeric order of the file stems when all are integers (000000.bin, 1697000000123.pcd;
  the stem is then the frame key and its time); else, when all are one prefix + a number (scan_7,
  scan_10), the order of those numbers; else the order of the names. Two files with one number are an
  error. Numbered frames are checked for gaps (see checks).

poses (DIR/poses.txt or DIR/poses.npy, or --poses FILE), one rigid world_SE3_frame per frame: the pose
  of the frame the POINTS are in (the LiDAR's, or the vehicle's when the points are in its frame), not
  of a camera or an IMU. KITTI's poses.txt holds the left camera's poses: use `deltaflow preprocess
  kitti` for KITTI sequences (it converts them with calib.txt's Tr).
  .npy   shape (F, 4, 4), (F, 3, 4) or (F, 12), in frame order
  text   one line per frame in frame order: 12 numbers (3x4 row-major) or 16 (4x4), separated by
         spaces or commas; or the frame stem then 12 or 16 numbers (lines matched by stem; a stem
         repeated with the same pose is merged, with another pose an error). Lines starting with #
         are comments.
  none   --odometry kiss-icp estimates them from the scans (LiDAR odometry; the first scan is the world
         frame; the file's pose_source attribute says so)."""

KITTI_DESCRIPTION = """\
KITTI odometry / SemanticKITTI sequences -> one HDF5 log per sequence (points, ground, Velodyne poses, ego
motion; with SemanticKITTI labels also static ground-truth flow and the moving mask).

SEQ: one sequence folder (dataset/sequences/00) or a folder of them (dataset/sequences: each becomes
  OUT/<seq>.h5; finished files written with the same options are skipped, so a rerun resumes).
  velodyne/NNNNNN.bin  float32 x, y, z, reflectance (required)
  calib.txt            its Tr line (Velodyne -> cam0) turns KITTI's camera poses into the Velodyne's:
                       inv(Tr) . P . Tr (required with poses; a sequence without it is an error)
  poses.txt            world_SE3_cam0 per scan (SemanticKITTI), or dataset/poses/<SEQ>.txt (KITTI
                       odometry), or --poses FILE; sequences 11-21 have none: --odometry kiss-icp
  times.txt            scan times in seconds (gaps split the log; else 10 Hz from the numbers)
  labels/NNNNNN.label  optional SemanticKITTI labels: moving classes 252-259 -> moving_mask (flow not
                       valid), every other labelled point static with flow = ego-motion flow (valid),
                       unlabeled/outlier not valid; classes -> AV2 categories (cars, people, cyclists…)
frames: group key = scan number; ground by linefit (else RANSAC). `deltaflow eval` on these logs adds
  the static EPE and the moving-object IoU (LiDAR-MOS: moving vs non-moving points, a point predicted
  moving when its flow minus the ego flow is >= 0.05 m per frame = 0.5 m/s at 10 Hz).

examples:
  deltaflow preprocess kitti dataset/sequences/08 out/08.h5
  deltaflow preprocess kitti dataset/sequences out/kitti --no-progress
  deltaflow preprocess kitti dataset/sequences/11 out/ --odometry kiss-icp"""

RECORDING_POSES = """\
poses: exactly one of --poses FILE (one world_SE3_sensor per scan at its reference time, the middle
  of the scan; text of 12 or 16 numbers per line, or .npy, as `preprocess folder` reads them) or
  --odometry kiss-icp (KISS-ICP fed the per-point times, with its own deskewing).
deskew (default; --no-deskew to keep the points as measured): each point moved to the scan's
  reference time under the constant velocity of the poses; lidar_dt keeps each point's time offset.
  The summary says the largest motion within one scan that deskewing took out."""

OUSTER_DESCRIPTION = """\
An Ouster recording -> one HDF5 log, decoded by Ouster's SDK (pip install 'deltaflow[ouster]').

RECORDING: a .pcap of the sensor's UDP packets with its metadata .json (--meta; found beside the pcap
  when it is the only .json there or shares the pcap's name), or an .osf (metadata inside).
points: XYZLut without extrinsics (sensor frame), returns with range 0 dropped; each point timed by
  its column; one frame per scan, keyed by its reference time in ns (middle of its valid columns).
""" + RECORDING_POSES + """

examples:
  deltaflow preprocess ouster drive.pcap out/drive.h5 --meta drive.json --odometry kiss-icp
  deltaflow preprocess ouster drive.osf out/ --poses drive_poses.txt"""

VELODYNE_DESCRIPTION = """\
A Velodyne recording -> one HDF5 log, decoded by velodyne-decoder (pip install 'deltaflow[velodyne]').

RECORDING: a .pcap of the sensor's data packets, or a ROS 1 / ROS 2 bag of raw velodyne_msgs/VelodyneScan
  messages (no ROS install; --topic when it has several). --model names the sensor: VLP-16,
  Puck-Hi-Res, Puck-Lite, VLP-32A/B/C, HDL-32E, HDL-64E (an HDL-64E's S2/S3 and calibration are read
  from its pcap), VLS-128, Alpha-Prime; --calibration a velodyne_driver YAML instead of the bundled one.
points: sensor frame, both returns of dual-return sensors kept; each point timed by its firing; a
  scan's reference time is the middle of its points' times, on the packets' host clock.
""" + RECORDING_POSES + """

examples:
  deltaflow preprocess velodyne run.pcap out/run.h5 --model VLP-16 --odometry kiss-icp
  deltaflow preprocess velodyne run_bag/ out/ --model VLP-32C --topic /velodyne_packets --poses poses.txt"""

ROSBAG_DESCRIPTION = """\
A ROS 1 or ROS 2 bag -> one HDF5 log (rosbags: no ROS install; pip install rosbags).

scans: sensor_msgs/PointCloud2 of any field layout (x, y, z float32 or float64, other fields ignored);
  NaN/Inf rows are dropped and counted; one group per scan, keyed by its header stamp in nanoseconds.
frames: points are moved from the cloud's frame into the base frame with the /tf_static extrinsic when
  the bag has one; pose = base -> world, interpolated to each scan's stamp (linear + slerp).
poses: exactly one of --pose-topic (nav_msgs/Odometry), --tf PARENT:CHILD, --odometry kiss-icp.

examples:
  deltaflow preprocess rosbag run.bag --list-topics
  deltaflow preprocess rosbag run/ out/ --lidar-topic /ouster/points --pose-topic /odom
  deltaflow preprocess rosbag run.mcap out/run.h5 --lidar-topic /points --odometry kiss-icp"""

WAYMO_DESCRIPTION = """\
Waymo Open v1.4 scene-flow segments -> one HDF5 file per segment, without TensorFlow (docs/waymo.md).
RAW_DIR: *.tfrecord files, or a v2 Parquet root (lidar/, lidar_calibration/, lidar_pose/, vehicle_pose/,
lidar_box/ and a folder with the [LiDARFlowComponent] table, e.g. lidar_flow/).

frames: the TOP LiDAR's first return, range image -> vehicle-frame points (beam inclinations, column
  azimuths, extrinsic, per-pixel poses); group keys are timestamp_micros.
labels: Waymo's per-point velocity (world motion from t-1 to t in the vehicle axes at t, ego motion
  removed) -> our total flow t -> t+1 in metres per frame: by default each box's rigid motion t -> t+1
  fitted to frame t+1's labels, applied to frame t's points in that box; points in no box get the ego
  flow; no-label-zone points and boxes without a successor are not valid (--flow-from).
  Classes -> AV2 categories: 1 vehicle -> REGULAR_VEHICLE, 2 pedestrian -> PEDESTRIAN, 3 sign -> SIGN,
  4 cyclist -> BICYCLIST, 0/-1 -> NONE.
errors: a truncated record, a bad CRC, a missing field (e.g. no range_image_flow_compressed: not the
  scene-flow release) are one line naming the file, the record and the field.

example:
  deltaflow preprocess waymo waymo/validation out/waymo_val --workers 4"""

TRUST_POSES_HELP = ("write the log even when the poses do not fit the scans (the poses check: median nearest-point "
                    "residual of a few consecutive scan pairs with the poses vs no motion vs ICP; its figures are "
                    "printed and stored in the file's pose_check attribute)")

SELF_SUPERVISED_HELP = ("also compute the self-supervision labels (DUFOMap dynamic/static + HDBSCAN clusters) "
                        "for SeFlow/TeFlow training, as `deltaflow label` does with its default settings")

BIN_LAYOUT_HELP = (
    "layout of the records of .bin files: comma-separated column names, which must include x, y and z "
    "(other names are read and ignored; '_' marks an unused column), then optionally ':' and the float "
    "type of every column: float32 (default), float64 or float16, little-endian. Default "
    "x,y,z,intensity:float32 (KITTI); e.g. x,y,z,intensity,ring (nuScenes .pcd.bin) or x,y,z,i,t:float64"
)

FOLDER_EPILOG = CHECKS_HELP + """

examples:
  deltaflow preprocess folder scans/ out/ --poses trajectory.txt
  deltaflow preprocess folder scans/ out/scans.h5 --bin-layout x,y,z,intensity,ring
  deltaflow preprocess folder scans/ out/ --bin-layout x,y,z,i,t:float64 --frame-rate 20"""


def register(subparsers) -> None:
    p = subparsers.add_parser("preprocess", help="raw data → one HDF5 file per log")
    sub = p.add_subparsers(dest="source", metavar="SOURCE",
                           help="what the raw data is: av2, waymo, nuscenes, truckscenes, zod, kitti, folder, rosbag, ouster or velodyne")

    a = sub.add_parser("av2", help="Argoverse 2 sensor logs (a folder of log folders, e.g. .../sensor/val)",
                       description="Raw Argoverse 2 sensor logs -> one HDF5 file per log with ground, GT flow "
                                   "and labels; resumable (complete logs are skipped) and atomic.",
                       epilog=AV2_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("raw_dir", type=Path,
                   help="folder of AV2 log folders (<log_id>/sensors/lidar/…), e.g. .../sensor/val")
    a.add_argument("out_dir", type=Path, help="output folder: <log_id>.h5 per log and the index pickles")
    a.add_argument("--workers", type=int, default=1, help="processes (one log each)")
    _add_shard(a)
    a.add_argument("--eval-masks", type=Path, default=None,
                   help="official mask folder <DIR>/<log_id>/<timestamp_ns>.feather (val/test eval frames)")
    a.add_argument("--allow-missing-annotations", action="store_true",
                   help="a log without annotations.feather has no objects (else it is an error)")
    a.add_argument("--float64-labels", action="store_true",
                   help="compute labels in float64 instead of the official loader's float32 arithmetic")
    a.add_argument("--keep-empty-boxes", action="store_true",
                   help="keep boxes with num_interior_pts == 0 (2024 bucketed labels; av2 drops them)")
    a.add_argument("--himo", action="store_true", help="velocity-aware box growth for moving objects")
    a.add_argument("--frame-rate", type=float, default=10.0, help="nominal frame rate in Hz (AV2: 10)")
    a.add_argument("--compression", choices=["gzip", "lzf"], default=None,
                   help="HDF5 compression of the larger arrays (default: none, fastest to read)")
    a.add_argument("--overwrite", action="store_true", help="rewrite logs that are already complete")
    a.add_argument("--trust-poses", action="store_true", help=TRUST_POSES_HELP)
    a.add_argument("--self-supervised", action="store_true", help=SELF_SUPERVISED_HELP)
    a.add_argument("--no-progress", action="store_true", help="no progress bars")
    a.set_defaults(func=_run_av2)

    f = sub.add_parser("folder", help="a folder of per-frame point files + poses (.npy/.bin/.ply/.pcd)",
                       description=FOLDER_DESCRIPTION, epilog=FOLDER_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("dir", type=Path, help="folder of point files, one per frame (formats above)")
    f.add_argument("out", help="output .h5 file (a folder → <folder>/<DIR name>.h5); a name ending in / is a folder")
    f.add_argument("--poses", type=Path, default=None, metavar="FILE",
                   help="poses file (default DIR/poses.txt or DIR/poses.npy)")
    f.add_argument("--odometry", choices=["kiss-icp"], default=None,
                   help="no poses: estimate them from the scans with KISS-ICP LiDAR odometry (pip install "
                        "kiss-icp); the first scan's frame is the world frame, and a trajectory summary is printed")
    f.add_argument("--odometry-max-range", type=float, default=100.0, metavar="M",
                   help="KISS-ICP's maximum range in metres (default 100; its voxel size is range / 100)")
    f.add_argument("--frame-rate", type=float, default=10.0, help="frame rate in Hz (default 10)")
    f.add_argument("--ground", choices=GROUND_METHODS, default="auto",
                   help="ground points: linefit (line fits per angular segment, the reference's choice), a RANSAC "
                        "plane per frame, or none; auto (default) = linefit when installed, else ransac")
    f.add_argument("--ground-threshold", type=float, default=0.3,
                   help="metres above the ground plane still counted as ground (default 0.3)")
    f.add_argument("--bin-layout", default=None, metavar="COLUMNS[:DTYPE]", help=BIN_LAYOUT_HELP)
    f.add_argument("--bin-columns", type=int, default=None, metavar="N",
                   help="shorthand for a layout of N float32 columns, x, y, z first (--bin-columns 4 = KITTI)")
    _add_run_options(f)
    f.set_defaults(func=_run_folder)

    k = sub.add_parser("kitti", help="KITTI odometry / SemanticKITTI sequences (velodyne/, calib.txt, poses, labels/)",
                       description=KITTI_DESCRIPTION, epilog=CHECKS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    k.add_argument("seq", type=Path, help="a sequence folder (with velodyne/) or a folder of sequences")
    k.add_argument("out", help="output .h5 file (one sequence) or folder (<folder>/<seq>.h5; a name ending in / is a folder)")
    k.add_argument("--poses", type=Path, default=None, metavar="FILE",
                   help="cam0 poses file in KITTI's format (default SEQ/poses.txt or dataset/poses/SEQ.txt)")
    _add_odometry_and_ground(k, "estimate Velodyne poses from the scans with KISS-ICP instead (pip install kiss-icp)")
    k.add_argument("--no-labels", action="store_true", help="ignore labels/ (points, ground and poses only)")
    k.add_argument("--overwrite", action="store_true", help="rewrite sequences that are already complete")
    _add_run_options(k)
    k.set_defaults(func=_run_kitti)

    o = sub.add_parser("ouster", help="an Ouster recording (.pcap + metadata .json, or .osf), via ouster-sdk",
                       description=OUSTER_DESCRIPTION, epilog=CHECKS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    o.add_argument("recording", type=Path, help="the .pcap or .osf file")
    o.add_argument("out", help="output .h5 file (a folder → <folder>/<recording name>.h5); a name ending in / is a folder")
    o.add_argument("--meta", type=Path, default=None, metavar="JSON", help="the sensor metadata of a .pcap")
    o.add_argument("--sensor", type=int, default=0, help="which sensor of a multi-sensor recording (default 0)")
    _add_recording_options(o)
    o.set_defaults(func=_run_ouster)

    v = sub.add_parser("velodyne", help="a Velodyne recording (.pcap, or a bag of VelodyneScan packets), via "
                                        "velodyne-decoder",
                       description=VELODYNE_DESCRIPTION, epilog=CHECKS_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("recording", type=Path, help="the .pcap file, or the ROS 1 .bag / ROS 2 bag folder")
    v.add_argument("out", help="output .h5 file (a folder → <folder>/<recording name>.h5); a name ending in / is a folder")
    v.add_argument("--model", default=None, help="the sensor: VLP-16, VLP-32C, HDL-32E, HDL-64E, VLS-128, …")
    v.add_argument("--topic", default=None, help="the velodyne_msgs/VelodyneScan topic of a bag (when it has several)")
    v.add_argument("--calibration", type=Path, default=None, metavar="YAML",
                   help="velodyne_driver calibration file (default: the model's bundled calibration)")
    _add_recording_options(v)
    v.set_defaults(func=_run_velodyne)

    b = sub.add_parser("rosbag", help="a ROS 1 or ROS 2 bag (sensor_msgs/PointCloud2 scans), read without ROS",
                       description=ROSBAG_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("bag", type=Path, help="ROS 1 .bag file, or ROS 2 bag folder (sqlite3 or mcap)")
    b.add_argument("out", nargs="?", help="output .h5 file (a folder → <folder>/<bag name>.h5; a name ending in / is a folder)")
    b.add_argument("--list-topics", action="store_true", help="print the bag's topics, types and counts, and exit")
    b.add_argument("--lidar-topic", default=None, help="the sensor_msgs/PointCloud2 topic of the scans")
    b.add_argument("--pose-topic", default=None, help="poses from this nav_msgs/Odometry topic (pose of child_frame_id)")
    b.add_argument("--tf", default=None, metavar="PARENT:CHILD", help="poses from this /tf edge, e.g. world:base_link")
    _add_odometry_and_ground(b, "poses from KISS-ICP LiDAR odometry over the scans (pip install kiss-icp)")
    _add_run_options(b)
    b.set_defaults(func=_run_rosbag)

    w = sub.add_parser("waymo", help="Waymo Open v1.4 scene-flow TFRecords (a folder of segment-*.tfrecord)",
                       description=WAYMO_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    w.add_argument("raw_dir", type=Path, help="folder of Waymo segment .tfrecord files (or one file), or a v2 root")
    w.add_argument("out_dir", type=Path, help="output folder: <segment>.h5 per segment and the index pickles")
    w.add_argument("--workers", type=int, default=1, help="processes (one segment each)")
    w.add_argument("--maps", type=Path, default=None, metavar="DIR",
                   help="ZeroFlow-layout ground rasters DIR/<segment>/ground_height.npy + se2.json "
                        "(default RAW_DIR/maps when present)")
    w.add_argument("--ground", choices=("auto", "map", "linefit", "ransac", "none"), default="auto",
                   help="auto (default): the map raster where the segment has one, else linefit")
    w.add_argument("--ground-threshold", type=float, default=0.4, help="metres (default 0.4, the reference's)")
    w.add_argument("--flow-from", choices=("next_frame", "velocity", "reference"), default="next_frame",
                   help="next_frame (default): each box's motion t -> t+1 fitted to frame t+1's labels (exact for "
                        "rigid boxes); velocity: frame t's own labels extrapolated (constant velocity); reference: "
                        "the reference's ego flow + velocity / 10")
    w.add_argument("--compression", choices=["gzip", "lzf"], default=None, help="HDF5 compression (default none)")
    w.add_argument("--overwrite", action="store_true", help="rewrite segments that are already complete")
    w.add_argument("--trust-poses", action="store_true", help=TRUST_POSES_HELP)
    _add_shard(w)
    w.add_argument("--no-progress", action="store_true", help="no progress bars")
    w.set_defaults(func=_run_waymo)

    from deltaflow.cli.preprocess_nuscenes import register_nuscenes

    register_nuscenes(sub)

    from deltaflow.cli.preprocess_truckscenes import register_truckscenes

    register_truckscenes(sub)

    from deltaflow.cli.preprocess_zod import register_zod

    register_zod(sub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _run_av2(args: argparse.Namespace) -> int:
    from deltaflow.data.av2.flow import GTOptions
    from deltaflow.data.av2.preprocess import preprocess_av2
    from deltaflow.data.ingest.driver import parse_shard

    options = GTOptions(
        arithmetic="float64" if args.float64_labels else "official",
        drop_empty_boxes=not args.keep_empty_boxes,
        allow_missing_annotations=args.allow_missing_annotations,
        himo=args.himo,
    )
    summary = preprocess_av2(
        args.raw_dir, args.out_dir, workers=args.workers, shard=parse_shard(args.shard), options=options,
        eval_masks_dir=args.eval_masks, frame_rate_hz=args.frame_rate, overwrite=args.overwrite,
        progress=not args.no_progress, compression=args.compression, trust_poses=args.trust_poses,
    )
    print(summary)
    if summary.ok and args.self_supervised:
        return _self_supervise(args.out_dir, args)
    return 0 if summary.ok else 1


def _run_waymo(args: argparse.Namespace) -> int:
    from deltaflow.data.ingest.driver import parse_shard
    from deltaflow.data.waymo.convert import WaymoOptions
    from deltaflow.data.waymo.preprocess import preprocess_waymo

    options = WaymoOptions(ground=args.ground, ground_threshold_m=args.ground_threshold,
                           flow_from=args.flow_from)
    summary = preprocess_waymo(args.raw_dir, args.out_dir, workers=args.workers, options=options,
                               maps_dir=args.maps, overwrite=args.overwrite, progress=not args.no_progress,
                               compression=args.compression, trust_poses=args.trust_poses,
                               shard=parse_shard(args.shard))
    print(summary)
    if summary.ground:
        print(f"ground: {summary.ground}")
    return 0 if summary.ok else 1


def _run_folder(args: argparse.Namespace) -> int:
    from deltaflow.data.folder import DEFAULT_BIN_LAYOUT, preprocess_folder

    if args.bin_layout is not None and args.bin_columns is not None:
        raise ValueError("give --bin-layout or --bin-columns, not both")
    layout = args.bin_layout if args.bin_layout is not None else args.bin_columns
    out = single_log_out(args.out, args.dir.resolve().name)
    if not in_shard(args):
        return 0
    s = preprocess_folder(args.dir, out, args.poses, args.frame_rate, args.ground, args.ground_threshold,
                          DEFAULT_BIN_LAYOUT if layout is None else layout, progress=not args.no_progress,
                          odometry=args.odometry, odometry_max_range_m=args.odometry_max_range,
                          trust_poses=args.trust_poses)
    _print_log_summary(s, "frames", s["frames"])
    return _self_supervise(out, args) if args.self_supervised else 0


def single_log_out(out: str, name: str) -> Path:
    """The .h5 path of a one-log reader's OUT: an existing folder, or a name ending in a slash (a folder
    to create), gets ``<name>.h5`` inside; a name with a suffix is the file itself; anything else (no
    suffix, no such folder) is an error: it would be an HDF5 file without one."""
    path = Path(out)
    if path.is_dir() or out.endswith(("/", os.sep)):
        return path / f"{name}.h5"
    if not path.suffix:
        raise ValueError(f"{out}: no such folder, and no file suffix: give {out}.h5 for the file or {out}/ for "
                         f"a folder to create")
    return path


SHARD_HELP = ("i/n: process log k of the sorted log list when k mod n = i (cluster array jobs, e.g. SLURM's "
              "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT); default 0/1, every log")


def _add_shard(p) -> None:
    p.add_argument("--shard", default="0/1", metavar="I/N", help=SHARD_HELP)


def in_shard(args) -> bool:
    """A one-log input is log 0 of its list: shard 0 of n writes it, the others say so and write nothing."""
    from deltaflow.data.ingest.driver import parse_shard

    i, n = parse_shard(args.shard)
    if i != 0:
        print(f"shard {i}/{n}: nothing to do (one log, which is shard 0/{n}'s)")
    return i == 0


def _add_odometry_and_ground(p, odometry_help: str) -> None:
    p.add_argument("--odometry", choices=["kiss-icp"], default=None, help=odometry_help)
    p.add_argument("--odometry-max-range", type=float, default=100.0, metavar="M",
                   help="KISS-ICP's maximum range in metres (default 100)")
    p.add_argument("--ground", choices=GROUND_METHODS, default="auto",
                   help="ground points: linefit, a RANSAC plane per scan, or none; auto (default) = linefit when "
                        "installed, else ransac")
    p.add_argument("--ground-threshold", type=float, default=0.3,
                   help="metres above the ground plane still counted as ground (default 0.3)")


def _add_run_options(p) -> None:
    p.add_argument("--trust-poses", action="store_true", help=TRUST_POSES_HELP)
    _add_shard(p)
    p.add_argument("--self-supervised", action="store_true", help=SELF_SUPERVISED_HELP)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_recording_options(p) -> None:
    p.add_argument("--poses", type=Path, default=None, metavar="FILE", help="one pose per scan (see above)")
    _add_odometry_and_ground(p, "poses from KISS-ICP over the scans, deskewed with the point times (pip install "
                                "kiss-icp)")
    p.add_argument("--no-deskew", action="store_true", help="keep the points as measured (no motion compensation)")
    _add_run_options(p)


def _recording_out(args) -> Path:
    return single_log_out(args.out, args.recording.resolve().stem)


def _finish_recording(s: dict, out: Path, args) -> int:
    skew = (f", deskewed (at most {s['max_skew_m']:.3f} m of motion within a scan)" if s["deskew"]
            else ", not deskewed")
    print(f"poses: {s['pose_source']}{skew}; {s['frames_per_s']:.1f} scans/s")
    _print_log_summary(s, "frames", s["scans"])
    return _self_supervise(out, args) if args.self_supervised else 0


def _run_ouster(args: argparse.Namespace) -> int:
    from deltaflow.data.ouster import preprocess_ouster

    out = _recording_out(args)
    if not in_shard(args):
        return 0
    s = preprocess_ouster(args.recording, out, args.meta, args.poses, args.odometry, args.odometry_max_range,
                          deskew=not args.no_deskew, ground=args.ground, ground_threshold_m=args.ground_threshold,
                          sensor=args.sensor, trust_poses=args.trust_poses, progress=not args.no_progress)
    return _finish_recording(s, out, args)


def _run_velodyne(args: argparse.Namespace) -> int:
    from deltaflow.data.velodyne import preprocess_velodyne

    out = _recording_out(args)
    if not in_shard(args):
        return 0
    s = preprocess_velodyne(args.recording, out, args.model, args.topic, args.calibration, args.poses, args.odometry,
                            args.odometry_max_range, deskew=not args.no_deskew, ground=args.ground,
                            ground_threshold_m=args.ground_threshold, trust_poses=args.trust_poses,
                            progress=not args.no_progress)
    return _finish_recording(s, out, args)


def _run_kitti(args: argparse.Namespace) -> int:
    from deltaflow.data.ingest.driver import parse_shard
    from deltaflow.data.kitti import describe, preprocess_kitti

    results = preprocess_kitti(args.seq, args.out, args.poses, args.ground, args.ground_threshold, args.odometry,
                               args.odometry_max_range, labels=not args.no_labels, trust_poses=args.trust_poses,
                               overwrite=args.overwrite, progress=not args.no_progress, shard=parse_shard(args.shard))
    if not results:
        i, n = parse_shard(args.shard)
        print(f"shard {i}/{n}: nothing to do (no sequence of {args.seq} falls in it)")
    for r in results:
        if r.get("odometry"):
            from deltaflow.data.odometry import describe_summary

            print(describe_summary(r["odometry"]))
        print(describe(r))
    failed = [r for r in results if "error" in r]
    if failed:
        print(f"{len(failed)} of {len(results)} sequence(s) failed")
        return 1
    if args.self_supervised:
        return _self_supervise([Path(r["out"]) for r in results], args)
    return 0


def _run_rosbag(args: argparse.Namespace) -> int:
    from deltaflow.data.rosbag import list_topics, preprocess_rosbag

    if args.list_topics:
        rows = list_topics(args.bag)
        width = max((len(t) for t, _, _ in rows), default=5)
        for topic, msgtype, count in rows:
            print(f"{topic:<{width}}  {msgtype:<32} {count:>8}")
        return 0
    if args.out is None:
        raise ValueError("give the output .h5 (or --list-topics to see what the bag holds)")
    if args.lidar_topic is None:
        raise ValueError(f"{args.bag}: give --lidar-topic (--list-topics shows the PointCloud2 topics)")
    out = single_log_out(args.out, args.bag.resolve().stem)
    if not in_shard(args):
        return 0
    s = preprocess_rosbag(args.bag, out, args.lidar_topic, args.pose_topic, args.tf, args.odometry,
                          args.odometry_max_range, args.ground, args.ground_threshold, progress=not args.no_progress,
                          trust_poses=args.trust_poses)
    for note in s["notes"]:
        print(f"note: {note}")
    _print_log_summary(s, "scans", s["scans"])
    return _self_supervise(out, args) if args.self_supervised else 0


def _self_supervise(logs, args: argparse.Namespace) -> int:
    """``--self-supervised``: `deltaflow label` with its default settings over the written logs."""
    from deltaflow.cli.label import print_summaries
    from deltaflow.data.selfsupervised import label_logs

    return print_summaries(label_logs(logs, progress=not args.no_progress))


def _print_log_summary(s: dict, unit: str, count: int) -> None:
    """The summary of one written log (folder or bag): odometry, segments, dropped points, ground."""
    if s.get("odometry"):
        from deltaflow.data.odometry import describe_summary

        print(describe_summary(s["odometry"]))
    gaps = f", {s['segments']} segments (split at gaps)" if s["segments"] > 1 else ""
    nan = f", {s['nan_points_dropped']:,} NaN/Inf points dropped" if s["nan_points_dropped"] else ""
    print(f"{unit}: {count}, points: {s['points']:,}{gaps}{nan}, ground: {s['ground']}, "
          f"time: {s['seconds']:.1f} s → {s['out']}")
    if "pose_check" in s and unit != "scans":   # a bag's check is among its notes
        print(s["pose_check"])
