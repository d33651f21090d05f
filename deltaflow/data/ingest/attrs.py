"""Typed file attributes of a log, and the options of the sources without labels (a pydantic model, stored
as JSON in ``gt_options``: a rerun with other options is not taken for a finished file)."""
from __future__ import annotations

from typing import Any

from pydantic import ConfigDict

from deltaflow.config import StrictModel
from deltaflow.data import schema


class FitGroundOptions(StrictModel):
    """``gt_options`` of the folder, bag and recording readers: the ground fit asked for (the method used
    per frame is the file's ``ground_method``) and, for recordings, whether scans were deskewed."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ground: str
    ground_threshold_m: float
    deskew: bool | None = None

    def model_dump_json(self, **kw) -> str:   # deskew only where it applies
        return super().model_dump_json(exclude_none=True, **kw)


class LogAttrs(StrictModel):
    """What a source says about its log; the writer adds what it measures (segments, poses check, ground
    method, measured frame rate). Written as the file's HDF5 attributes (names in :mod:`deltaflow.data.schema`)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    source: str
    gt_options: str                         # JSON of the source's options model
    source_num_sweeps: int
    frame_rate_hz: float | None = None      # None: measured (1 / the median interval)
    record_interval: bool = True            # write measured_frame_interval_s
    pose_source: str | None = None
    has_eval_mask: bool | None = None
    extra: dict[str, Any] = {}              # source-specific attributes (split, timestamp unit, version…)

    def to_h5(self, interval_s: float | None) -> dict[str, Any]:
        rate = self.frame_rate_hz if self.frame_rate_hz is not None else (1.0 / interval_s if interval_s else 10.0)
        out = {schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego", schema.ATTR_UNITS: "m",
               schema.ATTR_FRAME_RATE: float(rate), schema.ATTR_SOURCE: self.source,
               schema.ATTR_GT_OPTIONS: self.gt_options, schema.ATTR_SOURCE_NUM_SWEEPS: self.source_num_sweeps}
        if self.record_interval:
            out[schema.ATTR_MEASURED_INTERVAL_S] = float(interval_s or 0.0)
        if self.has_eval_mask is not None:
            out[schema.ATTR_HAS_EVAL_MASK] = bool(self.has_eval_mask)
        if self.pose_source is not None:
            out[schema.ATTR_POSE_SOURCE] = self.pose_source
        out.update(self.extra)
        return out
