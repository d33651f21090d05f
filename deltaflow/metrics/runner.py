"""Frames of preprocessed HDF5 logs with their predictions, for the evaluator and the archives.

Predictions come from a dataset stored in each timestamp group (``--predictions NAME``; total flow
by default, metres per frame, like ``flow``) or from a loaded model (``deltaflow.load(source)``;
``model.predict(frames, poses, ground_masks)`` with ``model.num_frames`` frames, history
clamped to the first frame of the log as the training data does). Files are read with
``deltaflow.data.h5io`` and listed with ``deltaflow.data.index``.

Ego motion of frame i: the stored ``ego_motion`` (what the labels were made with) when the group has
it, else ``inv(pose_{i+1}) @ pose_i`` in float64.

The runs that use these frames (metrics with a resume state, archives) are in evaluate.py.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import h5py
import numpy as np

from deltaflow.data import schema
from deltaflow.data.h5io import LogReader
from deltaflow.data.index import FrameIndex
from deltaflow.data.prediction_file import is_prediction_file, read_prediction
from deltaflow.data.window import read_window
from deltaflow.geometry import inverse_se3

MASK_MODES = ("auto", "eval_mask", "non_ground", "all")


@dataclass
class EvalFrame:
    """One frame to score or submit: points of sweep i, its prediction, labels when present."""

    log_id: str
    position: int                 # sweep index in the log (0-based)
    timestamp: int
    points: np.ndarray            # (N, 3) own ego frame
    pred_flow_total: np.ndarray   # (N, 3) metres per frame, ego motion included
    ego_motion: np.ndarray        # (4, 4) float64 ego(i+1)_SE3_ego(i)
    mask: np.ndarray              # (N,) points to score (see mask modes)
    mask_kind: str                # which mask was used
    eval_mask: np.ndarray | None
    gt_flow: np.ndarray | None
    is_valid: np.ndarray | None
    category: np.ndarray | None
    moving: np.ndarray | None = None   # schema.MOVING_MASK of real scans (SemanticKITTI)

    @property
    def frame_id(self) -> str:
        return f"{self.log_id}/{self.timestamp}"


def select_entries(index: FrameIndex, kind: str, positions: Callable[[int], bool] | None = None) -> list[tuple[int, int]]:
    """(log, position) entries of ``kind`` that have a successor sweep (P_t)."""
    out = []
    for li, fi in index.entries(kind):
        if fi + 1 < len(index.logs[li].timestamps) and (positions is None or positions(fi)):
            out.append((li, fi))
    return out


def _read_mask(r: LogReader, ts: int, n: int, mode: str, where: str) -> tuple[np.ndarray, str, np.ndarray | None]:
    eval_mask = r.read(ts, schema.EVAL_MASK).astype(bool) if r.has(ts, schema.EVAL_MASK) else None
    ground = r.read(ts, schema.GROUND_MASK).astype(bool) if r.has(ts, schema.GROUND_MASK) else None
    if mode == "auto":
        mode = "eval_mask" if eval_mask is not None else ("non_ground" if ground is not None else "all")
    if mode == "eval_mask":
        if eval_mask is None:
            raise ValueError(f"{where}: no {schema.EVAL_MASK!r} dataset (use --mask non_ground or all)")
        mask = eval_mask
    elif mode == "non_ground":
        if ground is None:
            raise ValueError(f"{where}: no {schema.GROUND_MASK!r} dataset (use --mask all)")
        mask = ~ground
    else:
        mask = np.ones(n, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"{where}: {mode} has shape {mask.shape}, expected ({n},)")
    return mask, mode, eval_mask


def iter_frames(index: FrameIndex, entries: list[tuple[int, int]], predictions: str | None = None,
                model=None, flow_convention: str = "with_ego", mask_mode: str = "auto",
                need_labels: bool = True) -> Iterator[EvalFrame]:
    """Yield an :class:`EvalFrame` per entry; exactly one of ``predictions`` (a dataset name in the logs, or
    the path of a FLOWS.h5 that ``deltaflow predict DATA`` wrote) or ``model``."""
    if (predictions is None) == (model is None):
        raise ValueError("give exactly one of a prediction dataset name or a model")
    if mask_mode not in MASK_MODES:
        raise ValueError(f"mask must be one of {MASK_MODES}, got {mask_mode!r}")
    num_frames = None if model is None else int(model.num_frames)
    readers: dict[int, LogReader] = {}
    windows: dict[int, dict] = {}   # per log: the sweeps of its last model window (read_window)
    flows_file = h5py.File(predictions, "r") if predictions is not None and is_prediction_file(predictions) else None
    try:
        for li, fi in entries:
            lf = index.logs[li]
            r = readers.get(li)
            if r is None:
                for old in readers.values():   # one log open at a time: entries are in log order
                    old.close()
                windows.clear()
                readers = {li: (r := LogReader(lf.path, warn_reference_frame=False))}
            ts, ts_next = lf.timestamps[fi], lf.timestamps[fi + 1]
            where = f"{lf.path} frame {ts}"
            points = r.read(ts, schema.LIDAR)
            n = len(points)
            if r.has(ts, schema.EGO_MOTION):
                ego_motion = r.read(ts, schema.EGO_MOTION).astype(np.float64)
            else:
                ego_motion = inverse_se3(r.read(ts_next, schema.POSE)) @ r.read(ts, schema.POSE).astype(np.float64)
            if predictions is not None:
                if flows_file is not None:   # FLOWS.h5 of `deltaflow predict DATA`
                    pred = read_prediction(flows_file, lf.log_id, ts, predictions)
                elif not r.has(ts, predictions):
                    raise ValueError(f"{where}: no prediction dataset {predictions!r} (has {', '.join(r.datasets(ts))})")
                else:
                    pred = r.read(ts, predictions)
                if pred.shape != (n, 3):
                    raise ValueError(f"{where}: prediction {predictions!r} has shape {pred.shape}, expected ({n}, 3)")
                if flow_convention == "ego_removed":
                    p = points.astype(np.float64)
                    pred = pred.astype(np.float64) + (p @ ego_motion[:3, :3].T + ego_motion[:3, 3] - p)
            else:
                # history inside the frame's segment: it never reaches across a gap in the sweeps
                frames, poses, ground = read_window(r, lf, fi, num_frames, windows.setdefault(li, {}))
                pred = np.asarray(model.predict(frames, poses, ground))
            mask, kind, eval_mask = _read_mask(r, ts, n, mask_mode, where)
            has_labels = r.has(ts, schema.FLOW)
            if need_labels and not has_labels:
                raise ValueError(f"{where}: no ground truth {schema.FLOW!r} to evaluate against "
                                 f"(a test split? write a submission instead)")
            yield EvalFrame(
                log_id=lf.log_id, position=fi, timestamp=int(ts), points=points, pred_flow_total=pred,
                ego_motion=ego_motion, mask=mask, mask_kind=kind, eval_mask=eval_mask,
                gt_flow=r.read(ts, schema.FLOW) if has_labels else None,
                is_valid=r.read(ts, schema.FLOW_IS_VALID).astype(bool) if has_labels else None,
                category=r.read(ts, schema.FLOW_CATEGORY) if has_labels else None,
                moving=r.read(ts, schema.MOVING_MASK).astype(bool) if has_labels and r.has(ts, schema.MOVING_MASK)
                else None,
            )
    finally:
        for old in readers.values():
            old.close()
        if flows_file is not None:
            flows_file.close()


def expected_submission_rows(index: FrameIndex, version: str) -> dict[str, dict[int, int]]:
    """What ``validate_submission`` should find, read from the logs: v2 per log {position: points}
    for every sweep with a successor; v1 per log {timestamp: masked points} for eval-mask frames; v3
    per log {timestamp: points} for the eval frames (``eval_positions``) with a successor.

    Point counts come from the HDF5 dataset shapes (h5py directly: LogReader reads whole arrays),
    so checking a test split does not read its points."""
    out: dict[str, dict[int, int]] = {}
    for lf in index.logs:
        rows = {}
        eval_positions = set(lf.eval_positions)
        with h5py.File(lf.path, "r") as h5:
            for pos, ts in enumerate(lf.timestamps[:-1]):
                group = h5[str(ts)]
                if version == "v2":
                    rows[pos] = int(group[schema.LIDAR].shape[0])
                elif version == "v3":
                    if pos in eval_positions:
                        rows[ts] = int(group[schema.LIDAR].shape[0])
                elif schema.EVAL_MASK in group:
                    rows[ts] = int(np.count_nonzero(group[schema.EVAL_MASK][()]))
        if rows:
            out[lf.log_id] = rows
    return out
