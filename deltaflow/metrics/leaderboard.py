"""Argoverse 2 scene-flow leaderboard archives: writers and a validator to run before uploading.

- **v2** (2024 challenge, bucket-normalized EPE; SceneFlowZoo's bundler, BucketedSceneFlowEval's
  server checks): ``metadata.json`` = ``{"Is Supervised?": bool}``; per log a folder with one
  feather file per 5th sweep, named by the sweep's position in the log, ``0000000000.feather``,
  ``0000000005.feather``… (``ceil(num_flow_sweeps / 5)`` files, positions 0, 5, 10…). Each file has
  one row per point of the sweep (all points, ground included: the server applies its own masks)
  and the columns ``is_valid`` (bool) and ``flow_tx_m, flow_ty_m, flow_tz_m`` (float16) holding
  the flow WITHOUT ego motion, in the ego frame of that sweep, metres per frame.
- **v3** (sceneflow.argoverse.org, April 2026; OpenSceneFlow's ``zip_res(..., leaderboard_version=3)`` and
  ``write_output_file(..., leaderboard_version=3)``): no metadata file; per log ``<timestamp_ns>.feather``
  for every eval sweep (the sweeps the reference's test index holds: those with the official eval mask,
  else every 5th), named by the sweep's own timestamp; one row per point of the sweep (all points) and
  exactly the columns ``flow_tx_m, flow_ty_m, flow_tz_m`` (float16), the flow WITHOUT ego motion, as in v2.
- **v1** (2023 challenge, three-way EPE; av2 ``make_submission_archive``): per log,
  ``<timestamp_ns>.feather`` for every sweep of the official mask archive, one row per MASKED
  point, exactly the columns ``flow_tx_m, flow_ty_m, flow_tz_m`` (float16, flow INCLUDING ego
  motion) and ``is_dynamic`` (bool).

Archives are written to a hidden temp file and renamed into place on success, so a failed run
never leaves a half-written zip that looks complete.
"""
from __future__ import annotations

import io
import json
import math
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from deltaflow.atomic_write import OutputError, commit, describe_os_error, discard, prepare_parent, temp_path_for

FLOW_COLUMNS = ("flow_tx_m", "flow_ty_m", "flow_tz_m")
V2_EVERY = 5
V2_METADATA = "metadata.json"
V2_SUPERVISED_KEY = "Is Supervised?"
V2_COLUMNS = ("is_valid",) + FLOW_COLUMNS
V1_COLUMNS = FLOW_COLUMNS + ("is_dynamic",)
V3_COLUMNS = FLOW_COLUMNS
_V2_NAME = re.compile(r"^([^/]+)/(\d{10})\.feather$")
_V1_NAME = re.compile(r"^([^/]+)/(\d+)\.feather$")


def _feather_bytes(columns: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    feather.write_feather(pa.table(columns), buf)
    return buf.getvalue()


def _flow_columns(flow: np.ndarray, what: str) -> dict[str, np.ndarray]:
    flow = np.asarray(flow)
    if flow.ndim != 2 or flow.shape[1] != 3:
        raise ValueError(f"{what}: flow must have shape (N, 3), got {flow.shape}")
    if not np.isfinite(flow).all():
        raise ValueError(f"{what}: flow has NaN/Inf values")
    f16 = flow.astype(np.float16)
    if not np.isfinite(f16).all():
        raise ValueError(f"{what}: flow exceeds the float16 range (|flow| > 65504 m)")
    return {name: np.ascontiguousarray(f16[:, i]) for i, name in enumerate(FLOW_COLUMNS)}


class _ZipWriter:
    """A zip written to a hidden temporary (deltaflow/atomic_write.py) and renamed onto ``path`` by ``close()``."""

    def __init__(self, path: str | Path):
        self.path = prepare_parent(path)
        self.tmp = temp_path_for(self.path)
        try:
            self._zip = zipfile.ZipFile(self.tmp, "w", zipfile.ZIP_DEFLATED)
        except OSError as err:
            raise OutputError(describe_os_error(err, self.path)) from None
        self.names: set[str] = set()

    def _write(self, name: str, data: bytes) -> None:
        if name in self.names:
            raise ValueError(f"{self.path}: {name} written twice")
        try:
            self._zip.writestr(name, data)
        except OSError as err:
            raise OutputError(describe_os_error(err, self.path)) from None
        self.names.add(name)

    def close(self) -> Path:
        try:
            self._zip.close()
        except OSError as err:
            discard(self.tmp)
            raise OutputError(describe_os_error(err, self.path)) from None
        return commit(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._zip.close()
        finally:
            discard(self.tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class SubmissionV2Writer(_ZipWriter):
    """AV2 2024 archive. ``add(log_id, position, flow_ego_removed, is_valid=None)`` per 5th sweep."""

    def __init__(self, path: str | Path, is_supervised: bool):
        super().__init__(path)
        self._write(V2_METADATA, json.dumps({V2_SUPERVISED_KEY: bool(is_supervised)}, indent=4).encode())

    def add(self, log_id: str, position: int, flow_ego_removed: np.ndarray, is_valid: np.ndarray | None = None) -> None:
        what = f"{log_id} sweep {position}"
        if position < 0 or position % V2_EVERY:
            raise ValueError(f"{what}: the v2 archive holds only every {V2_EVERY}th sweep (positions 0, 5, 10…)")
        cols = _flow_columns(flow_ego_removed, what)
        n = len(cols[FLOW_COLUMNS[0]])
        valid = np.ones(n, dtype=bool) if is_valid is None else np.asarray(is_valid, dtype=bool)
        if valid.shape != (n,):
            raise ValueError(f"{what}: is_valid must have shape ({n},), got {valid.shape}")
        self._write(f"{log_id}/{position:010d}.feather", _feather_bytes({"is_valid": valid, **cols}))


class SubmissionV1Writer(_ZipWriter):
    """AV2 2023 archive. ``add(log_id, timestamp_ns, flow_total_masked, is_dynamic)`` per eval sweep."""

    def add(self, log_id: str, timestamp_ns: int, flow_total: np.ndarray, is_dynamic: np.ndarray) -> None:
        what = f"{log_id}/{timestamp_ns}"
        cols = _flow_columns(flow_total, what)
        dyn = np.asarray(is_dynamic)
        n = len(cols[FLOW_COLUMNS[0]])
        if dyn.shape != (n,) or dyn.dtype != bool:
            raise ValueError(f"{what}: is_dynamic must be a bool array of shape ({n},), got {dyn.dtype} {dyn.shape}")
        self._write(f"{log_id}/{int(timestamp_ns)}.feather", _feather_bytes({**cols, "is_dynamic": dyn}))


class SubmissionV3Writer(_ZipWriter):
    """Leaderboard v3 archive. ``add(log_id, timestamp_ns, flow_ego_removed)`` per eval sweep, all points."""

    def add(self, log_id: str, timestamp_ns: int, flow_ego_removed: np.ndarray) -> None:
        what = f"{log_id}/{timestamp_ns}"
        self._write(f"{log_id}/{int(timestamp_ns)}.feather", _feather_bytes(_flow_columns(flow_ego_removed, what)))


# ----------------------------------------------------------------------------- validation

@dataclass
class ValidationReport:
    path: Path
    version: str
    num_logs: int
    num_files: int
    num_rows: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems

    def raise_if_invalid(self) -> None:
        if self.problems:
            shown = "\n  ".join(self.problems[:20])
            more = f"\n  … and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
            raise ValueError(f"{self.path}: invalid {self.version} submission ({len(self.problems)} problems):\n  {shown}{more}")


def validate_submission(path: str | Path, version: str,
                        expected: dict[str, dict[int, int]] | None = None) -> ValidationReport:
    """Check an archive before upload.

    ``expected``: per log id, ``{key: number of rows}``. For v2 the keys are the positions of ALL
    sweeps with flow in the log (0 … n−1; the archive must hold every 5th of them) and the rows are
    the sweeps' point counts; for v1 the keys are the eval timestamps and the rows the number of
    masked points; for v3 the eval timestamps and the sweeps' point counts. Without ``expected`` only
    names, columns, dtypes and v2 file spacing are checked.
    """
    path = Path(path)
    if version not in ("v1", "v2", "v3"):
        raise ValueError(f"version must be 'v1', 'v2' or 'v3', got {version!r}")
    problems: list[str] = []
    files: dict[str, dict[int, int]] = {}
    num_rows = 0
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, FileNotFoundError, IsADirectoryError) as err:
        return ValidationReport(path, version, 0, 0, 0, [f"not a readable zip archive: {err}"])
    with zf:
        names = [n for n in zf.namelist() if not n.endswith("/")]
        if version == "v2":
            if V2_METADATA not in names:
                problems.append(f"{V2_METADATA} is missing")
            else:
                try:
                    meta = json.loads(zf.read(V2_METADATA))
                    if not isinstance(meta, dict) or not isinstance(meta.get(V2_SUPERVISED_KEY), bool):
                        problems.append(f'{V2_METADATA} must be an object with a boolean "{V2_SUPERVISED_KEY}"')
                except (json.JSONDecodeError, UnicodeDecodeError) as err:
                    problems.append(f"{V2_METADATA} is not JSON: {err}")
                except (zipfile.BadZipFile, zlib.error, EOFError) as err:   # a corrupt member
                    problems.append(f"{V2_METADATA}: unreadable ({err})")
        elif version == "v3" and V2_METADATA in names:
            problems.append(f"{V2_METADATA}: a v3 archive has no metadata file (that is v2's)")
        pattern, columns = {"v1": (_V1_NAME, V1_COLUMNS), "v2": (_V2_NAME, V2_COLUMNS), "v3": (_V1_NAME, V3_COLUMNS)}[version]
        for name in names:
            if name == V2_METADATA and version != "v1":   # checked (v2) or reported (v3) above
                continue
            m = pattern.match(name)
            if m is None:
                want = "<log_id>/<10-digit position>.feather" if version == "v2" else "<log_id>/<timestamp_ns>.feather"
                problems.append(f"{name}: unexpected file name (want {want})")
                continue
            log_id, key = m.group(1), int(m.group(2))
            if version == "v2" and key % V2_EVERY:
                problems.append(f"{name}: position {key} is not a multiple of {V2_EVERY}")
            try:
                table = feather.read_table(io.BytesIO(zf.read(name)))
            except Exception as err:  # noqa: BLE001 - any unreadable file is a problem to report
                problems.append(f"{name}: not a readable feather file: {err}")
                continue
            problems.extend(_check_columns(name, table, columns))
            files.setdefault(log_id, {})[key] = table.num_rows
            num_rows += table.num_rows
    if expected is not None:
        problems.extend(_check_expected(files, expected, version))
    return ValidationReport(path, version, len(files), sum(len(v) for v in files.values()), num_rows, problems)


def _check_columns(name: str, table: pa.Table, columns: tuple[str, ...]) -> list[str]:
    out = []
    have = table.schema.names
    missing = [c for c in columns if c not in have]
    extra = [c for c in have if c not in columns]
    if missing:
        out.append(f"{name}: missing column(s) {', '.join(missing)}")
    if extra:
        out.append(f"{name}: extra column(s) {', '.join(extra)}")
    for c in columns:
        if c not in have:
            continue
        want = pa.bool_() if c in ("is_valid", "is_dynamic") else pa.float16()
        got = table.schema.field(c).type
        if got != want:
            out.append(f"{name}: column {c} is {got}, must be {want}")
    return out


def _check_expected(files: dict[str, dict[int, int]], expected: dict[str, dict[int, int]], version: str) -> list[str]:
    out = []
    for log_id in sorted(set(files) - set(expected)):
        out.append(f"{log_id}: log not expected in this split")
    for log_id in sorted(expected):
        got = files.get(log_id, {})
        if not got:
            out.append(f"{log_id}: log missing from the archive")
            continue
        want_rows = expected[log_id]
        if version == "v2":
            n_flow = len(want_rows)
            keys = sorted(want_rows)
            if keys != list(range(n_flow)):
                raise ValueError(f"{log_id}: expected v2 positions must be 0..{n_flow - 1}")
            want_keys = list(range(0, n_flow, V2_EVERY))
            if len(got) != math.ceil(n_flow / V2_EVERY):
                out.append(f"{log_id}: {len(got)} files, expected {math.ceil(n_flow / V2_EVERY)} "
                           f"(every {V2_EVERY}th of {n_flow} sweeps with flow)")
        else:
            want_keys = sorted(want_rows)
        for k in want_keys:
            if k not in got:
                out.append(f"{log_id}/{_file_name(k, version)} missing")
            elif got[k] != want_rows[k]:
                out.append(f"{log_id}/{_file_name(k, version)}: {got[k]} rows, expected {want_rows[k]}")
        for k in sorted(set(got) - set(want_keys)):
            out.append(f"{log_id}/{_file_name(k, version)}: not an expected sweep")
    return out


def _file_name(key: int, version: str) -> str:
    return f"{key:010d}.feather" if version == "v2" else f"{key}.feather"
