"""Leaderboard v3 archives (``deltaflow submit --format v3``): the layout OpenSceneFlow's
``write_output_file(..., leaderboard_version=3)`` + ``zip_res(..., leaderboard_version=3)`` write, built here
by hand from that definition and compared with ours."""
from __future__ import annotations

import io
import zipfile

import numpy as np
import pandas as pd
import pyarrow.feather as feather
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.metrics.leaderboard import validate_submission

from .logs import EVAL_POSITIONS, LOG_ID
from .test_cli_eval import log_dir  # noqa: F401 - fixture


def _reference_archive(path, frames, positions):
    """The reference's v3 steps: per test sweep a pandas DataFrame of the three float16 columns of the flow
    minus the pose flow over all points, written by ``to_feather`` as ``<log>/<timestamp>.feather``; the zip
    holds those files under their own names and nothing else."""
    with zipfile.ZipFile(path, "w") as zf:
        for i in positions:
            f = frames[i]
            T, p = f[schema.EGO_MOTION], f[schema.LIDAR].astype(np.float64)
            residual = f["pred"].astype(np.float64) - (p @ T[:3, :3].T + T[:3, 3] - p)
            df = pd.DataFrame({"flow_tx_m": residual[:, 0].astype(np.float16),
                               "flow_ty_m": residual[:, 1].astype(np.float16),
                               "flow_tz_m": residual[:, 2].astype(np.float16)})
            buf = io.BytesIO()
            df.to_feather(buf)
            zf.writestr(f"{LOG_ID}/{1000 + 100 * i}.feather", buf.getvalue())


def test_v3_archive_matches_the_reference_layout(log_dir, tmp_path, capsys):
    data, frames = log_dir
    ours, theirs = tmp_path / "ours.zip", tmp_path / "theirs.zip"
    assert main(["submit", str(data), "--predictions", "pred", "--format", "v3", "-o", str(ours)]) == 0
    assert "validated (v3)" in capsys.readouterr().out
    _reference_archive(theirs, frames, EVAL_POSITIONS)
    with zipfile.ZipFile(ours) as a, zipfile.ZipFile(theirs) as b:
        assert sorted(a.namelist()) == sorted(b.namelist()) == [f"{LOG_ID}/1000.feather", f"{LOG_ID}/1500.feather"]
        for name in b.namelist():
            ta, tb = (feather.read_table(io.BytesIO(z.read(name))) for z in (a, b))
            assert ta.schema.names == tb.schema.names == ["flow_tx_m", "flow_ty_m", "flow_tz_m"]
            assert ta.num_rows == tb.num_rows == len(frames[int(name.split("/")[1][:4]) // 100 - 10][schema.LIDAR])
            for c in tb.schema.names:
                assert ta.column(c).type == tb.column(c).type
                np.testing.assert_array_equal(ta.column(c).to_numpy(), tb.column(c).to_numpy())
    # the hand-built archive passes our check, against the logs too
    assert main(["validate-submission", str(theirs), "--format", "v3", str(data)]) == 0


def test_v3_check_names_what_is_wrong(log_dir, tmp_path, capsys):
    data, frames = log_dir
    # a v2 archive is not a v3 one, and the check says which format it looks like
    v2 = tmp_path / "v2.zip"
    assert main(["submit", str(data), "--predictions", "pred", "--format", "v2", "-o", str(v2), "--supervised"]) == 0
    capsys.readouterr()
    assert main(["validate-submission", str(v2), "--format", "v3", str(data)]) == 1
    err = capsys.readouterr()
    text = err.out + err.err
    assert "a v3 archive has no metadata file" in text and "extra column(s) is_valid" in text
    assert "looks like a v2 archive" in text
    # a sweep missing, and one with too few rows
    bad = tmp_path / "bad.zip"
    _reference_archive(bad, {0: {**frames[0], "pred": frames[0]["pred"][:10], schema.LIDAR: frames[0][schema.LIDAR][:10]}},
                       [0])
    problems = "\n".join(validate_submission(bad, "v3", {LOG_ID: {1000: len(frames[0][schema.LIDAR]),
                                                                  1500: 7}}).problems)
    assert f"{LOG_ID}/1000.feather: 10 rows, expected {len(frames[0][schema.LIDAR])}" in problems
    assert f"{LOG_ID}/1500.feather missing" in problems


def test_v3_unknown_version_is_refused(tmp_path):
    with pytest.raises(ValueError, match="'v1', 'v2' or 'v3'"):
        validate_submission(tmp_path / "x.zip", "v4")
