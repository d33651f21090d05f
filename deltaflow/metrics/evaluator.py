"""``SceneFlowEvaluator``: one accumulator for the official AV2 three-way and bucket-normalized EPE, and
SSF's range-wise EPE.

>>> ev = SceneFlowEvaluator()
>>> ev.add_frame(points, pred_flow, gt_flow, ego_motion, category, is_valid, mask=None)
>>> res = ev.compute()   # res["threeway"]["mean"], res["bucketed"]["dynamic"]["mean"], …

Inputs per frame (numpy or torch): ``points`` (N,3) of sweep t in its own ego frame; flows (N,3) in
metres per frame, by default INCLUDING ego motion (the av2 convention; ``flow_convention=
"ego_removed"`` for residual flows); ``ego_motion`` the 4×4 ego(t+1)_SE3_ego(t); ``category`` AV2
index 0..30; ``is_valid``; ``mask`` the points to score (e.g. the official eval mask). All
arithmetic is float64: removing ego motion in float32 moves the figures by up to 5e-6.

Which points each metric scores (matching the official tools, see threeway.py and bucketed.py):
- three-way: ``mask ∧ is_valid``, all distances; "Close" (L∞ ≤ 35 m, sweep t frame) is only a breakdown.
- bucketed: ``mask ∧ is_valid ∧ category in a meta-class ∧ L∞ of the xy of the point in the ego
  frame of sweep t+1 < 35 m``.
- range-wise (SSF): ``mask ∧ is_valid`` at every distance, bucketed by the L2 distance of the point in
  the ego frame of sweep t (rangewise.py).
- moving (only for frames given ``gt_moving``, real scans whose moving points have no flow label):
  moving-object IoU over ``mask ∧ (is_valid ∨ gt_moving)`` and static EPE over ``mask ∧ is_valid ∧
  ¬gt_moving`` (moving.py).
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from deltaflow.categories import NUM_CATEGORIES, meta_class_lookup
from deltaflow.geometry import check_rigid
from deltaflow.metrics.bucketed import DISTANCE_THRESHOLD_M, BucketedAccumulator
from deltaflow.metrics.moving import MovingAccumulator
from deltaflow.metrics.rangewise import RangewiseAccumulator
from deltaflow.metrics.threeway import CLOSE_DISTANCE_M, DYNAMIC_THRESHOLD_M, ThreeWayAccumulator

METRICS = ("threeway", "bucketed", "rangewise")
FlowConvention = Literal["with_ego", "ego_removed"]
Protocol = Literal["official", "reference"]


class SceneFlowEvaluator:
    """Accumulate frames, then ``compute()`` a plain dict of figures.

    Args:
        flow_convention: "with_ego" (flows include ego motion, av2) or "ego_removed" (residual
            flows). Never guessed.
        protocol: "official" (av2 and BucketedSceneFlowEval aggregation, the default) or
            "reference" (OpenSceneFlow's local evaluator: per-frame three-way average with empty
            subsets as 0, L2 ≤ 35 m in the sweep-t frame and all background in the static bucket
            for the bucketed figures), to compare with numbers that codebase prints.
        threeway_float16: round the total flows to float16 before the three-way figures, as the
            av2 annotation and submission files store them (the leaderboard's exact arithmetic).
        metrics: which figures to accumulate, all of ("threeway", "bucketed", "rangewise") by default;
            e.g. ("bucketed",) for a validation loop that only needs the 2024 figures.
    """

    def __init__(self, flow_convention: FlowConvention = "with_ego", protocol: Protocol = "official",
                 threeway_float16: bool = False, metrics: tuple[str, ...] = METRICS):
        unknown = set(metrics) - set(METRICS)
        if unknown or not metrics:
            raise ValueError(f"metrics must be a non-empty subset of {METRICS}, got {metrics!r}")
        self.metrics = tuple(m for m in METRICS if m in metrics)
        if flow_convention not in ("with_ego", "ego_removed"):
            raise ValueError(f"flow_convention must be 'with_ego' or 'ego_removed', got {flow_convention!r}")
        if protocol not in ("official", "reference"):
            raise ValueError(f"protocol must be 'official' or 'reference', got {protocol!r}")
        self.flow_convention = flow_convention
        self.protocol = protocol
        self.threeway_float16 = bool(threeway_float16)
        self.threeway = ThreeWayAccumulator()
        self.bucketed = BucketedAccumulator()
        self.moving = MovingAccumulator()
        self.rangewise = RangewiseAccumulator()
        self._meta = meta_class_lookup(ungrouped=None)   # ungrouped categories → -1, dropped
        self.num_frames = 0

    def add_frame(self, points, pred_flow, gt_flow, ego_motion, category, is_valid, mask=None, *,
                  pred_dynamic=None, gt_dynamic=None, gt_moving=None, frame_id: str | None = None) -> None:
        """Score one frame. ``pred_dynamic``/``gt_dynamic`` (N,) override the dynamic labels the
        three-way figures use (default: ‖flow − ego flow‖ ≥ 0.05 m, as av2 labels them);
        ``gt_moving`` (N,) bool: moving points without a flow label (SemanticKITTI), scored by the
        moving-object IoU and static EPE; ``frame_id`` names the frame in error messages (default
        "frame <index>")."""
        name = frame_id if frame_id is not None else f"frame {self.num_frames}"
        points = _array(points, "points", name)
        n = _check_points(points, name)
        pred = _vectors(pred_flow, "pred_flow", n, name)
        gt = _vectors(gt_flow, "gt_flow", n, name)
        category = _per_point(category, "category", n, name)
        is_valid = _per_point(is_valid, "is_valid", n, name, boolean=True)
        mask = np.ones(n, dtype=bool) if mask is None else _per_point(mask, "mask", n, name, boolean=True)
        T = check_rigid(_array(ego_motion, "ego_motion", name), f"{name}: ego_motion")
        if gt_moving is not None:
            gt_moving = _per_point(gt_moving, "gt_moving", n, name, boolean=True)
        if not np.issubdtype(category.dtype, np.integer):
            raise ValueError(f"{name}: category must hold integer AV2 indices, got dtype {category.dtype}")
        if n and (category.min() < 0 or category.max() >= NUM_CATEGORIES):
            raise ValueError(f"{name}: category must be an AV2 index in 0..{NUM_CATEGORIES - 1}, "
                             f"got values in [{category.min()}, {category.max()}]")

        scored = mask & is_valid
        _check_finite(points, mask, "points", name)
        _check_finite(pred, mask, "pred_flow", name)
        _check_finite(gt, scored, "gt_flow", name)

        # Component-major (3, M) float64 copies of the scored points: flat, contiguous vector math.
        idx = np.flatnonzero(scored)
        p = _gather(points, idx)
        cat = category[idx].astype(np.int64)
        R, t = T[:3, :3], T[:3, 3]
        with_ego = self.flow_convention == "with_ego"

        keep = None
        if "bucketed" in self.metrics:
            # BucketedSceneFlowEval's points: in a meta-class and within 35 m (see module doc).
            meta = self._meta[cat]
            if self.protocol == "official":
                x1 = R[0, 0] * p[0] + R[0, 1] * p[1] + R[0, 2] * p[2] + t[0]   # the point in the ego
                y1 = R[1, 0] * p[0] + R[1, 1] * p[1] + R[1, 2] * p[2] + t[1]   # frame of sweep t+1
                near = np.maximum(np.abs(x1), np.abs(y1)) < DISTANCE_THRESHOLD_M
            else:
                near = np.sqrt(p[0] ** 2 + p[1] ** 2) <= DISTANCE_THRESHOLD_M
            keep = np.flatnonzero(near & (meta >= 0))

        if "threeway" in self.metrics:
            ego = _apply(R - np.eye(3), t, p)                  # T·p − p
            pred_s, gt_s = _gather(pred, idx), _gather(gt, idx)
            pred_res, gt_res = (pred_s - ego, gt_s - ego) if with_ego else (pred_s, gt_s)
            pred_total, gt_total = (pred_s, gt_s) if with_ego else (pred_s + ego, gt_s + ego)
            # av2: dynamic labels from full-precision flows, then optional float16 storage.
            gt_speed = _norm(gt_res)
            gt_dyn = (gt_speed >= DYNAMIC_THRESHOLD_M if gt_dynamic is None
                      else _per_point(gt_dynamic, "gt_dynamic", n, name, boolean=True)[idx])
            pred_dyn = (_norm(pred_res) >= DYNAMIC_THRESHOLD_M if pred_dynamic is None
                        else _per_point(pred_dynamic, "pred_dynamic", n, name, boolean=True)[idx])
            is_close = (np.abs(p[0]) <= CLOSE_DISTANCE_M) & (np.abs(p[1]) <= CLOSE_DISTANCE_M)
            if self.threeway_float16:
                pred_total = pred_total.astype(np.float16).astype(np.float64)
                gt_total = gt_total.astype(np.float16).astype(np.float64)
            epe = self.threeway.add(pred_total, gt_total, cat > 0, gt_dyn, pred_dyn, is_close)
            if keep is not None:
                # ‖pred − gt‖ of total flows = that of residual flows (ego cancels; ≤ 1e-15 apart),
                # unless the three-way flows were rounded to float16.
                if self.threeway_float16:
                    epe = _norm(pred_res - gt_res)
                self.bucketed.add_errors(epe[keep], gt_speed[keep], meta[keep],
                                         background_static=self.protocol == "reference")
            if "rangewise" in self.metrics:
                self.rangewise.add_errors(_norm(pred_res - gt_res) if self.threeway_float16 else epe, gt_speed,
                                          _norm(p))
        elif "rangewise" in self.metrics:
            pred_res, gt_res = _gather(pred, idx), _gather(gt, idx)
            if with_ego:
                ego = _apply(R - np.eye(3), t, p)
                pred_res -= ego
                gt_res -= ego
            gt_speed = _norm(gt_res)
            epe = _norm(pred_res - gt_res)
            self.rangewise.add_errors(epe, gt_speed, _norm(p))
            if keep is not None:
                self.bucketed.add_errors(epe[keep], gt_speed[keep], meta[keep],
                                         background_static=self.protocol == "reference")
        elif keep is not None:
            # Bucketed only: gather just the points it scores.
            pred_b, gt_b = _gather(pred, idx[keep]), _gather(gt, idx[keep])
            if with_ego:
                ego = _apply(R - np.eye(3), t, np.take(p, keep, axis=1))
                pred_b -= ego
                gt_b -= ego
            self.bucketed.add(pred_b, gt_b, meta[keep], background_static=self.protocol == "reference")
        if gt_moving is not None:
            self._add_moving(points, pred, gt, T, mask, is_valid, gt_moving)
        self.num_frames += 1

    def _add_moving(self, points, pred, gt, T, mask, is_valid, gt_moving) -> None:
        labelled = np.flatnonzero(mask & (is_valid | gt_moving))
        static = np.flatnonzero(mask & is_valid & ~gt_moving)
        residual = _gather(pred, labelled)
        if self.flow_convention == "with_ego":
            residual -= _apply(T[:3, :3] - np.eye(3), T[:3, 3], _gather(points, labelled))
        self.moving.add(_norm(residual), gt_moving[labelled], _norm(_gather(pred, static) - _gather(gt, static)))

    def add_batch(self, prediction, batch) -> None:
        """Score a ``FlowPrediction`` against a ``SceneFlowBatch`` (its labels and eval mask), per sample."""
        if batch.labels is None:
            raise ValueError(f"batch of logs {batch.log_ids}: no labels to evaluate against")
        offsets = batch.frames.offsets[-2].cpu().numpy()
        poses = batch.frames.poses.detach().cpu().numpy().astype(np.float64)
        points = batch.frames.points[-2].detach().cpu().numpy()
        pred = prediction.flow_total.detach().cpu().numpy()
        labels = batch.labels
        gt, valid, cat = (t.detach().cpu().numpy() for t in (labels.flow_total, labels.is_valid, labels.category))
        eval_mask = None if batch.eval_mask is None else batch.eval_mask.detach().cpu().numpy()
        for b in range(len(offsets) - 1):
            s = slice(offsets[b], offsets[b + 1])
            ego1_SE3_ego0 = np.linalg.inv(poses[b, -1]) @ poses[b, -2]
            self.add_frame(points[s], pred[s], gt[s], ego1_SE3_ego0, cat[s], valid[s],
                           None if eval_mask is None else eval_mask[s],
                           frame_id=f"{batch.log_ids[b]}/{int(batch.timestamps[b, -2])}")

    def merge(self, other: "SceneFlowEvaluator") -> "SceneFlowEvaluator":
        """Add another evaluator's frames (e.g. from a worker); settings must agree."""
        if (other.flow_convention, other.protocol, other.threeway_float16, other.metrics) != (
                self.flow_convention, self.protocol, self.threeway_float16, self.metrics):
            raise ValueError("cannot merge evaluators with different settings")
        self.threeway.merge(other.threeway)
        self.bucketed.merge(other.bucketed)
        self.moving.merge(other.moving)
        self.rangewise.merge(other.rangewise)
        self.num_frames += other.num_frames
        return self

    def compute(self) -> dict:
        """Plain dict: "threeway" {FD, FS, BS, mean, IoU}, "bucketed" {"dynamic", "static", …},
        "av2" (every av2 results_to_dict figure by its av2 name), "bucketed_table", "rangewise"
        {"Static", "Dynamic": {bucket, "Mean"}, counts}, settings.
        NaN where a class or subset is empty, as the official tools report it; a ValueError when no
        frame was added (all-NaN figures would look like a result)."""
        if self.num_frames == 0:
            raise ValueError("SceneFlowEvaluator.compute(): no frame was added; call add_frame() or "
                             "add_batch() first (a frame rejected with an error is not counted)")
        res = {"protocol": self.protocol, "flow_convention": self.flow_convention,
               "threeway_float16": self.threeway_float16, "num_frames": self.num_frames}
        if "threeway" in self.metrics:
            res.update(threeway=self.threeway.summary(self.protocol), av2=self.threeway.av2_results())
        if "bucketed" in self.metrics:
            res.update(bucketed=self.bucketed.summary(), bucketed_table=self.bucketed.table())
        if "rangewise" in self.metrics:
            res.update(rangewise=self.rangewise.summary())
        if self.moving.frames:
            res.update(moving=self.moving.summary())
        return res


def _gather(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` of an (N, 3) array as a contiguous (3, M) float64 array."""
    # Row gather first (contiguous (M, 3) copies), then one transposing cast: fastest measured.
    return np.ascontiguousarray(np.take(x, idx, axis=0).T, dtype=np.float64)


def _apply(A: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """A·p + t for component-major points (3, M); explicit products avoid BLAS for 3×3."""
    out = np.empty_like(p)
    for j in range(3):
        np.multiply(p[0], A[j, 0], out=out[j])
        out[j] += A[j, 1] * p[1]
        out[j] += A[j, 2] * p[2]
        out[j] += t[j]
    return out


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->j", v, v))   # one pass over (3, M); 2.5× the row-wise sum


def _array(x, field: str, name: str) -> np.ndarray:
    if x is None:
        raise ValueError(f"{name}: {field} is missing")
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _check_points(points: np.ndarray, name: str) -> int:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: points must have shape (N, 3), got {points.shape}")
    return points.shape[0]


def _vectors(x, field: str, n: int, name: str) -> np.ndarray:
    x = _array(x, field, name)
    if x.shape != (n, 3):
        raise ValueError(f"{name}: {field} must have shape ({n}, 3) like points, got {x.shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"{name}: {field} must be floating point, got dtype {x.dtype}")
    return x


def _per_point(x, field: str, n: int, name: str, boolean: bool = False) -> np.ndarray:
    x = _array(x, field, name)
    if x.shape != (n,):
        raise ValueError(f"{name}: {field} must have shape ({n},) like points, got {x.shape}")
    if boolean:
        if x.dtype != bool:
            raise ValueError(f"{name}: {field} must be boolean, got dtype {x.dtype}")
    return x


def _check_finite(x: np.ndarray, where: np.ndarray, field: str, name: str) -> None:
    if np.isfinite(x).all():   # one flat pass over the whole array; the row detail only on failure
        return
    bad = where & ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}: {field} has {int(bad.sum())} NaN/Inf rows among the points to score "
                         f"(first at point {int(np.flatnonzero(bad)[0])})")
