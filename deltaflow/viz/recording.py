"""A whole predicted sequence, to look at: a Rerun recording (``.rrd``, ``pip install rerun-sdk``) and a
bird's-eye-view animation (``.gif``, or ``.mp4`` where ffmpeg is installed).

Per log (entity ``<log_id>/…``), on the timelines ``sweep`` (position in the log) and ``time`` (the
sweep's timestamp in ns): ``points`` in the world frame coloured by their motion (flow with ego motion
removed, the optical-flow colour wheel of deltaflow/viz/bev.py), ``flow`` arrows for the points that
move (> 5 cm per frame), ``ego`` the trajectory so far and ``ego/now`` the current position; where the
log has ground truth, ``error`` (points coloured by end-point error, white 0 → red ≥ 0.5 m) and
``dynamic``/``static`` (the GT masks at 0.05 m per frame, the three-way EPE threshold).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from deltaflow.atomic_write import atomic_path, commit, discard, prepare_parent, suffixed_temp_path
from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.index import build_index
from deltaflow.data.prediction_file import ATTR_KIND, FLOW, KIND
from deltaflow.geometry import ego_flow, relative_pose, transform_points
from deltaflow.viz.bev import flow_to_rgb, movers_on_top

MOVING_M = 0.05          # per frame: the dynamic threshold of the three-way EPE
ERROR_SCALE_M = 0.5      # end-point error shown fully red
MAX_ARROWS = 4000        # per sweep: a readable picture (the moving points are subsampled beyond)


@dataclass
class Sweep:
    log_id: str
    position: int
    timestamp: int
    points: np.ndarray           # (N, 3) own ego frame
    pose: np.ndarray             # (4, 4) world_SE3_ego
    flow: np.ndarray             # (N, 3) predicted total flow
    ego_flow: np.ndarray         # (N, 3)
    gt_flow: np.ndarray | None   # (N, 3) or None
    ground: np.ndarray | None


def read_sweeps(flows_path: str | Path, data: str | Path | None = None):
    """Yield the predicted sweeps of a FLOWS.h5 with their points from ``data`` (default: the folder the
    predictions were made from, recorded in the file)."""
    flows_path = Path(flows_path)
    if not flows_path.is_file():
        raise FileNotFoundError(f"{flows_path}: no such predictions file (deltaflow predict DATA --model M -o FILE)")
    try:
        flows = h5py.File(flows_path, "r")
    except OSError as err:   # the input, not the output: say so before anything is written
        raise ValueError(f"{flows_path}: not an HDF5 file ({' '.join(str(err).split())}): give the FLOWS.h5 that "
                         f"`deltaflow predict DATA --model M -o FLOWS.h5` wrote") from None
    with flows:
        if flows.attrs.get(ATTR_KIND) != KIND:
            raise ValueError(f"{flows_path}: not a predictions file of `deltaflow predict DATA`")
        recorded = flows.attrs.get("data")
        data = data or recorded
        if not data:
            raise ValueError(f"{flows_path}: give --data (the folder of preprocessed logs it was predicted from)")
        if data == recorded and not Path(data).exists():
            raise FileNotFoundError(f"{flows_path}: its logs were predicted from {data}, which is gone: pass --data "
                                    f"FOLDER (the preprocessed logs, moved or copied)")
        index = build_index(data)
        known = {lf.log_id for lf in index.logs}
        missing = sorted(set(flows) - known)
        if missing:
            raise ValueError(f"{flows_path}: log(s) {', '.join(missing[:3])} are not in {data}: give the --data "
                             f"folder the predictions were made from")
        for lf in index.logs:
            if lf.log_id not in flows:
                continue
            group = flows[lf.log_id]
            with open_log(lf.path, warn_reference_frame=False) as r:
                for pos, ts in enumerate(lf.timestamps):
                    if str(ts) not in group or pos + 1 >= len(lf.timestamps):
                        continue
                    pts = r.read(ts, schema.LIDAR)
                    pose = r.read(ts, schema.POSE).astype(np.float64)
                    ego_motion = (r.read(ts, schema.EGO_MOTION) if r.has(ts, schema.EGO_MOTION)
                                  else relative_pose(r.read(lf.timestamps[pos + 1], schema.POSE), pose))
                    ego = ego_flow(ego_motion, pts.astype(np.float32))
                    yield Sweep(lf.log_id, pos, int(ts), pts, pose, group[str(ts)][FLOW][()], ego,
                                r.read(ts, schema.FLOW) if r.has(ts, schema.FLOW) else None,
                                r.read(ts, schema.GROUND_MASK).astype(bool) if r.has(ts, schema.GROUND_MASK) else None)


def _shown(s: Sweep) -> np.ndarray:
    """The points drawn: finite flow, not ground."""
    keep = np.isfinite(s.flow).all(axis=1)
    return keep if s.ground is None else keep & ~s.ground


def _error_rgb(err: np.ndarray) -> np.ndarray:
    t = np.clip(np.nan_to_num(err) / ERROR_SCALE_M, 0, 1)[:, None]
    return ((1 - t) * np.array([1.0, 1.0, 1.0]) + t * np.array([0.9, 0.1, 0.1])).clip(0, 1)


def write_recording(flows_path: str | Path, out: str | Path, data: str | Path | None = None,
                    max_magnitude: float = 1.0) -> dict:
    """Write the Rerun recording ``out`` (.rrd); returns what it holds (logs, sweeps, entities)."""
    try:
        import rerun as rr
    except ImportError:
        raise ValueError("the viewer needs rerun-sdk: pip install rerun-sdk (or 'deltaflow[viewer]')") from None
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"{out}: a Rerun recording ends in .rrd")
    trajectories: dict[str, list] = {}
    entities: set[str] = set()
    sweeps = 0
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream("deltaflow")
        rec.save(str(tmp))
        for s in read_sweeps(flows_path, data):
            rec.set_time("sweep", sequence=s.position)
            rec.set_time("time", timestamp=np.datetime64(s.timestamp, "ns"))
            keep = _shown(s)
            world = transform_points(s.pose, s.points[keep].astype(np.float32))
            motion = (s.flow - s.ego_flow)[keep]
            base = s.log_id
            rec.log(f"{base}/points", rr.Points3D(world, colors=flow_to_rgb(motion[:, :2], max_magnitude), radii=0.05))
            moving = np.flatnonzero(np.linalg.norm(motion, axis=1) > MOVING_M)
            if len(moving) > MAX_ARROWS:
                moving = moving[np.linspace(0, len(moving) - 1, MAX_ARROWS).astype(int)]
            vectors = (motion[moving].astype(np.float64) @ s.pose[:3, :3].T).astype(np.float32)
            rec.log(f"{base}/flow", rr.Arrows3D(origins=world[moving], vectors=vectors,
                                                colors=flow_to_rgb(motion[moving, :2], max_magnitude)))
            track = trajectories.setdefault(base, [])
            track.append(s.pose[:3, 3].astype(np.float32))
            rec.log(f"{base}/ego", rr.LineStrips3D([np.stack(track)], colors=[[255, 255, 255]]))
            rec.log(f"{base}/ego/now", rr.Points3D(track[-1][None], colors=[[255, 200, 0]], radii=0.4))
            names = ["points", "flow", "ego", "ego/now"]
            if s.gt_flow is not None:
                gt = s.gt_flow[keep]
                err = np.linalg.norm(s.flow[keep] - gt, axis=1)
                dynamic = np.linalg.norm(gt - s.ego_flow[keep], axis=1) >= MOVING_M
                rec.log(f"{base}/error", rr.Points3D(world, colors=_error_rgb(err), radii=0.05))
                rec.log(f"{base}/dynamic", rr.Points3D(world[dynamic], colors=[[255, 80, 80]], radii=0.06))
                rec.log(f"{base}/static", rr.Points3D(world[~dynamic], colors=[[120, 120, 120]], radii=0.03))
                names += ["error", "dynamic", "static"]
            entities.update(f"/{base}/{n}" for n in names)
            sweeps += 1
        rec.flush()
        del rec   # closes the file sink before the rename
    if not sweeps:
        raise ValueError(f"{flows_path}: no predicted sweep to show")
    return {"logs": len(trajectories), "sweeps": sweeps, "entities": sorted(entities), "out": str(out)}


def write_animation(flows_path: str | Path, out: str | Path, data: str | Path | None = None, extent_m: float = 35.0,
                    fps: int = 10, max_magnitude: float = 1.0) -> dict:
    """A bird's-eye-view animation (``.gif``; ``.mp4`` needs ffmpeg) of the predicted motion, one frame
    per sweep, in each sweep's ego frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.animation as animation
    import matplotlib.pyplot as plt

    out = Path(out)
    if out.suffix not in (".gif", ".mp4"):
        raise ValueError(f"{out}: the animation is a .gif or an .mp4")
    if out.suffix == ".mp4" and not animation.FFMpegWriter.isAvailable():
        raise ValueError(f"{out}: an .mp4 needs ffmpeg (apt-get install ffmpeg), or write a .gif")
    sweeps = list(read_sweeps(flows_path, data))
    if not sweeps:
        raise ValueError(f"{flows_path}: no predicted sweep to show")
    fig, ax = plt.subplots(figsize=(6, 6))
    fig.patch.set_facecolor("0.15")

    def draw(i):
        s = sweeps[i]
        ax.clear()
        ax.set_facecolor("0.15")
        keep = _shown(s)
        p = s.points[keep]
        near = (np.abs(p[:, 0]) <= extent_m) & (np.abs(p[:, 1]) <= extent_m)
        motion = np.nan_to_num((s.flow - s.ego_flow)[keep][near][:, :2])
        order, size = movers_on_top(motion, 0.6)
        ax.scatter(p[near][order, 0], p[near][order, 1], c=flow_to_rgb(motion[order], max_magnitude), s=size,
                   linewidths=0)
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
        ax.set_aspect("equal")
        ax.set_title(f"{s.log_id[:18]}  sweep {s.position}", color="white", fontsize=9)
        ax.tick_params(colors="0.7", labelsize=7)

    anim = animation.FuncAnimation(fig, draw, frames=len(sweeps), interval=1000 / fps)
    writer = animation.PillowWriter(fps=fps) if out.suffix == ".gif" else animation.FFMpegWriter(fps=fps)
    prepare_parent(out)
    tmp = suffixed_temp_path(out)   # the writers choose the format by the suffix
    try:
        anim.save(str(tmp), writer=writer)
        commit(tmp, out)
    finally:
        discard(tmp)
        plt.close(fig)
    return {"frames": len(sweeps), "out": str(out)}
