"""KITTI odometry / SemanticKITTI sequences → one HDF5 log per sequence (``deltaflow preprocess kitti``).

Sequence layout (KITTI odometry, SemanticKITTI)::

    SEQ/velodyne/000000.bin …   HDL-64E scans, float32 x, y, z, reflectance, Velodyne frame
    SEQ/calib.txt               lines "P0: …" … "Tr: 12 numbers" (Velodyne → left camera cam0)
    SEQ/times.txt               one time in seconds per scan
    SEQ/poses.txt               cam0 poses (SemanticKITTI puts them here; KITTI odometry has
                                dataset/poses/SEQ.txt beside dataset/sequences/, found as well)
    SEQ/labels/000000.label …   optional SemanticKITTI labels: uint32 per point, semantic id in the
                                low 16 bits, instance id in the high 16 bits

* Poses: KITTI's are those of the left camera, ``world_SE3_cam0``. The Velodyne's are
  ``inv(Tr) · P · Tr`` with ``Tr`` (velo → cam0) from calib.txt, so calib.txt is required whenever
  poses are read (``--odometry kiss-icp`` estimates Velodyne poses from the scans instead). The world
  frame is then the Velodyne frame of the first scan. Every reader's poses check then runs on the
  result (:mod:`deltaflow.data.pose_check`).
* Frames: group key = the scan's number (``000123.bin`` → 123); times from times.txt split the log
  at gaps (:mod:`deltaflow.data.checks`) and give its measured frame rate.
* Ground: linefit when installed (the reference's choice for data without a map), else RANSAC.
* Labels (``labels/`` present): the moving classes 252–259 are the frame's ``moving_mask``; every
  other labelled point is static, with ground-truth flow = its ego-motion flow and valid; unlabelled
  (0) and outlier (1) points are not valid. Moving points are not valid either (their flow is not
  known), so `deltaflow eval` scores the static EPE and the moving-object IoU (LiDAR-MOS convention:
  moving vs non-moving) on these logs. Classes map to AV2 categories (:data:`SEMANTIC_KITTI_TO_AV2`).
  A label id outside SemanticKITTI's, or a label file of another length than its scan, is an error.
* Many sequences: ``SEQ`` may be a folder of sequences (``dataset/sequences``); each becomes
  ``OUT/<seq>.h5``, and a finished file written with the same options is skipped (resume).
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict
from tqdm import tqdm

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data import schema
from deltaflow.data.checks import sweep_timing
from deltaflow.data.folder import DEFAULT_BIN_LAYOUT, FolderDataError, list_frames, load_points_and_rows, read_poses
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.h5io import is_current_output
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.ingest.driver import LogJob, run_logs, take_shard
from deltaflow.data.ingest.writer import LogResult, replacing, write_log
from deltaflow.data.odometry import odometry_poses, trajectory_summary
from deltaflow.geometry import check_rigid, ego_flow, inverse_se3

logger = logging.getLogger(__name__)

MOVING_CLASSES = range(252, 260)   # SemanticKITTI moving-car … moving-other-vehicle
UNLABELLED_CLASSES = (0, 1)        # unlabeled, outlier

# SemanticKITTI semantic id → AV2 category (deltaflow.categories); the rest of its ids are background.
SEMANTIC_KITTI_TO_AV2: dict[int, str] = {
    10: "REGULAR_VEHICLE", 11: "BICYCLE", 13: "BUS", 15: "MOTORCYCLE", 16: "RAILED_VEHICLE", 18: "TRUCK",
    20: "LARGE_VEHICLE", 30: "PEDESTRIAN", 31: "BICYCLIST", 32: "MOTORCYCLIST", 81: "SIGN",
    252: "REGULAR_VEHICLE", 253: "BICYCLIST", 254: "PEDESTRIAN", 255: "MOTORCYCLIST", 256: "RAILED_VEHICLE",
    257: "BUS", 258: "TRUCK", 259: "LARGE_VEHICLE",
}
SEMANTIC_KITTI_IDS = frozenset({0, 1, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 60, 70,
                                71, 72, 80, 81, 99, *MOVING_CLASSES})


class KittiDataError(FolderDataError):
    pass


class KittiOptions(BaseModel):
    """What a KITTI log was made with (stored in the file; a rerun with other options rewrites it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ground: str = "auto"
    ground_threshold_m: float = 0.3
    odometry: str | None = None
    odometry_max_range_m: float = 100.0
    labels: bool = True            # read labels/ when present
    poses: str | None = None       # a poses file given by hand (its path)


# --- sequence files -------------------------------------------------------------------------------

def is_sequence(path: Path) -> bool:
    return (path / "velodyne").is_dir()


def list_sequences(root: Path) -> list[Path]:
    """``root`` itself when it is a sequence, else its sequence subfolders (sorted)."""
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder")
    if is_sequence(root):
        return [root]
    seqs = sorted(p for p in root.iterdir() if p.is_dir() and is_sequence(p))
    if not seqs:
        raise KittiDataError(f"{root}: no velodyne/ folder, and no sequence folders (<seq>/velodyne/) inside: "
                             f"give a KITTI sequence (dataset/sequences/00) or the folder of sequences")
    return seqs


def read_calib_tr(path: Path) -> np.ndarray:
    """(4, 4) ``Tr`` (Velodyne → cam0) of a KITTI calib.txt ("Tr:" or "Tr_velo_to_cam:" line)."""
    if not path.is_file():
        raise KittiDataError(f"{path}: missing: KITTI poses are the left camera's (cam0), and the extrinsic Tr "
                             f"in calib.txt is needed to turn them into the Velodyne's (or pass --odometry "
                             f"kiss-icp to estimate Velodyne poses from the scans)")
    for no, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            try:
                values = [float(v) for v in rest.split()]
            except ValueError:
                raise KittiDataError(f"{path}: line {no}: Tr must be 12 numbers, got {rest.strip()[:60]!r}") from None
            if len(values) != 12:
                raise KittiDataError(f"{path}: line {no}: Tr must be 12 numbers (3x4 row-major), got {len(values)}")
            T = np.eye(4)
            T[:3] = np.reshape(values, (3, 4))
            check_rigid(T, f"{path}: Tr")
            # Published to ~7 digits, Tr's rotation is orthonormal only to ~1e-7: use the nearest rotation,
            # so that the converted poses are rigid to float64 precision.
            u, _, vt = np.linalg.svd(T[:3, :3])
            T[:3, :3] = u @ vt
            return T
    raise KittiDataError(f"{path}: no 'Tr:' line (the Velodyne → cam0 extrinsic of KITTI odometry calib files)")


def read_times(path: Path, n: int) -> list[int] | None:
    """Scan times in integer nanoseconds from times.txt (None when the file is absent)."""
    if not path.is_file():
        return None
    rows = [(no, line.strip()) for no, line in enumerate(path.read_text().splitlines(), start=1) if line.strip()]
    try:
        seconds = [float(v) for _, v in rows]
    except ValueError:
        bad = next((no, v) for no, v in rows if not _is_float(v))
        raise KittiDataError(f"{path}: line {bad[0]}: not a time in seconds: {bad[1][:40]!r}") from None
    if len(seconds) != n:
        raise KittiDataError(f"{path}: {len(seconds)} times for {n} scans in velodyne/")
    return [int(round(s * 1e9)) for s in seconds]


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def find_kitti_poses(seq: Path, poses_path: str | Path | None) -> Path:
    """--poses, SEQ/poses.txt (SemanticKITTI), or dataset/poses/<SEQ>.txt (KITTI odometry)."""
    if poses_path is not None:
        if not Path(poses_path).is_file():
            raise FileNotFoundError(f"{poses_path}: poses file not found")
        return Path(poses_path)
    candidates = [seq / "poses.txt", seq.parent.parent / "poses" / f"{seq.name}.txt"]
    for c in candidates:
        if c.is_file():
            return c
    raise KittiDataError(f"{seq}: no poses.txt here nor {candidates[1]} (KITTI publishes poses for sequences "
                         f"00-10 only): pass --poses FILE, or --odometry kiss-icp to estimate them from the scans")


def read_labels(path: Path, kept_rows: np.ndarray) -> np.ndarray:
    """SemanticKITTI ``.label`` of one scan → uint32 per kept point (rows dropped from the scan dropped too)."""
    size = path.stat().st_size
    if size != 4 * len(kept_rows):
        raise KittiDataError(f"{path}: {size:,} bytes = {size / 4:,.2f} labels for a scan of {len(kept_rows):,} "
                             f"points (one uint32 per point): a label file of another scan?")
    labels = np.fromfile(path, dtype="<u4")[kept_rows]
    semantic = labels & 0xFFFF
    unknown = np.setdiff1d(np.unique(semantic), np.fromiter(SEMANTIC_KITTI_IDS, dtype=np.int64))
    if len(unknown):
        raise KittiDataError(f"{path}: semantic label id(s) {', '.join(map(str, unknown[:8]))} are not SemanticKITTI "
                             f"classes (0-259 as in semantic-kitti.yaml)")
    return labels


_CATEGORY_OF = np.zeros(1 << 16, dtype=np.uint8)
for _sem, _name in SEMANTIC_KITTI_TO_AV2.items():
    _CATEGORY_OF[_sem] = CATEGORY_TO_INDEX[_name]
_LABELLED = np.ones(1 << 16, dtype=bool)
_LABELLED[list(UNLABELLED_CLASSES)] = False


def label_arrays(labels: np.ndarray, points: np.ndarray, ego1_SE3_ego0: np.ndarray, instances: dict) -> dict:
    """The flow datasets of one labelled frame: ego flow, valid = labelled static, category, instance,
    moving mask. ``instances`` numbers (semantic, instance) pairs over the sequence (1, 2, …)."""
    semantic = (labels & 0xFFFF).astype(np.int64)
    moving = (semantic >= MOVING_CLASSES.start) & (semantic < MOVING_CLASSES.stop)
    labelled = _LABELLED[semantic]
    instance = np.zeros(len(labels), dtype=np.int16)
    keyed = (labels >> 16) > 0
    keys, which = np.unique(labels[keyed], return_inverse=True)   # ascending, as numbered before
    ids = [instances.setdefault(int(key), min(len(instances) + 1, np.iinfo(np.int16).max)) for key in keys]
    instance[keyed] = np.asarray(ids, dtype=np.int16)[which]
    return {schema.FLOW: ego_flow(ego1_SE3_ego0, points).astype(np.float32),
            schema.FLOW_IS_VALID: labelled & ~moving,
            schema.FLOW_CATEGORY: _CATEGORY_OF[semantic],
            schema.FLOW_INSTANCE: instance,
            schema.MOVING_MASK: moving}


# --- one sequence ---------------------------------------------------------------------------------

def preprocess_kitti(seq_dir: str | Path, out: str | Path, poses_path: str | Path | None = None,
                     ground: str = "auto", ground_threshold_m: float = 0.3, odometry: str | None = None,
                     odometry_max_range_m: float = 100.0, labels: bool = True, trust_poses: bool = False,
                     overwrite: bool = False, progress: bool = True, seed: int = 0,
                     shard: tuple[int, int] = (0, 1)) -> list[dict]:
    """Every sequence of ``seq_dir`` (one sequence, or a folder of them) → an HDF5 log; ``out`` is the .h5
    file (one sequence) or a folder (``<out>/<seq>.h5``). Returns one summary dict per sequence (see
    :func:`convert_sequence`; ``skipped`` for finished files, ``error`` for failed sequences, whose
    output is removed while the others are still written)."""
    folder_out = isinstance(out, str) and out.endswith(("/", os.sep))   # OUT/ is a folder, whatever its name
    seq_dir, out = Path(seq_dir), Path(out)
    if odometry not in (None, "kiss-icp"):
        raise ValueError(f"odometry must be 'kiss-icp' or none, got {odometry!r}")
    if odometry is not None and poses_path is not None:
        raise ValueError(f"give either a poses file ({poses_path}) or --odometry {odometry}, not both")
    if not ground_threshold_m > 0:
        raise ValueError(f"ground threshold must be > 0 m, got {ground_threshold_m}")
    seqs = list_sequences(seq_dir)
    if len(seqs) > 1 and poses_path is not None:
        raise ValueError(f"{seq_dir}: --poses names one file, but this folder holds {len(seqs)} sequences")
    options = KittiOptions(ground=resolve_ground_method(ground), ground_threshold_m=ground_threshold_m,
                           odometry=odometry, odometry_max_range_m=odometry_max_range_m, labels=labels,
                           poses=None if poses_path is None else str(Path(poses_path).resolve()))
    if len(seqs) == 1 and out.suffix == ".h5" and not folder_out:
        targets = [(seqs[0], out)]
    elif out.suffix == ".h5" and not folder_out:
        raise ValueError(f"{out}: {len(seqs)} sequences need an output folder, not one .h5 file")
    else:
        targets = [(s, out / f"{s.name}.h5") for s in seqs]
    jobs = [LogJob(seq.name, path, (str(seq), options.model_dump_json(), trust_poses, seed), str(seq))
            for seq, path in targets]

    def complete(job: LogJob) -> bool:
        return is_current_output(job.out, options, len(list_frames(Path(job.spec[0]) / "velodyne").files))

    if len(jobs) == 1:    # one sequence: its error is the run's
        (job,) = take_shard(jobs, shard)[:1] or [None]
        if job is None:
            return []
        if not overwrite and complete(job):
            return [{"sequence": job.name, "out": str(job.out), "skipped": True}]
        with replacing(job.out):   # an earlier result: no longer what this sequence gives
            return [write_sequence(targets[0][0], job.out, options, trust_poses, progress, seed).summary()]
    summary = run_logs(_convert, jobs, is_complete=complete, shard=shard, overwrite=overwrite, progress=progress,
                       unit="sequence")
    return [_as_dict(r) for r in sorted(summary.results, key=lambda r: r.name)]


def _as_dict(r: LogResult) -> dict:
    if r.skipped:
        return {"sequence": r.name, "out": r.out, "skipped": True}
    if r.error is not None:
        return {"sequence": r.name, "out": r.out, "error": r.error}
    return r.summary()


def _convert(spec: tuple, out_path: str, on_frame) -> LogResult:
    seq, options_json, trust_poses, seed = spec
    return write_sequence(Path(seq), Path(out_path), KittiOptions.model_validate_json(options_json), trust_poses,
                          False, seed, on_frame)


def convert_sequence(seq: Path, out_path: Path, options: KittiOptions, trust_poses: bool = False,
                     progress: bool = True, seed: int = 0) -> dict:
    """One sequence → ``out_path`` (atomic). Summary: frames, points, segments, labelled frames, moving
    points, poses check, odometry trajectory, ground, seconds, frames/s."""
    return write_sequence(seq, out_path, options, trust_poses, progress, seed).summary()


def write_sequence(seq: Path, out_path: Path, options: KittiOptions, trust_poses: bool = False,
                   progress: bool = True, seed: int = 0, on_frame=None) -> LogResult:
    """One sequence → ``out_path`` (atomic), through the one writer; the result's ``extra`` adds the
    sequence, its labelled frames, moving points and odometry trajectory."""
    t0 = time.perf_counter()
    frames = list_frames(seq / "velodyne")
    files = frames.files
    if len(files) < 2:
        raise KittiDataError(f"{seq / 'velodyne'}: a single scan ({files[0].name}) gives no flow pair")
    keys = [int(p.stem) for p in files] if frames.numbers is not None else frames.keys
    stamps = read_times(seq / "times.txt", len(files))
    if stamps is None:
        logger.warning("%s: no times.txt: frames timed by their numbers at 10 Hz", seq)
        stamps = [int(k * 1e8) for k in keys]
    names = [p.name for p in files]
    timing = sweep_timing(stamps, lambda i: names[i], TIME_UNITS["ns"][0], str(seq), KittiDataError)
    label_dir = seq / "labels"
    with_labels = options.labels and label_dir.is_dir()
    if with_labels:
        missing = [p.stem for p in files if not (label_dir / f"{p.stem}.label").is_file()]
        if missing:
            raise KittiDataError(f"{label_dir}: no label file for {len(missing)} scan(s): "
                                 f"{', '.join(m + '.label' for m in missing[:5])}")

    def load(i: int) -> tuple[np.ndarray, np.ndarray]:
        return load_points_and_rows(files[i], DEFAULT_BIN_LAYOUT)

    trajectory = None
    if options.odometry is None:
        poses_file = find_kitti_poses(seq, options.poses)
        tr = read_calib_tr(seq / "calib.txt")
        cam_poses = read_poses(poses_file, files)
        poses = inverse_se3(tr) @ cam_poses @ tr       # world_SE3_cam0 → world_SE3_velodyne
        pose_source = f"{poses_file.name} (cam0) with Tr of calib.txt"
    else:
        scans = (load(i)[0] for i in tqdm(range(len(files)), desc="odometry", disable=not progress))
        poses = odometry_poses(scans, options.odometry_max_range_m, str(seq))
        trajectory = trajectory_summary(poses)
        pose_source = f"kiss-icp (max range {options.odometry_max_range_m:g} m)"

    def frames():
        for i in range(len(files)):
            pts, kept = load(i)
            yield Frame(pts, poses[i], dropped=int(len(kept) - len(pts)), data=(files[i].stem, kept))

    instances: dict[int, int] = {}
    moving = [0]

    def labels(cur: Frame, nxt: Frame, arrays: dict) -> dict:
        if not with_labels:
            return {}
        stem, kept = cur.data
        out = label_arrays(read_labels(label_dir / f"{stem}.label", kept), cur.points, arrays[schema.EGO_MOTION],
                           instances)
        moving[0] += int(out[schema.MOVING_MASK].sum())
        return out

    attrs = LogAttrs(source=f"kitti:{seq.name}", gt_options=options.model_dump_json(), source_num_sweeps=len(files),
                     pose_source=pose_source)
    plan = LogPlan(where=str(seq), error=KittiDataError, stamps=stamps, keys=keys, names=names, time_unit="ns",
                   attrs=attrs, frames=frames, ground=GroundFit(options.ground, options.ground_threshold_m, seed),
                   labels=labels, check_points=lambda i: load(i)[0], poses=poses, timing=timing, desc=seq.name)
    r = write_log(plan, out_path, trust_poses=trust_poses, progress=progress, on_frame=on_frame)
    r.seconds = time.perf_counter() - t0
    r.extra = {"sequence": seq.name, "labelled_frames": r.labelled, "moving_points": moving[0], "odometry": trajectory}
    return r


def describe(result: dict) -> str:
    """One summary line per sequence."""
    if result.get("skipped"):
        return f"{result['sequence']}: already complete → {result['out']}"
    if "error" in result:
        return f"FAILED {result['sequence']}: {result['error']}"
    labels = (f", {result['labelled_frames']} labelled frames ({result['moving_points']:,} moving points)"
              if result["labelled_frames"] else ", no labels")
    gaps = f", {result['segments']} segments (split at gaps)" if result["segments"] > 1 else ""
    if result["nan_points_dropped"]:
        gaps += f", {result['nan_points_dropped']:,} NaN/Inf points dropped"
    return (f"{result['sequence']}: {result['frames']} scans, {result['points']:,} points{gaps}{labels}, poses: "
            f"{result['pose_source']}, ground: {result['ground']}, {result['seconds']:.1f} s "
            f"({result['frames_per_s']:.1f} scans/s) → {result['out']}\n  {result['pose_check']}")
