"""Reporting of ``SceneFlowEvaluator.compute()`` results: paper-style text tables, JSON and CSV.

Accumulation lives in threeway.py/bucketed.py; this file only formats. Files are written to a
temporary name and renamed, so a crash never leaves a truncated report. JSON has NaN as ``null``.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from deltaflow.atomic_write import write_text
from deltaflow.categories import DYNAMIC_META_CLASSES, META_CLASSES

_SHORT = {"BACKGROUND": "Background", "CAR": "Car", "OTHER_VEHICLES": "Other veh.",
          "PEDESTRIAN": "Pedestrian", "WHEELED_VRU": "Wheeled VRU"}


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([line(header), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])


def format_tables(res: dict, per_bucket: bool = True, frame_rate_hz: float = 10.0) -> str:
    """Three-way, per-class bucket-normalized and (optionally) per-bucket tables, as in the papers.
    ``frame_rate_hz`` only labels the speed buckets in m/s (they are defined in m/frame)."""
    tw, b = res["threeway"], res["bucketed"]
    out = [f"{res['num_frames']} frames, protocol {res['protocol']}"
           + (", three-way on float16 flows" if res.get("threeway_float16") else "")]
    out.append("\nBucket-normalized EPE (AV2 2024; dynamic: normalized, static: EPE in m)")
    dyn_cols = ["Mean"] + [_SHORT[c] for c in DYNAMIC_META_CLASSES]
    out.append(_table(["", *dyn_cols],
                      [["Dynamic", _fmt(b["dynamic"]["mean"]), *(_fmt(b["dynamic"][c]) for c in DYNAMIC_META_CLASSES)],
                       ["Static", _fmt(b["static"]["mean"]), *(_fmt(b["static"][c]) for c in DYNAMIC_META_CLASSES)]]))
    out.append(f"Mean: Dynamic over the 4 classes above; Static over them and Background "
               f"(Background static EPE {_fmt(b['static']['BACKGROUND'])} m). Official 5-class mean "
               f"dynamic (Background included when it has moving points): {_fmt(b['mean_dynamic_all_classes'])}")
    out.append("\nThree-way EPE (AV2 2023; m)")
    out.append(_table(["Three-way", "FD", "FS", "BS", "Dynamic IoU"],
                      [[_fmt(tw["mean"]), _fmt(tw["FD"]), _fmt(tw["FS"]), _fmt(tw["BS"]), _fmt(tw["IoU"])]]))
    if res.get("rangewise"):
        out.append("\n" + format_rangewise(res["rangewise"]))
    if res.get("moving"):
        out.append("\n" + format_moving(res["moving"], frame_rate_hz))
    if per_bucket:
        out.append(f"\nPer speed bucket (m/s at {frame_rate_hz:g} Hz): normalized EPE (count)")
        out.append(format_bucket_table(res["bucketed_table"], frame_rate_hz))
    return "\n".join(out)


def format_rangewise(r: dict) -> str:
    """SSF's range-wise EPE: one row per motion, one column per distance bucket, then the point counts."""
    buckets = r["buckets"]
    rows = [[m, _fmt(r[m]["Mean"]), *(_fmt(r[m][b]) for b in buckets)] for m in ("Static", "Dynamic")]
    rows.append(["points", "", *(f"{r['count']['Static'][b]}/{r['count']['Dynamic'][b]}" for b in buckets)])
    return "\n".join([
        f"Range-wise EPE (SSF; m; L2 distance from the sensor; dynamic: GT speed >= {r['dynamic_speed_m_s']:g} m/s "
        f"without ego motion; points static/dynamic)",
        _table(["", "Mean", *(f"{b} m" for b in buckets)], rows)])


def format_moving(m: dict, frame_rate_hz: float = 10.0) -> str:
    """The moving-object IoU (LiDAR-MOS convention) and static EPE of real scans (moving.py)."""
    return "\n".join([
        f"Moving objects (real-scan labels: moving vs non-moving points; predicted moving when flow minus ego "
        f"flow >= {m['threshold_m']:g} m per frame = {m['threshold_m'] * frame_rate_hz:g} m/s)",
        _table(["Moving IoU", "Precision", "Recall", "Static EPE (m)", "moving pts", "static pts"],
               [[_fmt(m["IoU"]), _fmt(m["precision"]), _fmt(m["recall"]), _fmt(m["static_EPE"]),
                 str(m["moving_points"]), str(m["static_points"])]])])


def format_bucket_table(table: dict, frame_rate_hz: float = 10.0) -> str:
    """One row per non-empty speed bucket, one column per meta-class: normalized error (count)."""
    edges, counts, err = table["bucket_edges"], table["count"], table["normalized_error"]
    rows = []
    for j in range(len(edges) - 1):
        if not any(counts[i][j] for i in range(len(META_CLASSES))):
            continue
        lo, hi = edges[j] * frame_rate_hz, edges[j + 1] * frame_rate_hz
        label = f"[{lo:.1f}, {'inf' if math.isinf(hi) else f'{hi:.1f}'})" + (" static" if j == 0 else "")
        rows.append([label] + [f"{_fmt(err[i][j], 3)} ({counts[i][j]})" if counts[i][j] else "-"
                               for i in range(len(META_CLASSES))])
    return _table(["speed"] + [_SHORT[c] for c in META_CLASSES], rows) if rows else "(no points)"


def nan_to_none(x):
    """``x`` (nested dicts, lists, numbers) with every NaN or infinite float as None: strict JSON's null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [nan_to_none(v) for v in x]
    return x


def write_json(res: dict, path: str | Path, extra: dict | None = None) -> Path:
    """The whole result dict (plus ``extra``, e.g. the command line) as strict JSON (NaN → null)."""
    payload = nan_to_none({**(extra or {}), **res})
    return write_text(Path(path), json.dumps(payload, indent=2, allow_nan=False) + "\n")


def csv_rows(res: dict) -> list[dict]:
    """Long-form rows: metric, class, bucket bounds (speed buckets: m/frame; range-wise: m of distance), value,
    count."""
    rows = []
    for k in ("FD", "FS", "BS", "mean", "IoU"):
        rows.append(dict(metric="threeway", cls=k, bucket_low="", bucket_high="", value=res["threeway"][k], count=""))
    for kind in ("dynamic", "static"):
        for cls, v in res["bucketed"][kind].items():
            rows.append(dict(metric=f"bucketed_{kind}", cls=cls, bucket_low="", bucket_high="", value=v, count=""))
    for k in ("IoU", "precision", "recall", "static_EPE"):
        if res.get("moving"):
            rows.append(dict(metric="moving", cls=k, bucket_low="", bucket_high="", value=res["moving"][k], count=""))
    if res.get("rangewise"):
        r = res["rangewise"]
        for motion in ("Static", "Dynamic"):
            for b in r["buckets"]:
                lo, hi = b.split("-")
                rows.append(dict(metric=f"rangewise_{motion.lower()}", cls="", bucket_low=float(lo),
                                 bucket_high=float(hi), value=r[motion][b], count=r["count"][motion][b]))
            rows.append(dict(metric=f"rangewise_{motion.lower()}", cls="Mean", bucket_low="", bucket_high="",
                             value=r[motion]["Mean"], count=""))
    t = res["bucketed_table"]
    for i, cls in enumerate(t["classes"]):
        for j in range(len(t["bucket_edges"]) - 1):
            if t["count"][i][j]:
                rows.append(dict(metric="bucket_normalized_error", cls=cls, bucket_low=t["bucket_edges"][j],
                                 bucket_high=t["bucket_edges"][j + 1], value=t["normalized_error"][i][j],
                                 count=t["count"][i][j]))
    return rows


def write_csv(res: dict, path: str | Path) -> Path:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["metric", "cls", "bucket_low", "bucket_high", "value", "count"])
    w.writeheader()
    for r in csv_rows(res):
        v = r["value"]
        r["value"] = "" if isinstance(v, float) and math.isnan(v) else (repr(v) if isinstance(v, float) else v)
        w.writerow(r)
    return write_text(Path(path), buf.getvalue())
