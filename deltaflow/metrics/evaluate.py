"""Runs over a folder of preprocessed HDF5 logs: official metrics, leaderboard archives and their check.
The ``eval``, ``submit`` and ``validate-submission`` commands are these functions with parsed options.

    res = evaluate_logs("data/val", model=ModelSpec("run/last.ckpt"), out="eval_out")    # figures + JSON/CSV
    write_submission("data/test", "sub.zip", "v2", model=ModelSpec("run/last.ckpt"), supervised=True)
    report = check_submission("sub.zip", "v2", data="data/test")               # report.ok, .problems

Every input check (the folder, the options, output paths, a saved state, the prediction dataset) runs
before a model is loaded or a frame is predicted, so that a slip costs a second, not an hour, and is
one line naming the path or option and the fix (ValueError, FileNotFoundError, OSError).

A model is a loaded one (anything with ``predict`` and ``num_frames``, e.g. ``deltaflow.load(...)``) or a
model spec, loaded by its ``load()`` once the checks have passed and only if a frame is left to predict
(``deltaflow.ModelSpec(source, device=..., overrides={"ego_precision": ...})``). This module never loads a
model itself: metrics score predictions, whoever makes them.

Resumable evaluation: with ``out`` the accumulated sums and the finished frames are saved
(atomically) every ``SAVE_EVERY`` frames and when a run stops on an error to
``<out>/<name>.state.pkl``; a rerun with the same settings continues from there (``restart``
discards it).
"""
from __future__ import annotations

import json
import logging
import os
import pickle
import sys
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from deltaflow.atomic_write import OutputError, prepare_dir, prepare_parent, write_bytes
from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.index import FrameIndex, build_index
from deltaflow.data.prediction_file import KIND, is_prediction_file, read_prediction
from deltaflow.metrics.evaluator import SceneFlowEvaluator
from deltaflow.metrics.moving import MovingAccumulator
from deltaflow.metrics.runner import MASK_MODES, expected_submission_rows, iter_frames, select_entries

log = logging.getLogger(__name__)

SAVE_EVERY = 50
INDEX_KINDS = ("eval", "flow")
FLOW_CONVENTIONS = ("with_ego", "ego_removed")
VERSIONS = ("v1", "v2", "v3")


# ----------------------------------------------------------------------------- inputs

def open_logs(data: str | Path) -> FrameIndex:
    """The frame index of a folder of ``.h5`` logs (or one file), or one line saying what is wrong."""
    data = Path(data)
    if not data.exists():
        raise FileNotFoundError(f"{data}: no such folder; give the folder of preprocessed .h5 logs "
                                f"(the OUT_DIR of `deltaflow preprocess`)")
    if data.is_dir() and not any(not p.name.startswith(".") for p in data.glob("*.h5")):
        # The usual slip: the data root instead of one of its splits.
        splits = sorted({p.parent.name for p in data.glob("*/*.h5") if not p.name.startswith(".")})
        hint = (f"its subfolders {', '.join(splits)} hold logs: give one of them" if splits
                else "give the folder `deltaflow preprocess` wrote")
        raise FileNotFoundError(f"{data}: no .h5 logs in this folder; {hint}")
    return build_index(data)


def _choice(value, allowed: tuple, what: str):
    if value not in allowed:
        raise ValueError(f"{what} must be one of {', '.join(map(str, allowed))}; got {value!r}")
    return value


def _check_source(predictions, model) -> None:
    if (predictions is None) == (model is None):
        raise ValueError("give exactly one prediction source: a stored dataset name (--predictions NAME) "
                         "or a model (--model CKPT_OR_PRESET)")
    if model is not None and not hasattr(model, "predict") and not callable(getattr(model, "load", None)):
        raise TypeError(f"model must be a loaded model (deltaflow.load(...)) or a model spec "
                        f"(deltaflow.ModelSpec(source, device=..., overrides=...)), got {type(model).__name__} "
                        f"{model!r}")


def _check_predictions(index: FrameIndex, entries: list[tuple[int, int]], name: str) -> None:
    """The first frame of each log to read holds the dataset ``name`` (a typo fails before any work), or,
    for a FLOWS.h5 of ``deltaflow predict DATA``, that file has each log's first frame."""
    first: dict[int, int] = {}
    for li, fi in entries:
        first.setdefault(li, fi)
    if is_prediction_file(name):
        import h5py

        with h5py.File(name, "r") as h5:
            for li, fi in first.items():
                read_prediction(h5, index.logs[li].log_id, index.logs[li].timestamps[fi], name)
        return
    if name.endswith(".h5") and Path(name).exists():
        raise ValueError(f"{name}: not a predictions file of `deltaflow predict DATA` (no {KIND!r} attribute)")
    if name.endswith(".h5") or "/" in name or os.sep in name:   # a path, not a dataset name
        raise FileNotFoundError(f"{name}: no such predictions file; give the FLOWS.h5 that `deltaflow predict DATA "
                                f"-o FLOWS.h5` wrote, or the name of a dataset stored in the logs")
    for li, fi in first.items():
        lf = index.logs[li]
        ts = lf.timestamps[fi]
        with open_log(lf.path, warn_reference_frame=False) as r:
            if not r.has(ts, name):
                raise ValueError(f"{lf.path} frame {ts}: no prediction dataset {name!r} "
                                 f"(has {', '.join(r.datasets(ts))})")


def _is_spec(model) -> bool:
    return model is not None and not hasattr(model, "predict")


def _model_name(model) -> str:
    if _is_spec(model):
        return str(model)   # a spec's source
    weights = getattr(model, "weights", None)
    return str(weights.path) if weights is not None else type(model).__name__


def _spec_ego_precision(model) -> str | None:
    """The ``ego_precision`` a spec asks for (part of the resume settings), if it asks for one."""
    return (getattr(model, "overrides", None) or {}).get("ego_precision") if _is_spec(model) else None


def _resolve_model(model):
    """A loaded model as it is; a spec loaded (only called once every check passed)."""
    return model.load() if _is_spec(model) else model


def _progress(frames, total: int, desc: str, show: bool):
    if not show:
        return frames
    from tqdm import tqdm

    return tqdm(frames, total=total, desc=desc, unit="frame", file=sys.stderr)


# ----------------------------------------------------------------------------- metrics

def evaluate_logs(data: str | Path, *, predictions: str | None = None, model=None,
                  flow_convention: str = "with_ego", index: str = "eval", mask: str = "auto",
                  protocol: str = "official", float16: bool = False, limit: int | None = None,
                  out: str | Path | None = None, name: str = "eval", restart: bool = False,
                  progress: bool = False, echo: Callable[[str], None] | None = None) -> dict:
    """Official three-way and bucket-normalized EPE of stored (``predictions``: dataset name) or model
    predictions over the labelled logs of ``data``.

    ``flow_convention``: what stored predictions hold (total flow, or ``ego_removed``); ``index``:
    ``eval`` (official eval-mask frames, else every 5th) or ``flow`` (every labelled frame);
    ``mask``: points to score, ``auto`` = the eval mask when every scored frame has one, else the
    non-ground points; ``protocol``/``float16``: see :class:`SceneFlowEvaluator`; ``limit``: the
    first N frames only; ``out``/``name``: write ``<name>.json``, ``<name>.csv`` and the resume state
    there. ``model``: a loaded model or a model spec, see the module doc (a spec's ``ego_precision``
    override is part of the resume settings). ``echo`` receives the notes a run prints (resuming, logs
    without labels; default: INFO log).

    Returns ``compute()``'s figures with ``settings`` and ``mask_kinds`` (what ``<name>.json``
    holds), plus ``frame_rate_hz`` of the logs and ``files`` written.
    """
    echo = echo or log.info
    _check_source(predictions, model)
    _choice(flow_convention, FLOW_CONVENTIONS, "flow_convention")
    _choice(index, INDEX_KINDS, "index")
    _choice(mask, MASK_MODES, "mask")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit must be a whole number ≥ 1 (the first N frames; None for all), got {limit!r}")
    if out is not None and (not name or Path(name).name != name):
        raise ValueError(f"name {name!r} must be a plain file name (no folder: out sets the folder)")
    # Stored predictions are converted to total flow on reading, so the evaluator sees with-ego flows.
    ev = SceneFlowEvaluator(flow_convention="with_ego", protocol=protocol, threeway_float16=float16)

    logs = open_logs(data)
    entries = _labelled_entries(data, logs, index, echo)
    if limit is not None:
        entries = entries[:limit]
    mask_mode = _mask_mode(data, logs, entries, mask)
    if predictions is not None:
        _check_predictions(logs, entries, predictions)

    settings = {"data": str(Path(data).resolve()), "predictions": predictions,
                "model": None if model is None else _model_name(model),
                "flow_convention": flow_convention, "index": index, "mask": mask, "protocol": protocol,
                "float16": bool(float16), "limit": limit,
                # only when given: state files of runs before this option stay resumable
                **({"ego_precision": ego} if (ego := _spec_ego_precision(model)) else {})}
    state_path = None if out is None else prepare_dir(out) / f"{name}.state.pkl"
    done: set[str] = set()
    if state_path is not None and state_path.exists() and not restart:
        done = _load_state(state_path, ev, settings)
        echo(f"resuming: {len(done)} frames already scored ({state_path})")
    ids = [f"{logs.logs[li].log_id}/{logs.logs[li].timestamps[fi]}" for li, fi in entries]
    todo = [e for e, i in zip(entries, ids) if i not in done]
    loaded = _resolve_model(model) if todo else None

    finished = sorted(done)
    mask_kinds: set[str] = set()
    if todo:
        frames = iter_frames(logs, todo, predictions=predictions, model=loaded,
                             flow_convention=flow_convention, mask_mode=mask_mode)
        mask_kinds = _score(ev, _progress(frames, len(todo), "eval", progress), finished, state_path, settings)
    res = {"settings": settings, "mask_kinds": sorted(mask_kinds), **ev.compute()}
    files = []
    if out is not None:
        from deltaflow.metrics.report import write_csv, write_json

        files = [write_json(res, Path(out) / f"{name}.json"), write_csv(res, Path(out) / f"{name}.csv")]
        _save_state(state_path, ev, finished, settings)
    return {**res, "frame_rate_hz": 1.0 / logs.logs[entries[0][0]].frame_interval_s, "files": files}


def _score(ev: SceneFlowEvaluator, frames, finished: list[str], state_path: Path | None, settings: dict) -> set[str]:
    """Add every frame to ``ev`` (and its id to ``finished``), saving the state as it goes; returns
    the mask kinds used."""
    mask_kinds: set[str] = set()
    try:
        for k, f in enumerate(frames):
            ev.add_frame(f.points, f.pred_flow_total, f.gt_flow, f.ego_motion, f.category, f.is_valid, f.mask,
                         gt_moving=f.moving, frame_id=f.frame_id)
            mask_kinds.add(f.mask_kind)
            finished.append(f.frame_id)
            if state_path is not None and (k + 1) % SAVE_EVERY == 0:
                _save_state(state_path, ev, finished, settings)
    except BaseException:
        # Keep what was scored (add_frame changes nothing on a frame it rejects): a rerun resumes.
        if state_path is not None and finished:
            _save_state(state_path, ev, finished, settings)
        raise
    return mask_kinds


def _labelled_entries(data, logs: FrameIndex, kind: str, echo) -> list[tuple[int, int]]:
    """Frames of ``kind`` to score; unlabelled logs are an error when all are, a note otherwise."""
    unlabelled = [li for li, lf in enumerate(logs.logs) if not any(lf.has_flow)]
    n = len(logs.logs)
    if len(unlabelled) == n:
        which = "its one log has no" if n == 1 else f"none of its {n} logs has"
        raise ValueError(f"{data}: {which} ground-truth flow (unlabelled logs, e.g. a test split): eval needs "
                         f"labelled logs; for predictions only use `deltaflow submit` (leaderboard archive) "
                         f"or `deltaflow predict` (one sample)")
    if unlabelled:
        names = ", ".join(logs.logs[li].log_id for li in unlabelled[:5]) + (", …" if len(unlabelled) > 5 else "")
        echo(f"note: {len(unlabelled)} of {n} logs have no ground-truth flow and are not scored: {names}")
    entries = [(li, fi) for li, fi in select_entries(logs, kind) if li not in unlabelled]
    for li, fi in entries:
        lf = logs.logs[li]
        if not lf.has_flow[fi]:   # an eval mask on a frame without labels: nothing to score against
            raise ValueError(f"{lf.path} frame {lf.timestamps[fi]}: eval frame without ground-truth "
                             f"{schema.FLOW!r} (an eval_mask but no labels); use --index flow or relabel the log")
    if not entries:
        what = ("eval frames (those with an eval_mask, else every 5th labelled frame)" if kind == "eval"
                else "labelled frames")
        raise ValueError(f"{data}: no {what} with a next sweep to score; the logs are too short or the "
                         f"labels incomplete" + ("; try --index flow" if kind == "eval" else ""))
    return entries


def _mask_mode(data, logs: FrameIndex, entries: list[tuple[int, int]], mask: str) -> str:
    """One mask kind for the whole run, never a mix; an eval_mask asked for must be on every frame."""
    has = [logs.logs[li].has_eval_mask[fi] for li, fi in entries]
    if mask == "auto":
        return "eval_mask" if all(has) else "non_ground"
    if mask == "eval_mask" and not all(has):
        li, fi = entries[has.index(False)]
        raise ValueError(f"{data}: --mask eval_mask, but {has.count(False)} of {len(has)} frames have no "
                         f"eval_mask (first {logs.logs[li].log_id}/{logs.logs[li].timestamps[fi]}); "
                         f"use --mask auto, non_ground or all")
    return mask


def _save_state(path: Path, evaluator: SceneFlowEvaluator, done: list[str], settings: dict) -> None:
    write_bytes(path, pickle.dumps({"settings": settings, "done": list(done), "threeway": evaluator.threeway,
                                    "bucketed": evaluator.bucketed, "moving": evaluator.moving,
                                    "rangewise": evaluator.rangewise, "num_frames": evaluator.num_frames}))


def _load_state(path: Path, evaluator: SceneFlowEvaluator, settings: dict) -> set[str]:
    """Restore the sums of a previous run with identical settings; returns its finished frame ids."""
    try:
        with open(path, "rb") as fh:
            state = pickle.load(fh)
        saved, done = state["settings"], set(state["done"])
        threeway, bucketed, num_frames = state["threeway"], state["bucketed"], int(state["num_frames"])
        moving = state.get("moving") or MovingAccumulator()   # states of runs before the moving figures
        rangewise = state["rangewise"]   # a state of a run before the range-wise figures cannot resume them
    except (OSError, EOFError, pickle.UnpicklingError, KeyError, TypeError, AttributeError, ValueError) as err:
        raise ValueError(f"{path}: unreadable evaluation state ({type(err).__name__}: {err}); "
                         f"delete it or pass --restart") from None
    if saved != settings:
        diff = {k: (saved.get(k), v) for k, v in settings.items() if saved.get(k) != v}
        raise ValueError(f"{path}: saved evaluation state has other settings {json.dumps(diff, default=str)}; "
                         f"delete it or pass the same options")
    evaluator.threeway, evaluator.bucketed, evaluator.moving, evaluator.num_frames = threeway, bucketed, moving, num_frames
    evaluator.rangewise = rangewise
    return done


# ----------------------------------------------------------------------------- leaderboard archives

def write_submission(data: str | Path, path: str | Path, version: str = "v2", *, predictions: str | None = None,
                     model=None, supervised: bool | None = None, flow_convention: str = "with_ego",
                     progress: bool = False):
    """Write the leaderboard archive ``path`` (.zip) of every log of ``data`` and validate it.

    ``version``: ``v2`` (AV2 2024: every 5th sweep, all points, ego-removed float16 flow; needs
    ``supervised``: whether the method uses AV2 labels), ``v3`` (leaderboard v3: the eval sweeps named by
    timestamp, all points, ego-removed float16 flow, no metadata) or ``v1`` (AV2 2023 three-way: eval-mask
    points of the eval-mask sweeps, total flow). Labels are not needed. The archive appears only
    complete and validated; on any error there is none (an earlier one at ``path`` is kept).
    Returns the :class:`ValidationReport`.
    """
    from deltaflow.metrics.leaderboard import V2_EVERY, SubmissionV1Writer, SubmissionV2Writer, SubmissionV3Writer

    _choice(version, VERSIONS, "format")
    _check_source(predictions, model)
    _choice(flow_convention, FLOW_CONVENTIONS, "flow_convention")
    if version == "v2" and supervised is None:
        raise ValueError("a v2 archive records whether the method is supervised (trained with AV2 labels): "
                         "pass --supervised or --unsupervised (supervised=True/False)")
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it exists as a folder; give the archive's file name "
                          f"(e.g. {path / 'submission.zip'})")
    if path.suffix != ".zip":
        raise ValueError(f"{path}: a leaderboard archive is a .zip file; give a name ending in .zip")
    logs = open_logs(data)
    if version == "v2":
        entries = select_entries(logs, "all", positions=lambda i: i % V2_EVERY == 0)
        if not entries:
            raise ValueError(f"{data}: no sweep with a next sweep: every log has a single sweep")
    elif version == "v3":
        entries = select_entries(logs, "eval")
        if not entries:
            raise ValueError(f"{data}: no eval sweep with a next sweep: every log has a single sweep")
    else:
        entries = [(li, fi) for li, fi in select_entries(logs, "all") if logs.logs[li].has_eval_mask[fi]]
        if not entries:
            raise ValueError(f"{data}: no frame has an 'eval_mask': the v1 archive needs the official masks "
                             f"(preprocess with the eval masks, or write --format v2)")
    if predictions is not None:
        _check_predictions(logs, entries, predictions)
    prepare_parent(path)   # an existing folder at the path, or a file in its way, fails here
    loaded = _resolve_model(model)

    writer = {"v1": lambda: SubmissionV1Writer(path), "v3": lambda: SubmissionV3Writer(path),
              "v2": lambda: SubmissionV2Writer(path, is_supervised=supervised)}[version]()
    with writer:
        frames = iter_frames(logs, entries, predictions=predictions, model=loaded, flow_convention=flow_convention,
                             mask_mode="eval_mask" if version == "v1" else "all", need_labels=False)
        for f in _progress(frames, len(entries), f"submission {version}", progress):
            _add_to_archive(writer, f, version)
    report = check_submission(path, version, expected=expected_submission_rows(logs, version))
    if not report.ok:   # our own writer disagrees with the checks: never leave that archive to upload
        path.unlink(missing_ok=True)
        report.raise_if_invalid()
    return report


def _add_to_archive(writer, f, version: str) -> None:
    p = f.points.astype(np.float64)
    T = f.ego_motion
    ego = p @ T[:3, :3].T + T[:3, 3] - p
    pred = np.asarray(f.pred_flow_total, dtype=np.float64)
    if not np.isfinite(pred[f.mask]).all():
        raise ValueError(f"{f.frame_id}: prediction has NaN/Inf values")
    if version == "v2":
        writer.add(f.log_id, f.position, pred - ego)
    elif version == "v3":
        writer.add(f.log_id, f.timestamp, pred - ego)
    else:
        residual = pred[f.mask] - ego[f.mask]
        writer.add(f.log_id, f.timestamp, pred[f.mask], np.linalg.norm(residual, axis=1) >= 0.05)


def check_submission(path: str | Path, version: str = "v2", data: str | Path | None = None, *,
                     expected: dict | None = None):
    """Validate an archive before upload: names, columns, dtypes, and with ``data`` (or ``expected``
    rows) the files and row counts of its logs. A file that is no zip archive at all is an error;
    what is wrong inside one is listed in the returned report's ``problems``."""
    from deltaflow.metrics.leaderboard import validate_submission

    _choice(version, VERSIONS, "format")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file; give the .zip archive `deltaflow submit` wrote")
    if path.is_dir():
        raise ValueError(f"{path}: a folder, not a .zip archive; give the archive first, then DATA")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty file (0 bytes), not a zip archive (an interrupted copy?); "
                         f"write it again with `deltaflow submit`")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a zip archive ({size} bytes: truncated or another kind of file); "
                         f"write it again with `deltaflow submit`")
    if expected is None and data is not None:
        expected = expected_submission_rows(open_logs(data), version)
    report = validate_submission(path, version, expected)
    if not report.ok:
        for other in VERSIONS:
            if other != version and validate_submission(path, other).ok:
                report.problems.append(f"this looks like a {other} archive: check it with --format {other}")
                break
    return report
