"""Whole-sequence inference: the flow of every sweep of every log of a preprocessed folder, in one HDF5
file (FLOWS.h5, deltaflow/data/prediction_file.py) that ``deltaflow eval DATA --predictions FLOWS.h5``
and ``deltaflow submit`` read. Every sweep whose successor is in its segment gets a flow (a sweep before
a gap in the recording, or the last of a log, has none); history is padded within the segment, as in
training and evaluation.

Resumable: each log is written to its own part file (atomically) in a hidden folder beside the output;
a rerun with the same model and settings keeps the finished parts, and FLOWS.h5 is assembled from them
once every log is done (atomically too), after which the parts are removed.
"""
from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from deltaflow.atomic_write import atomic_path, prepare_dir
from deltaflow.data import schema
from deltaflow.data.batch import Frames, offsets_from_counts
from deltaflow.data.h5io import LogWriter, open_log
from deltaflow.data.index import FrameIndex, LogFrames, build_index
from deltaflow.data.prediction_file import ATTR_KIND, ATTR_SETTINGS, FLOW, KIND, VERSION
from deltaflow.data.window import read_window
from deltaflow.models.base import frames_from_numpy, nan_where_not_finite


@dataclass
class SequenceSummary:
    logs: int
    sweeps: int
    resumed_logs: int
    path: Path


def prediction_positions(lf: LogFrames) -> list[int]:
    """Sweeps of a log that get a flow: those whose successor is in their segment."""
    return [i for i in range(len(lf.timestamps)) if lf.has_successor(i)]


def _settings(model, batch_size: int) -> str:
    weights = getattr(model, "weights", None)
    return json.dumps({"model": model.config.model_dump(mode="json"),
                       "weights": None if weights is None else str(weights.path),
                       "batch_size": int(batch_size), "version": VERSION}, sort_keys=True)


def concat_frames(samples: list[Frames]) -> Frames:
    """One batch of several single-sample ``Frames`` (same number of frames)."""
    num = samples[0].num_frames
    return Frames(
        points=[torch.cat([s.points[f] for s in samples]) for f in range(num)],
        offsets=[offsets_from_counts([len(s.points[f]) for s in samples]) for f in range(num)],
        poses=torch.cat([s.poses for s in samples]),
        ground_mask=[torch.cat([s.ground_mask[f] for s in samples]) for f in range(num)],
    )


@torch.no_grad()
def predict_log(model, lf: LogFrames, batch_size: int = 1, bar=None) -> dict[int, np.ndarray]:
    """Total flow of every predicted sweep of one log, by timestamp."""
    positions = prediction_positions(lf)
    out: dict[int, np.ndarray] = {}
    was_training = model.training
    model.eval()
    try:
        with open_log(lf.path, warn_reference_frame=False) as r:
            window: dict = {}   # each sweep read once, not num_frames times (read_window)
            for start in range(0, len(positions), batch_size):
                chunk = positions[start:start + batch_size]
                samples, raw = [], []
                for pos in chunk:
                    frames, poses, ground = read_window(r, lf, pos, model.num_frames, window)
                    try:
                        samples.append(frames_from_numpy(frames, poses, ground, model.num_frames))
                    except ValueError as err:
                        raise ValueError(f"{lf.path} frame {lf.timestamps[pos]}: {err}") from None
                    raw.append(frames[-2])
                pred = model(concat_frames(samples).to(model.device))
                flows = pred.flow_total.float().cpu().numpy()
                bounds = pred.offsets.tolist()
                for k, pos in enumerate(chunk):
                    out[lf.timestamps[pos]] = nan_where_not_finite(flows[bounds[k]:bounds[k + 1]].copy(), raw[k])
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        model.train(was_training)
    return out


def _parts_dir(out: Path) -> Path:
    return out.with_name(f".{out.name}.parts")


def _part_is_done(path: Path, settings: str) -> bool:
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as h5:
            return bool(h5.attrs.get(schema.ATTR_COMPLETE, False)) and h5.attrs.get(ATTR_SETTINGS) == settings
    except OSError:
        return False


def predict_logs(model, data: str | Path | FrameIndex, out: str | Path, batch_size: int = 1,
                 progress: bool = True) -> SequenceSummary:
    """Write FLOWS.h5 (``out``) with the model's flow of every sweep of every log of ``data``."""
    if batch_size < 1:
        raise ValueError(f"batch size must be ≥ 1, got {batch_size}")
    out = Path(out)
    if out.suffix != ".h5":
        raise ValueError(f"{out}: the predictions file must end in .h5")
    if out.is_dir():
        raise ValueError(f"{out}: exists as a folder; give a file name such as {out / 'flows.h5'}")
    index = data if isinstance(data, FrameIndex) else build_index(data)
    if not index.logs:
        raise ValueError(f"{data}: no logs to predict")
    folders = {lf.path.parent.resolve() for lf in index.logs}
    if out.parent.resolve() in folders:
        raise ValueError(f"{out}: inside the data folder, where it would be read as a log; write it elsewhere "
                         f"(e.g. {out.parent.parent / out.name})")
    settings = _settings(model, batch_size)
    parts = prepare_dir(_parts_dir(out))
    total = sum(len(prediction_positions(lf)) for lf in index.logs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="predict", unit="sweep", file=sys.stderr)
    resumed = 0
    try:
        for lf in index.logs:
            part = parts / f"{lf.log_id}.h5"
            if _part_is_done(part, settings):
                resumed += 1
                if bar is not None:
                    bar.update(len(prediction_positions(lf)))
                continue
            flows = predict_log(model, lf, batch_size, bar)
            with LogWriter(part, {ATTR_SETTINGS: settings}) as w:
                for ts, flow in flows.items():
                    w.add_frame(ts, {FLOW: flow})
    finally:
        if bar is not None:
            bar.close()
    weights = getattr(model, "weights", None)
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs[ATTR_KIND] = KIND
        h5.attrs[schema.ATTR_SCHEMA_VERSION] = VERSION
        h5.attrs["convention"] = "total flow (ego motion included), metres per frame, in each sweep's ego frame"
        h5.attrs["model"] = weights.report() if weights is not None else f"{model.config.name} (random initialisation)"
        h5.attrs["ego_precision"] = str(getattr(model.config, "ego_precision", "float64"))
        h5.attrs[ATTR_SETTINGS] = settings
        if not isinstance(data, FrameIndex):   # where the points are, for `deltaflow view`
            h5.attrs["data"] = str(Path(data).resolve())
        for lf in index.logs:
            with h5py.File(parts / f"{lf.log_id}.h5", "r") as part:
                group = h5.create_group(lf.log_id)
                for ts in part:
                    part.copy(part[ts], group, name=ts)
    shutil.rmtree(parts, ignore_errors=True)
    return SequenceSummary(len(index.logs), total, resumed, out)
