"""Hand-computed values, protocol variants, conventions and bad input of SceneFlowEvaluator."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deltaflow.categories import CATEGORY_TO_INDEX, META_CLASS_MEMBERS, META_CLASSES, meta_class_lookup
from deltaflow.metrics import SceneFlowEvaluator

CAR = CATEGORY_TO_INDEX["REGULAR_VEHICLE"]
PED = CATEGORY_TO_INDEX["PEDESTRIAN"]
BOLLARD = CATEGORY_TO_INDEX["BOLLARD"]


def _shift(dx: float) -> np.ndarray:
    """ego(t+1)_SE3_ego(t) of an ego that drives dx metres forward: points move by −dx."""
    T = np.eye(4)
    T[0, 3] = -dx
    return T


def _frame(points, residual_gt, residual_pred, category, T=None, valid=None, mask=None):
    points = np.asarray(points, dtype=np.float32)
    T = np.eye(4) if T is None else T
    ego = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3] - points
    n = len(points)
    return dict(points=points, pred_flow=ego + np.asarray(residual_pred, float), gt_flow=ego + np.asarray(residual_gt, float),
                ego_motion=T, category=np.asarray(category, dtype=np.uint8),
                is_valid=np.ones(n, bool) if valid is None else np.asarray(valid),
                mask=mask)


def _run(frames, **kwargs):
    ev = SceneFlowEvaluator(**kwargs)
    for f in frames:
        ev.add_frame(**f)
    return ev.compute()


def _mixed_scene(rng, n=400, T=None):
    """Background static; cars and pedestrians, 3 in 4 moving 0.1–1.5 m/frame; all within 30 m."""
    points = rng.uniform(-30, 30, size=(n, 3))
    category = rng.choice([0, CAR, PED], size=n)
    v = np.zeros((n, 3))
    moving = (category != 0) & (rng.uniform(size=n) < 0.75)
    v[moving, 0] = rng.uniform(0.1, 1.5, moving.sum())
    return points, v, category


def test_perfect_prediction_scores_zero():
    rng = np.random.default_rng(0)
    points, v, cat = _mixed_scene(rng)
    res = _run([_frame(points, v, v, cat, T=_shift(1.0))])
    assert res["threeway"] == {"FD": 0.0, "FS": 0.0, "BS": 0.0, "mean": 0.0, "IoU": 1.0}
    assert res["bucketed"]["dynamic"] == {"CAR": 0.0, "OTHER_VEHICLES": res["bucketed"]["dynamic"]["OTHER_VEHICLES"],
                                          "PEDESTRIAN": 0.0, "WHEELED_VRU": res["bucketed"]["dynamic"]["WHEELED_VRU"],
                                          "mean": 0.0}
    assert math.isnan(res["bucketed"]["dynamic"]["OTHER_VEHICLES"])   # no such points: NaN, not 0
    assert res["bucketed"]["static"]["BACKGROUND"] == 0.0 and res["bucketed"]["static"]["mean"] == 0.0


def test_ego_only_prediction_scores_mean_dynamic_one():
    """Zero residual: each dynamic bucket's EPE equals its mean speed, so every ratio is exactly 1."""
    rng = np.random.default_rng(1)
    points, v, cat = _mixed_scene(rng)
    res = _run([_frame(points, v, np.zeros_like(v), cat, T=_shift(0.7))])
    b = res["bucketed"]
    assert b["dynamic"]["CAR"] == pytest.approx(1.0, abs=1e-12)
    assert b["dynamic"]["PEDESTRIAN"] == pytest.approx(1.0, abs=1e-12)
    assert b["dynamic"]["mean"] == pytest.approx(1.0, abs=1e-12)
    assert math.isnan(b["dynamic"]["OTHER_VEHICLES"]) and math.isnan(b["dynamic"]["WHEELED_VRU"])
    # Foreground-dynamic EPE = mean GT residual speed of the moving points (all dynamic: ≥ 0.1 m).
    assert res["threeway"]["FD"] == pytest.approx(v[v[:, 0] > 0, 0].mean(), abs=1e-6)
    assert res["threeway"]["FS"] == 0.0 and res["threeway"]["BS"] == 0.0


def test_constant_offset_gives_its_norm_in_every_group():
    rng = np.random.default_rng(2)
    points = rng.uniform(-40, 40, size=(300, 3))
    cat = rng.choice([0, CAR], size=300)
    v = np.zeros((300, 3))
    v[:100, 1] = 0.5                      # foreground dynamic when a car, else background dynamic
    cat[:100] = CAR
    offset = np.array([0.03, -0.04, 0.12])
    res = _run([_frame(points, v, v + offset, cat, T=_shift(0.4))])
    norm = float(np.linalg.norm(offset))  # 0.13
    for key in ("FD", "FS", "BS", "mean"):
        assert res["threeway"][key] == pytest.approx(norm, abs=1e-6), key


def test_official_is_count_weighted_reference_is_per_frame():
    """Frame A: one FD point with EPE 1. Frame B: three FD points with EPE 0 and no FS/BS point.
    Official FD = 1/4; the reference's local evaluator averages frames: (1 + 0)/2, and counts the
    empty FS/BS subsets of frame B as 0."""
    a = _frame([[1, 0, 0], [2, 0, 0]], [[0.5, 0, 0], [0, 0, 0]], [[1.5, 0, 0], [0.2, 0, 0]], [CAR, 0])
    b = _frame([[1, 1, 0], [2, 1, 0], [3, 1, 0]], [[0.5, 0, 0]] * 3, [[0.5, 0, 0]] * 3, [CAR] * 3)
    off = _run([a, b])["threeway"]
    assert off["FD"] == pytest.approx(0.25)
    assert off["BS"] == pytest.approx(0.2)
    ref = _run([a, b], protocol="reference")["threeway"]
    assert ref["FD"] == pytest.approx(0.5, abs=1e-7)
    assert ref["BS"] == pytest.approx(0.1, abs=1e-7)           # (0.2 + 0) / 2
    assert ref["mean"] == pytest.approx((0.5 + 0.1 + 0.0) / 3, abs=1e-7)
    assert math.isnan(off["FS"]) and math.isnan(off["mean"])   # no FS point at all: NaN officially


def test_bucketed_distance_rule_uses_linf_in_next_ego_frame():
    """Official: ‖(T·p)_xy‖_∞ < 35. A point at x = 36 with the ego driving 2 m forward is at 34 in
    the ego frame of sweep t+1 (counted); a point at (30, 30) has L∞ 30 (counted, though its L2 is
    42: the reference protocol, L2 ≤ 35 in the sweep-t frame, drops both)."""
    T = _shift(2.0)
    points = [[36, 0, 0], [30, 30, 0], [5, 0, 0]]
    res_gt = [[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]]
    res_pred = [[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]]  # the two far points are wrong, the near one right
    official = _run([_frame(points, res_gt, res_pred, [CAR] * 3, T=T)])["bucketed"]
    assert official["dynamic"]["CAR"] == pytest.approx(2 / 3)   # one bucket [1.0, 1.04): EPE (1+1+0)/3, speed 1
    reference = _run([_frame(points, res_gt, res_pred, [CAR] * 3, T=T)], protocol="reference")["bucketed"]
    assert reference["dynamic"]["CAR"] == pytest.approx(0.0)


def test_ungrouped_categories_are_foreground_in_threeway_but_dropped_from_buckets():
    points = [[1, 0, 0], [2, 0, 0]]
    res = _run([_frame(points, [[0, 0, 0], [0, 0, 0]], [[0.3, 0, 0], [0.0, 0, 0]], [BOLLARD, 0])])
    assert res["threeway"]["FS"] == pytest.approx(0.3)          # the bollard: foreground static
    assert res["bucketed"]["static"]["BACKGROUND"] == 0.0        # only the background point
    assert all(math.isnan(res["bucketed"]["static"][c]) for c in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU"))


def test_reference_protocol_puts_moving_background_in_static_bucket():
    points = [[1, 0, 0], [2, 0, 0]]
    f = _frame(points, [[0.5, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]], [0, 0])
    off = _run([f])["bucketed"]
    assert off["static"]["BACKGROUND"] == 0.0 and off["background_dynamic"] == pytest.approx(1.0)
    assert off["mean_dynamic_all_classes"] == pytest.approx(1.0) and math.isnan(off["dynamic"]["mean"])
    ref = _run([f], protocol="reference")["bucketed"]
    assert ref["static"]["BACKGROUND"] == pytest.approx(0.25) and math.isnan(ref["background_dynamic"])


def test_speed_bucket_edges():
    """Speed exactly 0.04 is dynamic (bucket [0.04, 0.08)); 2.0 and above share the open bucket."""
    points = [[1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]]
    gt = [[0.04, 0, 0], [0.039, 0, 0], [2.0, 0, 0], [7.0, 0, 0]]
    res = _run([_frame(points, gt, np.zeros((4, 3)), [CAR] * 4)])
    table = np.asarray(res["bucketed_table"]["count"])[META_CLASSES.index("CAR")]
    assert table[0] == 1 and table[1] == 1 and table[50] == 2 and table.sum() == 4


def test_ego_removed_convention_and_torch_inputs_agree():
    rng = np.random.default_rng(3)
    points, v, cat = _mixed_scene(rng)
    T = _shift(0.9)
    f = _frame(points, v, v + rng.normal(0, 0.05, v.shape), cat, T=T)
    base = _run([f])
    ego = f["points"].astype(np.float64) @ T[:3, :3].T + T[:3, 3] - f["points"]
    removed = dict(f, pred_flow=f["pred_flow"] - ego, gt_flow=f["gt_flow"] - ego)
    other = _run([removed], flow_convention="ego_removed")
    as_torch = _run([{k: (torch.as_tensor(x) if isinstance(x, np.ndarray) else x) for k, x in f.items()}])
    for res in (other, as_torch):
        for k in ("FD", "BS", "mean"):
            assert res["threeway"][k] == pytest.approx(base["threeway"][k], abs=1e-9)
        assert res["bucketed"]["dynamic"]["mean"] == pytest.approx(base["bucketed"]["dynamic"]["mean"], abs=1e-9)


def test_merge_equals_sequential():
    rng = np.random.default_rng(4)
    frames = []
    for _ in range(3):
        points, v, cat = _mixed_scene(rng)
        frames.append(_frame(points, v, 0.9 * v, cat, T=_shift(0.3)))
    whole = _run(frames)
    a, b = SceneFlowEvaluator(), SceneFlowEvaluator()
    a.add_frame(**frames[0])
    for f in frames[1:]:
        b.add_frame(**f)
    merged = a.merge(b).compute()
    assert merged["threeway"] == pytest.approx(whole["threeway"], nan_ok=True)
    assert merged["num_frames"] == 3


def test_meta_classes_match_the_bucketed_evaluator():
    """categories.META_CLASS_MEMBERS equals BucketedSceneFlowEval's BUCKETED_METACATAGORIES, and the
    categories outside them are exactly those it ignores (road signs, sign trailers, ANIMAL, DOG)."""
    meta = pytest.importorskip("bucketed_scene_flow_eval.datasets.argoverse2.av2_metacategories")
    official = {k: set(v) for k, v in meta.BUCKETED_METACATAGORIES.items()}
    official["BACKGROUND"] = {"NONE"}   # its "BACKGROUND" class is our index 0
    assert official == {k: set(v) for k, v in META_CLASS_MEMBERS.items()}
    lookup = meta_class_lookup(ungrouped=None)
    ignored = {name for name, i in CATEGORY_TO_INDEX.items() if lookup[i] < 0}
    assert ignored == set(meta.ROAD_SIGNS) | {"ANIMAL", "DOG"}


@pytest.mark.parametrize("change, message", [
    (lambda f: f.update(pred_flow=f["pred_flow"][:-1]), r"frame 0: pred_flow must have shape \(3, 3\)"),
    (lambda f: f.update(points=f["points"][:, :2]), r"frame 0: points must have shape \(N, 3\)"),
    (lambda f: f.update(category=f["category"][:2]), r"frame 0: category must have shape \(3,\)"),
    (lambda f: f["pred_flow"].__setitem__((1, 0), np.nan), r"frame 0: pred_flow has 1 NaN/Inf rows .*point 1"),
    (lambda f: f.update(gt_flow=None), r"frame 0: gt_flow is missing"),
    (lambda f: f.update(category=None), r"frame 0: category is missing"),
    (lambda f: f.update(category=np.array([0, 31, 1], np.uint8)), r"frame 0: category must be an AV2 index"),
    (lambda f: f.update(is_valid=np.ones(3, np.int64)), r"frame 0: is_valid must be boolean"),
    (lambda f: f.update(ego_motion=np.full((4, 4), 2.0)), r"frame 0: ego_motion: pose is not a rigid"),
])
def test_bad_input_names_the_frame_and_field(change, message):
    f = _frame([[1, 0, 0], [2, 0, 0], [3, 0, 0]], np.zeros((3, 3)), np.zeros((3, 3)), [0, CAR, PED])
    change(f)
    ev = SceneFlowEvaluator()
    with pytest.raises(ValueError, match=message):
        ev.add_frame(**f)
    assert ev.num_frames == 0


def test_nan_prediction_outside_the_mask_is_ignored_and_frame_id_is_used():
    f = _frame([[1, 0, 0], [2, 0, 0]], np.zeros((2, 3)), np.zeros((2, 3)), [0, 0], mask=np.array([True, False]))
    f["pred_flow"][1] = np.nan
    ev = SceneFlowEvaluator()
    ev.add_frame(**f)
    f["mask"] = None
    with pytest.raises(ValueError, match="log-a/123: pred_flow"):
        ev.add_frame(**f, frame_id="log-a/123")


def test_bucketed_only_mode_gives_the_same_figures():
    rng = np.random.default_rng(5)
    points, v, cat = _mixed_scene(rng)
    points[:50, 0] += 20  # some beyond 35 m
    f = _frame(points, v, v + rng.normal(0, 0.1, v.shape), cat, T=_shift(1.2))
    full = _run([f])
    only = _run([f], metrics=("bucketed",))
    assert "threeway" not in only
    for kind in ("dynamic", "static"):
        assert only["bucketed"][kind] == pytest.approx(full["bucketed"][kind], nan_ok=True)
    T = f["ego_motion"]
    ego = f["points"].astype(np.float64) @ T[:3, :3].T + T[:3, 3] - f["points"]
    removed = _run([dict(f, pred_flow=f["pred_flow"] - ego, gt_flow=f["gt_flow"] - ego)],
                   metrics=("bucketed",), flow_convention="ego_removed")
    assert removed["bucketed"]["dynamic"]["mean"] == pytest.approx(full["bucketed"]["dynamic"]["mean"], abs=1e-9)
    assert _run([f], metrics=("threeway",))["threeway"] == pytest.approx(full["threeway"], nan_ok=True)
    with pytest.raises(ValueError, match="metrics must be"):
        SceneFlowEvaluator(metrics=("epe",))


def test_compute_without_frames_is_an_error_not_nan_figures():
    with pytest.raises(ValueError, match=r"no frame was added; call add_frame\(\) or add_batch\(\) first"):
        SceneFlowEvaluator().compute()
    # A frame rejected with an error is not counted either.
    ev = SceneFlowEvaluator()
    f = _frame([[1, 0, 0]], np.zeros((1, 3)), np.zeros((1, 3)), [0])
    with pytest.raises(ValueError, match="pred_flow"):
        ev.add_frame(**dict(f, pred_flow=np.zeros((2, 3))))
    with pytest.raises(ValueError, match="no frame was added"):
        ev.compute()
    ev.add_frame(**f)
    assert ev.compute()["num_frames"] == 1


def test_model_history_stays_inside_a_segment(tmp_path):
    """A log split by a gap (segment_starts): the history of the first frame after the gap repeats that
    frame instead of reaching back across the gap."""
    import h5py

    from deltaflow.data import schema
    from deltaflow.data.h5io import segment_starts_attr
    from deltaflow.data.index import build_index
    from deltaflow.metrics.runner import iter_frames
    from tests.metrics.logs import write_log

    path = tmp_path / "log-a.h5"
    write_log(path, np.random.default_rng(0))
    with h5py.File(path, "r+") as h5:   # the sweeps from 1300 on are a segment of their own
        h5.attrs[schema.ATTR_SEGMENT_STARTS] = segment_starts_attr([1000, 1300])
    index = build_index(tmp_path)

    class Recorder:
        num_frames = 4
        seen: dict = {}

        def predict(self, frames, poses, ground=None):
            self.seen[len(self.seen)] = [int(round(p[0, 3])) for p in poses]   # x of each pose = 100 + position
            return np.zeros((len(frames[-2]), 3), np.float32)

    model = Recorder()
    entries = [(0, fi) for fi in (1, 3)]
    list(iter_frames(index, entries, model=model, mask_mode="all", need_labels=False))
    assert model.seen[0] == [100, 100, 101, 102]    # segment 1: padded with its first frame (position 0)
    assert model.seen[1] == [103, 103, 103, 104]    # segment 2 starts at position 3: no frame of segment 1
