"""ICP-Flow (Lin & Caesar, CVPR 2024), as OpenSceneFlow runs it (``src/models/icpflow.py``,
``src/models/basic/icpflow_lib.py``): no training, no network, rigid motion per cluster.

For every sample, with ground and out-of-range points left out (they get ego flow):

1. **Clusters**: P_{t−1} moved into the ego frame of P_t and P_t are clustered *together* by HDBSCAN
   (min cluster size 20, the reference's settings), so a static object is one cluster in both frames;
   only the 200 largest clusters are kept (the rest is unclustered, label −1).
2. **Static pairs**: every cluster present in both frames is a candidate pair with itself.
3. **Dynamic pairs**: every remaining cluster of P_{t−1} against every remaining cluster of P_t.
   A candidate must pass the sanity check (both sides ≥ ``min_cluster_size`` points, centroids within
   ``translation_frame`` in x-y, each sorted bounding-box extent within a factor ``thres_box`` of the
   other's).
4. **Registration** of each candidate (segments subsampled to ``max_points``; the smaller registered onto
   the larger): the translation histogram's 5 peaks and zero translation are tried
   (deltaflow/ops/translation_histogram.py), the one of least mean nearest-neighbour distance (the
   smaller of the two directions) starts point-to-point ICP with correspondences within ``thres_dist``
   (≤ 100 iterations, relative RMSE 1e-6; deltaflow/ops/rigid_registration.py); ICP's result is kept only
   where it lowers the mean distance.
5. **Acceptance**: a registration counts if its translation (of the centroid) is ≤ ``translation_frame``,
   both inlier IoUs ≥ ``thres_iou`` (inliers: nearest point within ``thres_dist``) and pitch and roll
   ≤ ``thres_rot`` · 90°; each cluster of P_{t−1} takes its accepted partner of least error (mean
   nearest distance, the smaller direction), if that error is < ``thres_error``. A P_t cluster may be
   the partner of several.
6. **Flow**: a matched cluster's points move by its transform (on top of the ego motion); all others get
   ego flow.

Differences from the reference, none of which changes its definition: everything runs on the CPU in
float64 with scipy's KD-tree (pytorch3d's knn on CUDA there); the histogram is counted by a numba kernel
(the reference's ``histlib`` CUDA extension); HDBSCAN skips ``gen_min_span_tree`` (a plotting aid that
does not change the labels and costs 3× the clustering time) and computes core distances in one job
(``core_dist_n_jobs`` 1, the package's default 4: on the real AV2 pair 2 jobs gave 304 clusters where 1
gave 306, and took twice as long, so the labels would depend on the machine); the 200 largest clusters are chosen by a
stable sort (ties: the larger label first); the random subsampling of segments above ``max_points`` is
seeded per sample. The reference computes ``max(speed, ‖ego translation‖)·2`` and then never uses it:
``translation_frame`` (1.67 m, 16.7 m/s relative speed at 10 Hz) bounds everything, as here.
"""
from __future__ import annotations

import time
from typing import ClassVar, Literal

import numpy as np
import torch
from pydantic import Field, model_validator
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.config import PointRangeConfig
from deltaflow.models.registry import register
from deltaflow.ops.rigid_registration import euler_zyx_degrees, icp, mean_nearest_distance, transform
from deltaflow.ops.translation_histogram import TranslationGrid, histogram_peaks, translation_histogram


class ICPFlowConfig(PointRangeConfig):
    """Defaults = the reference's ``conf/model/icpflow.yaml``."""

    name: Literal["icp-flow"] = "icp-flow"
    exact_num_frames: ClassVar[int | None] = 2
    thres_dist: float = Field(0.1, gt=0, description="ICP correspondence and inlier distance, and the "
                              "translation histogram's step (m)")
    translation_frame: float = Field(1.67, gt=0, description="largest translation of a cluster between the "
                                     "frames (m), also the histogram's x-y half range")
    thres_iou: float = Field(0.2, ge=0, le=1, description="least inlier IoU (both directions) of a match")
    max_points: int = Field(10000, ge=1, description="points per segment in registration (random subset)")
    min_cluster_size: int = Field(20, ge=2, description="HDBSCAN's min_cluster_size; smaller segments never match")
    max_clusters: int = Field(200, ge=1, description="only the largest clusters are matched")
    thres_box: float = Field(0.1, ge=0, le=1, description="least ratio of sorted bounding-box extents of a pair")
    thres_rot: float = Field(0.1, ge=0, description="largest pitch and roll of a match, in units of 90°")
    thres_error: float = Field(0.2, gt=0, description="largest mean nearest distance of a match (m)")
    icp_iterations: int = Field(100, ge=1, description="most ICP iterations per pair")
    icp_relative_rmse: float = Field(1e-6, ge=0, description="ICP stops when the RMSE drops by less (relative)")
    peaks: int = Field(5, ge=1, description="histogram peaks tried as ICP's start (zero translation besides)")
    nms_kernel: int = Field(11, ge=1, description="the histogram's non-maximum-suppression window (bins, odd)")
    seed: int = Field(0, description="seeds the subsampling of large segments, per sample")
    progress: bool = Field(False, description="show a tqdm bar of the pairs registered per sample")

    @model_validator(mode="after")
    def _check(self):
        if self.nms_kernel % 2 == 0:
            raise ValueError(f"nms_kernel must be odd (a window centred on its bin), got {self.nms_kernel}")
        return self


def require_hdbscan() -> None:
    import importlib.util

    if importlib.util.find_spec("hdbscan") is None:
        raise ValueError("ICP-Flow clusters with HDBSCAN: pip install 'deltaflow[icpflow]'")


def cluster_pair(dst: np.ndarray, src: np.ndarray, min_cluster_size: int, max_clusters: int):
    """HDBSCAN labels of P_t (``dst``) and moved P_{t−1} (``src``) clustered together, only the
    ``max_clusters`` largest kept (others −1): (src labels, dst labels, clusters found)."""
    from hdbscan import HDBSCAN

    points = np.concatenate([dst, src]).astype(np.float32)
    if len(points) <= min_cluster_size:
        return np.full(len(src), -1), np.full(len(dst), -1), 0
    labels = HDBSCAN(algorithm="best", alpha=1.0, approx_min_span_tree=True, gen_min_span_tree=False,
                     leaf_size=100, metric="euclidean", min_cluster_size=min_cluster_size,
                     min_samples=None, core_dist_n_jobs=1).fit(points[:, :3]).labels_.astype(np.int64)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    keep = ids[np.argsort(counts, kind="stable")[::-1][:max_clusters]]
    labels[~np.isin(labels, keep)] = -1
    return labels[len(dst):], labels[:len(dst)], len(ids)


class Segment:
    """One cluster in one frame: its points, centroid and sorted bounding-box extents."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self.mean = points.mean(0)
        self.extent = np.sort(points.max(0) - points.min(0))


class ICPFlow(SceneFlowModel):
    def __init__(self, config: ICPFlowConfig | None = None):
        super().__init__()
        self.config = config or ICPFlowConfig()
        self.grid = TranslationGrid(self.config.translation_frame, self.config.thres_dist)
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)
        self.last_report: list[dict] = []

    def remember(self, out: FlowPrediction) -> None:
        super().remember(out)
        e = out.extras
        self.last_report = [{k.removeprefix("icpflow_"): v[b].item() for k, v in e.items()
                             if k.startswith("icpflow_")} for b in range(len(e["icpflow_seconds"]))]

    def forward(self, frames: Frames) -> FlowPrediction:
        require_hdbscan()
        ego = self.ego_compensation(frames)
        moved = ego.points
        used = []
        for f in (0, 1):
            # the reference limits each frame in its own ego frame
            keep = self.config.in_range(frames.points[f]) & torch.isfinite(frames.points[f]).all(dim=1)
            if frames.ground_mask is not None:
                keep &= ~frames.ground_mask[f]
            used.append(keep)
        off0, off1 = frames.offsets[0].tolist(), frames.offsets[1].tolist()
        rows, residuals, reports = [], [], []
        for b in range(frames.batch_size):
            rows0 = off0[b] + torch.nonzero(used[0][off0[b]:off0[b + 1]]).squeeze(1)
            p0 = moved[0][rows0].double().cpu().numpy()
            p1 = moved[1][off1[b]:off1[b + 1]][used[1][off1[b]:off1[b + 1]]].double().cpu().numpy()
            residual, report = self.estimate(p0, p1, b)
            rows.append(rows0)
            residuals.append(torch.from_numpy(residual).to(moved[0].device))
            reports.append(report)
        extras = {f"icpflow_{k}": torch.tensor([r[k] for r in reports]) for k in reports[0]} if reports else {}
        return ego.prediction(torch.cat(rows), torch.cat(residuals), 0, extras)

    def estimate(self, src: np.ndarray, dst: np.ndarray, sample: int) -> tuple[np.ndarray, dict]:
        """Residual flow (N, 3) of ``src`` (P_{t−1} in the ego frame of P_t) towards ``dst`` (P_t) and the
        sample's report (clusters, static and dynamic matches, seconds)."""
        c = self.config
        start = time.perf_counter()
        residual = np.zeros_like(src)
        report = {"clusters": 0, "static_matches": 0, "dynamic_matches": 0, "seconds": 0.0}
        if len(src) == 0 or len(dst) == 0:
            return residual, report
        src_labels, dst_labels, report["clusters"] = cluster_pair(dst, src, c.min_cluster_size, c.max_clusters)
        rng = np.random.default_rng(c.seed)
        src_segs = {int(l): Segment(src[src_labels == l]) for l in np.unique(src_labels) if l >= 0}
        dst_segs = {int(l): Segment(dst[dst_labels == l]) for l in np.unique(dst_labels) if l >= 0}

        both = sorted(set(src_segs) & set(dst_segs))
        static = [(both[i], both[i]) for i in np.flatnonzero(self.plausible([src_segs[l] for l in both],
                                                                            [dst_segs[l] for l in both], pairwise=False))]
        matches = self.match(static, src_segs, dst_segs, rng, f"ICP-Flow sample {sample} static")
        report["static_matches"] = len(matches)
        rest_src = [l for l in sorted(src_segs) if l not in matches]
        taken = {d for d, _ in matches.values()}
        rest_dst = [l for l in sorted(dst_segs) if l not in taken]
        dynamic = self.plausible_pairs(rest_src, rest_dst, src_segs, dst_segs)
        more = self.match(dynamic, src_segs, dst_segs, rng, f"ICP-Flow sample {sample} dynamic")
        report["dynamic_matches"] = len(more)
        matches.update(more)
        for label, (_, T) in matches.items():
            m = src_labels == label
            residual[m] = transform(src[m], T) - src[m]
        report["seconds"] = time.perf_counter() - start
        return residual, report

    # -- candidates --------------------------------------------------------------------------------------
    def plausible(self, S: list[Segment], D: list[Segment], pairwise: bool = True) -> np.ndarray:
        """The reference's sanity check of candidate pairs: both sides ≥ ``min_cluster_size`` points, centroids
        within ``translation_frame`` in x-y, every sorted bounding-box extent within a factor ``thres_box`` of
        the other's. ``pairwise``: (len S, len D) for every pair; else (len S,) for S[i] with D[i]."""
        c = self.config
        if not S or not D:
            return np.zeros((len(S), len(D)) if pairwise else len(S), bool)
        ns, nd = np.array([len(x.points) for x in S]), np.array([len(x.points) for x in D])
        ms, md = np.stack([x.mean for x in S]), np.stack([x.mean for x in D])
        es, ed = np.stack([x.extent for x in S]), np.stack([x.extent for x in D])
        if pairwise:
            ns, ms, es, nd, md, ed = ns[:, None], ms[:, None], es[:, None], nd[None], md[None], ed[None]
        ok = np.minimum(ns, nd) >= c.min_cluster_size
        ok &= np.linalg.norm((md - ms)[..., :2], axis=-1) <= c.translation_frame
        return ok & (np.minimum(es, ed) >= c.thres_box * np.maximum(es, ed)).all(axis=-1)

    def plausible_pairs(self, src_labels, dst_labels, src_segs, dst_segs) -> list[tuple[int, int]]:
        """Every (src, dst) label pair that passes the sanity check."""
        ok = self.plausible([src_segs[l] for l in src_labels], [dst_segs[l] for l in dst_labels])
        i, j = np.nonzero(ok)
        return [(src_labels[a], dst_labels[b]) for a, b in zip(i, j)]

    # -- registration ------------------------------------------------------------------------------------
    def match(self, pairs, src_segs, dst_segs, rng, desc) -> dict[int, tuple[int, np.ndarray]]:
        """Register every candidate pair, accept or reject it, and give each source cluster its accepted
        partner of least error below ``thres_error``: {src label: (dst label, 4×4 transform)}."""
        c = self.config
        best: dict[int, tuple[float, int, np.ndarray]] = {}
        for s, d in tqdm(pairs, desc=desc, leave=False, disable=not c.progress):
            a = subsample(src_segs[s].points, c.max_points, rng)
            b = subsample(dst_segs[d].points, c.max_points, rng)
            tree_a, tree_b = cKDTree(a), cKDTree(b)
            T = self.register_pair(a, b, tree_a, tree_b)
            error, ok = self.evaluate(a, b, T, tree_b)
            if not ok:
                continue
            if s not in best or error < best[s][0]:   # ties: the smaller dst label (pairs come sorted)
                best[s] = (error, d, T)
        return {s: (d, T) for s, (error, d, T) in best.items() if error < c.thres_error}

    def register_pair(self, src: np.ndarray, dst: np.ndarray, src_tree: cKDTree, dst_tree: cKDTree) -> np.ndarray:
        """4×4 moving ``src`` onto ``dst`` (with their KD-trees): the smaller segment is registered onto the
        larger one (and the result inverted when that is ``dst``)."""
        swap = len(src) > len(dst)
        a, b = (dst, src) if swap else (src, dst)
        tree_a, tree_b = (dst_tree, src_tree) if swap else (src_tree, dst_tree)
        # Start: the histogram's peaks and zero translation, by the smaller of the two mean distances
        # (d(b, a + t) = d(b − t, a): one tree of each side serves every candidate).
        hist = translation_histogram(a, b, self.grid)
        candidates = [self.grid.translation(p) for p in histogram_peaks(hist, self.config.peaks,
                                                                        self.config.nms_kernel)]
        candidates.append(np.zeros(3))
        errors = [min(mean_nearest_distance(a + t, tree_b), mean_nearest_distance(b - t, tree_a)) for t in candidates]
        init = np.eye(4)
        init[:3, 3] = candidates[int(np.argmin(errors))]
        T, _ = icp(a, b, init, self.config.thres_dist, self.config.icp_iterations, self.config.icp_relative_rmse,
                   dst_tree=tree_b)
        if mean_nearest_distance(transform(a, T), tree_b) >= mean_nearest_distance(transform(a, init), tree_b):
            T = init   # ICP went wrong: keep the histogram's translation
        return np.linalg.inv(T) if swap else T

    def evaluate(self, src: np.ndarray, dst: np.ndarray, T: np.ndarray, dst_tree: cKDTree) -> tuple[float, bool]:
        """(error, accepted): the reference's ``match_eval`` + ``check_transformation`` of a registration."""
        c = self.config
        moved = transform(src, T)
        d_src = dst_tree.query(moved, k=1)[0]
        d_dst = cKDTree(moved).query(dst, k=1)[0]
        in_src, in_dst = (d_src < c.thres_dist).sum(), (d_dst < c.thres_dist).sum()
        n_s, n_d = len(src), len(dst)
        iou = min(in_src / (n_s + n_d - in_dst), in_dst / (n_s + n_d - in_src))
        translation = moved.mean(0) - src.mean(0)
        pitch_roll = np.abs(euler_zyx_degrees(T[:3, :3])[1:])
        ok = (np.linalg.norm(translation) <= c.translation_frame and iou >= c.thres_iou
              and pitch_roll.max() <= c.thres_rot * 90.0)
        return float(min(d_src.mean(), d_dst.mean())), bool(ok)


def subsample(points: np.ndarray, max_points: int, rng: np.random.Generator) -> np.ndarray:
    return points[rng.permutation(len(points))[:max_points]] if len(points) > max_points else points


register(ICPFlowConfig, ICPFlow)
