"""``deltaflow eval``/``submit``/``validate-submission`` on a small HDF5 log written here, checked against
the official evaluators."""
from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pyarrow.feather as feather
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.metrics.leaderboard import SubmissionV2Writer, validate_submission

from .logs import EVAL_POSITIONS, LOG_ID, NUM_SWEEPS, write_log
from .official import av2_threeway, bucketed_official


@pytest.fixture()
def log_dir(tmp_path):
    d = tmp_path / "data"
    d.mkdir()
    frames = write_log(d / f"{LOG_ID}.h5", np.random.default_rng(0))
    return d, frames


def _official_frames(frames, positions):
    return [dict(points=frames[i][schema.LIDAR], pred_flow=frames[i]["pred"], gt_flow=frames[i][schema.FLOW],
                 ego_motion=frames[i][schema.EGO_MOTION], category=frames[i][schema.FLOW_CATEGORY],
                 is_valid=frames[i][schema.FLOW_IS_VALID], mask=frames[i][schema.EVAL_MASK]) for i in positions]


def test_eval_stored_predictions_matches_official(log_dir, tmp_path, capsys):
    data, frames = log_dir
    out = tmp_path / "out"
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Bucket-normalized EPE" in printed and "Three-way EPE" in printed and "Per speed bucket" in printed
    assert "Range-wise EPE (SSF" in printed
    res = json.loads((out / "eval.json").read_text())
    assert res["num_frames"] == len(EVAL_POSITIONS) and res["mask_kinds"] == ["eval_mask"]

    official = _official_frames(frames, EVAL_POSITIONS)
    av2 = av2_threeway(official)
    assert res["threeway"]["mean"] == pytest.approx(av2["EPE 3-Way Average"], abs=1e-6)
    assert res["threeway"]["FD"] == pytest.approx(av2["EPE/Foreground/Dynamic"], abs=1e-6)
    per_class, (mean_static, _) = bucketed_official(official, tmp_path / "bucketed")
    for cls in ("CAR", "PEDESTRIAN", "WHEELED_VRU", "OTHER_VEHICLES"):
        static, dynamic = per_class[cls]
        for ours, theirs in ((res["bucketed"]["dynamic"][cls], dynamic), (res["bucketed"]["static"][cls], static)):
            assert (ours is None and np.isnan(theirs)) or ours == pytest.approx(theirs, abs=1e-6), cls
    assert res["bucketed"]["static"]["mean"] == pytest.approx(mean_static, abs=1e-6)

    csv_text = (out / "eval.csv").read_text().splitlines()
    assert csv_text[0] == "metric,cls,bucket_low,bucket_high,value,count"
    assert any(line.startswith("threeway,mean,") for line in csv_text)
    assert any(line.startswith("bucket_normalized_error,CAR,") for line in csv_text)


def test_eval_resumes_from_saved_state(log_dir, tmp_path, capsys):
    data, _ = log_dir
    out = tmp_path / "out"
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow"]) == 0
    first = json.loads((out / "eval.json").read_text())
    capsys.readouterr()
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow"]) == 0
    assert f"resuming: {NUM_SWEEPS - 1} frames already scored" in capsys.readouterr().err
    again = json.loads((out / "eval.json").read_text())
    assert again["threeway"] == first["threeway"] and again["num_frames"] == NUM_SWEEPS - 1
    # Other options do not silently mix with the saved sums.
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow",
                 "--protocol", "reference"]) == 1
    assert "saved evaluation state has other settings" in capsys.readouterr().err


def test_eval_missing_prediction_dataset_names_file_and_frame(log_dir, capsys):
    data, _ = log_dir
    assert main(["eval", str(data), "--predictions", "nope"]) == 1
    err = capsys.readouterr().err
    assert f"{LOG_ID}.h5 frame 1000: no prediction dataset 'nope'" in err


def test_write_v2_submission_and_validate(log_dir, tmp_path, capsys):
    data, frames = log_dir
    archive = tmp_path / "sub_v2.zip"
    assert main(["submit", str(data), "--predictions", "pred", "--format", "v2",
                 "-o", str(archive), "--supervised"]) == 0
    assert "validated (v2)" in capsys.readouterr().out
    with zipfile.ZipFile(archive) as zf:
        names = sorted(zf.namelist())
        assert names == [f"{LOG_ID}/0000000000.feather", f"{LOG_ID}/0000000005.feather", "metadata.json"]
        assert json.loads(zf.read("metadata.json")) == {"Is Supervised?": True}
        table = feather.read_table(io.BytesIO(zf.read(f"{LOG_ID}/0000000005.feather")))
    f = frames[5]
    T, p = f[schema.EGO_MOTION], f[schema.LIDAR].astype(np.float64)
    want = (f["pred"].astype(np.float64) - (p @ T[:3, :3].T + T[:3, 3] - p)).astype(np.float16)
    assert table.num_rows == len(p)
    assert table.column("flow_ty_m").to_numpy().dtype == np.float16
    np.testing.assert_array_equal(table.column("flow_ty_m").to_numpy(), want[:, 1])
    assert table.column("is_valid").to_numpy(zero_copy_only=False).all()
    assert main(["validate-submission", str(archive), "--format", "v2", str(data)]) == 0


def test_write_v1_submission(log_dir, tmp_path, capsys):
    data, frames = log_dir
    archive = tmp_path / "sub_v1.zip"
    assert main(["submit", str(data), "--predictions", "pred", "--format", "v1",
                 "-o", str(archive)]) == 0
    with zipfile.ZipFile(archive) as zf:
        assert sorted(zf.namelist()) == [f"{LOG_ID}/1000.feather", f"{LOG_ID}/1500.feather"]
        table = feather.read_table(io.BytesIO(zf.read(f"{LOG_ID}/1500.feather")))
    assert table.schema.names == ["flow_tx_m", "flow_ty_m", "flow_tz_m", "is_dynamic"]
    m = frames[5][schema.EVAL_MASK]
    assert table.num_rows == m.sum()
    np.testing.assert_array_equal(table.column("flow_tx_m").to_numpy(), frames[5]["pred"][m, 0].astype(np.float16))


def test_validator_reports_bad_archives(tmp_path):
    bad = tmp_path / "bad.zip"
    with SubmissionV2Writer(bad, is_supervised=False) as w:
        w.add(LOG_ID, 0, np.zeros((10, 3)))
        w.add(LOG_ID, 10, np.zeros((4, 3)))
    expected = {LOG_ID: {i: 10 for i in range(12)}, "log-b": {0: 3}}
    report = validate_submission(bad, "v2", expected)
    text = "\n".join(report.problems)
    assert f"{LOG_ID}/0000000005.feather missing" in text
    assert f"{LOG_ID}/0000000010.feather: 4 rows, expected 10" in text
    assert "log-b: log missing from the archive" in text
    with pytest.raises(ValueError, match="invalid v2 submission"):
        report.raise_if_invalid()

    wrong = tmp_path / "wrong.zip"
    buf = io.BytesIO()
    import pyarrow as pa
    feather.write_feather(pa.table({"flow_tx_m": np.zeros(3, np.float32), "flow_ty_m": np.zeros(3, np.float16),
                                    "flow_tz_m": np.zeros(3, np.float16), "extra": np.zeros(3)}), buf)
    with zipfile.ZipFile(wrong, "w") as zf:
        zf.writestr(f"{LOG_ID}/5.feather", buf.getvalue())
    problems = validate_submission(wrong, "v2").problems
    assert "metadata.json is missing" in problems
    assert any("unexpected file name" in p for p in problems)
    v1 = validate_submission(wrong, "v1").problems
    assert any("missing column(s) is_dynamic" in p for p in v1)
    assert any("extra column(s) extra" in p for p in v1)
    assert any("column flow_tx_m is float, must be halffloat" in p for p in v1)


def test_writer_rejects_non_fifth_sweeps_and_leaves_no_partial_archive(tmp_path):
    path = tmp_path / "x.zip"
    with pytest.raises(ValueError, match="every 5th sweep"):
        with SubmissionV2Writer(path, is_supervised=True) as w:
            w.add(LOG_ID, 0, np.zeros((2, 3)))
            w.add(LOG_ID, 3, np.zeros((2, 3)))
    assert not path.exists() and not list(tmp_path.glob(".x.zip.tmp-*"))


class _RecordingModel:
    """Stands in for ``deltaflow.load(...)`` (``predict`` and ``num_frames``): records what it is given,
    predicts ego-motion flow."""

    num_frames = 4

    def __init__(self):
        self.calls = []

    def predict(self, frames, poses, ground_masks=None):
        self.calls.append(([len(f) for f in frames], [p[0, 3] for p in poses], ground_masks is not None))
        T = np.linalg.inv(poses[-1]) @ poses[-2]
        p = frames[-2].astype(np.float64)
        return (p @ T[:3, :3].T + T[:3, 3] - p).astype(np.float32)


def test_model_predictions_get_clamped_history_oldest_to_newest(log_dir):
    from deltaflow.data.index import build_index
    from deltaflow.metrics import SceneFlowEvaluator
    from deltaflow.metrics.runner import iter_frames, select_entries

    data, frames = log_dir
    index = build_index(data)
    model = _RecordingModel()
    entries = select_entries(index, "flow")[:3]
    ev = SceneFlowEvaluator()
    for f in iter_frames(index, entries, model=model, mask_mode="all"):
        ev.add_frame(f.points, f.pred_flow_total, f.gt_flow, f.ego_motion, f.category, f.is_valid, f.mask)
    n = [len(frames[i][schema.LIDAR]) for i in range(4)]
    # Sample of position 1 with 4 frames: positions 0, 0, 1, 2 (history clamped at the log start).
    assert model.calls[1] == ([n[0], n[0], n[1], n[2]], [100.0, 100.0, 101.0, 102.0], True)
    assert model.calls[0][0] == [n[0], n[0], n[0], n[1]]
    # Ego-motion flow from the poses: every dynamic bucket scores 1 (the zero-residual rule).
    assert ev.compute()["bucketed"]["dynamic"]["mean"] == pytest.approx(1.0, abs=1e-5)


def test_add_batch_scores_each_sample_of_a_collated_batch(log_dir):
    import torch

    from deltaflow.data.batch import FlowPrediction
    from deltaflow.data.dataset import SceneFlowDataset, collate
    from deltaflow.metrics import SceneFlowEvaluator

    data, frames = log_dir
    ds = SceneFlowDataset(data, num_frames=3, index="eval")
    batch = collate([ds[i] for i in range(len(ds))])
    ego_only = []
    for b in range(batch.frames.batch_size):
        s = slice(int(batch.frames.offsets[-2][b]), int(batch.frames.offsets[-2][b + 1]))
        T = np.linalg.inv(batch.frames.poses[b, -1].numpy()) @ batch.frames.poses[b, -2].numpy()
        p = batch.frames.points[-2][s].numpy().astype(np.float64)
        ego_only.append(p @ T[:3, :3].T + T[:3, 3] - p)
    flow = torch.from_numpy(np.concatenate(ego_only)).float()
    pred = FlowPrediction(flow_total=flow, flow_ego=flow, flow_residual=torch.zeros_like(flow),
                          offsets=batch.frames.offsets[-2], in_range=torch.ones(len(flow), dtype=torch.bool),
                          num_delta_voxels=0)
    ev = SceneFlowEvaluator()
    ev.add_batch(pred, batch)
    res = ev.compute()
    assert res["num_frames"] == len(EVAL_POSITIONS)
    assert res["bucketed"]["dynamic"]["mean"] == pytest.approx(1.0, abs=1e-5)
    official = av2_threeway([dict(f, pred_flow=e.astype(np.float32))
                             for f, e in zip(_official_frames(frames, EVAL_POSITIONS), ego_only)])
    assert res["threeway"]["mean"] == pytest.approx(official["EPE 3-Way Average"], abs=1e-6)


def test_bad_frame_mid_run_keeps_progress_and_the_rerun_resumes(log_dir, tmp_path, capsys):
    from deltaflow.data.h5io import add_datasets

    data, frames = log_dir
    path = data / f"{LOG_ID}.h5"
    broken = frames[3]["pred"].copy()
    broken[7] = np.nan
    add_datasets(path, {1300: {"pred": broken}}, overwrite=True)
    out = tmp_path / "out"
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow"]) == 1
    assert f"{LOG_ID}/1300: pred_flow has 1 NaN/Inf rows among the points to score (first at point 7)" \
        in capsys.readouterr().err
    assert not (out / "eval.json").exists()
    add_datasets(path, {1300: {"pred": frames[3]["pred"]}}, overwrite=True)
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow"]) == 0
    assert "resuming: 3 frames already scored" in capsys.readouterr().err
    resumed = json.loads((out / "eval.json").read_text())
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(out), "--index", "flow",
                 "--restart", "--name", "fresh"]) == 0
    fresh = json.loads((out / "fresh.json").read_text())
    assert resumed["num_frames"] == fresh["num_frames"] == NUM_SWEEPS - 1
    assert resumed["threeway"] == pytest.approx(fresh["threeway"])
