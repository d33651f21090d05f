"""Do the poses fit the scans? A fast registration check that every reader runs before it writes a log.

Poses in the wrong frame are the commonest silent error with real data: KITTI's ``poses.txt`` holds
the left camera's poses, not the Velodyne's; a pose file may hold ego_SE3_world instead of
world_SE3_ego, belong to another log, or a bag's extrinsic may be missing. Every label, ego flow and
training sample made from such poses is wrong, and nothing else would say so.

For a few consecutive frame pairs (i, i+1), spread over the log, it measures how well frame i's
points land on frame i+1's, as the **median distance from each point to its nearest neighbour in the
other scan** (ground removed by a RANSAC plane, which stays put under any motion; 2–50 m range;
frame i voxel-thinned to 0.25 m). The median ignores the few moving objects. Three motions are
measured per pair:

* ``with poses``: the poses' relative motion ``inv(P_{i+1}) · P_i``;
* ``no motion``: the identity;
* ``ICP``: point-to-plane ICP (scipy's k-d tree, 25 Gauss–Newton steps) started from the poses, and
  from no motion when that fits better: the scans' own best fit, a floor for what good poses reach.

The poses fail when, on a majority of the pairs, either

* they fit **far worse than no motion**: over 2× its residual + 5 cm (wildly wrong poses: inverted,
  another log's, camera-frame at speed, where ICP cannot reach the scans' fit from them), or
* the ICP started from them **moves away** (more than max(3 cm, 10 % of the step) or 0.25°) **and fits
  better by more than the tolerance**, max(3 cm, 50 % of its residual): the poses are not where the
  scans fit.

Merely fitting worse than no motion fails nothing: when most points ride along with the sensor
(traffic beside it on a highway), "no motion" fits them better than the static world does, and the
right poses are still the static world's optimum, from which ICP does not move. The margins keep
sensor-noise-level differences and unregistrable scenes from failing a log. On a failure the likely
cause is named by trying the usual mistakes on the same pairs: inverted poses, camera-frame (KITTI
cam0) poses, a reversed list, standing poses or standing scans, a motion of the right size in another
frame (an extrinsic: sensor vs base frame); else poses of another log or out of step with the scans.
Readers raise the message as their error unless told to trust the poses (``--trust-poses``).

A hand-written ICP rather than KISS-ICP: the check must run in every reader without the optional
``odometry`` extra, and one scipy k-d tree per scan is all it needs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from deltaflow.geometry import inverse_se3

PAIRS = 3                    # frame pairs checked per log
MIN_RANGE_M, MAX_RANGE_M = 2.0, 50.0   # the ego vehicle's own returns; sparse far returns
SOURCE_VOXEL_M = 0.25
TARGET_VOXEL_M = 0.05       # removes duplicate returns; keeps the surfaces' detail
MAX_SOURCE_POINTS = 5000    # a median of 5,000 residuals is steady to well under a centimetre
MIN_POINTS = 300             # fewer non-ground points than this: the pair is not checked
WORSE_THAN_NO_MOTION = (0.02, 0.10)    # metres, share of the no-motion residual: said, not failed on
FAR_WORSE = (0.05, 2.0)                # metres + factor of the no-motion residual: failed on
TOLERANCE = (0.03, 0.50)               # metres, share of the ICP residual
MOVED_M, MOVED_SHARE, MOVED_DEG = 0.03, 0.1, 0.25   # ICP from the poses went elsewhere: metres, share of the step, °
ICP_STEPS = 25
ICP_MAX_PAIR_M = (1.5, 0.3)  # correspondence gate, shrinking over the steps
ICP_NORMAL_NEIGHBOURS = 10

# KITTI's velodyne → cam0 rotation without its small calibration offsets: cam x = −velo y,
# cam y = −velo z, cam z = velo x. Poses of the camera frame seen from the LiDAR are these conjugates.
VELO_TO_CAM = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PairFit:
    """Median nearest-neighbour residuals (m) of one frame pair under three motions."""

    frames: tuple[str, str]
    with_poses: float
    no_motion: float
    icp: float                    # the scans' own best fit (ICP from the poses or from no motion)
    icp_from_poses: float         # ICP started from the poses: their neighbourhood's best fit
    moved_m: float                # how far that ICP moved away from the poses
    moved_deg: float
    poses_motion: np.ndarray      # (4, 4) dst_SE3_src from the poses
    icp_motion: np.ndarray        # (4, 4) the best fit's

    @property
    def moved(self) -> bool:
        """ICP from the poses went clearly elsewhere: the poses are not where the scans fit."""
        step = float(np.linalg.norm(self.poses_motion[:3, 3]))
        return self.moved_m > max(MOVED_M, MOVED_SHARE * step) or self.moved_deg > MOVED_DEG

    @property
    def worse_than_no_motion(self) -> bool:
        return self.with_poses > self.no_motion + _margin(WORSE_THAN_NO_MOTION, self.no_motion)

    @property
    def far_worse_than_no_motion(self) -> bool:
        return self.with_poses > FAR_WORSE[1] * self.no_motion + FAR_WORSE[0]

    @property
    def worse_than_registration(self) -> bool:
        return self.moved and self.with_poses > self.icp_from_poses + _margin(TOLERANCE, self.icp_from_poses)


@dataclass
class PoseCheck:
    """The check's figures; ``problem`` is None when the poses fit."""

    where: str
    pairs: list[PairFit] = field(default_factory=list)
    skipped: str | None = None      # why nothing was checked
    problem: str | None = None
    cause: str | None = None

    @property
    def ok(self) -> bool:
        return self.problem is None

    def figures(self) -> str:
        if not self.pairs:
            return f"not checked ({self.skipped})"
        wp, nm, icp = (_median([getattr(p, k) for p in self.pairs]) for k in ("with_poses", "no_motion", "icp"))
        moved = _median([p.moved_m for p in self.pairs])
        return (f"median nearest-point residual {wp:.3f} m with the poses, {nm:.3f} m with no motion, "
                f"{icp:.3f} m after ICP (which, started from the poses, moves {moved:.3f} m away) "
                f"({len(self.pairs)} frame pair{'s' * (len(self.pairs) > 1)}: "
                f"{', '.join(f'{a}→{b}' for a, b in (p.frames for p in self.pairs))})")

    def message(self, flag: str = "--trust-poses") -> str:
        """One line for the error: what was measured, the likely cause, how to proceed anyway."""
        return (f"{self.where}: the poses do not fit the scans: {self.problem}; {self.figures()}. Likely cause: "
                f"{self.cause}. Pass {flag} to proceed anyway")

    def summary(self) -> str:
        return ("poses check: " + ("ok, " if self.ok else "FAILED (trusted), ") + self.figures()) if self.pairs \
            else f"poses check: {self.figures()}"


def check_poses(load: Callable[[int], np.ndarray], poses: np.ndarray, pairs: Sequence[int],
                names: Sequence[str] | None = None, where: str = "log", seed: int = 0) -> PoseCheck:
    """Check ``poses`` (F, 4, 4) world_SE3_frame against the scans: ``load(i)`` gives frame i's (N, 3)
    points in its own frame, ``pairs`` the frames i whose successor i + 1 forms a pair (see
    :func:`pair_positions`); ``names`` word the frames in messages."""
    poses = np.asarray(poses, dtype=np.float64)
    names = [str(i) for i in range(len(poses))] if names is None else [str(n) for n in names]
    result = PoseCheck(where)
    if not len(pairs):
        result.skipped = "no consecutive frames"
        return result
    cache: dict[int, _Scan | None] = {}

    def scan(i: int):
        if i not in cache:
            cache[i] = _Scan.of(load(i), seed + i)
        return cache[i]

    rels = {}
    for i in pairs:
        a, b = scan(i), scan(i + 1)
        if a is None or b is None:
            continue
        rel = inverse_se3(poses[i + 1]) @ poses[i]
        rels[i] = rel
        result.pairs.append(_fit_pair(a, b, rel, (names[i], names[i + 1])))
    if not result.pairs:
        result.skipped = f"fewer than {MIN_POINTS} non-ground points within {MAX_RANGE_M:g} m in the scans"
        return result
    n = len(result.pairs)   # a majority of the pairs decides
    worse = 2 * sum(p.worse_than_no_motion for p in result.pairs) > n
    if 2 * sum(p.far_worse_than_no_motion for p in result.pairs) > n:
        result.problem = (f"they fit worse than no motion at all (over {FAR_WORSE[1]:g}× its residual + "
                          f"{FAR_WORSE[0]:g} m)")
    elif 2 * sum(p.far_worse_than_no_motion or p.worse_than_registration for p in result.pairs) > n:
        result.problem = (f"ICP started from them moves away and fits the scans better by more than the tolerance "
                          f"(max({TOLERANCE[0]:g} m, {TOLERANCE[1]:.0%} of its residual))"
                          + ("; they fit worse than no motion, too" if worse else ""))
    if result.problem is not None:
        result.cause = _likely_cause(result, poses, rels, scan)
    return result


def pair_positions(num_frames: int, has_successor: Callable[[int], bool], count: int = PAIRS) -> list[int]:
    """Up to ``count`` frames i, spread evenly over the log, whose next frame is in the same segment."""
    candidates = [i for i in range(num_frames - 1) if has_successor(i)]
    if len(candidates) <= count:
        return candidates
    picks = np.linspace(0, len(candidates) - 1, count).round().astype(int)
    return [candidates[k] for k in dict.fromkeys(picks.tolist())]


class PoseCheckError(ValueError):
    pass


def verify_poses(load: Callable[[int], np.ndarray], poses: np.ndarray, pairs: Sequence[int], *,
                 names: Sequence[str] | None = None, where: str = "log", trust: bool = False,
                 error: type[ValueError] = PoseCheckError, flag: str = "--trust-poses") -> PoseCheck:
    """:func:`check_poses`, raising ``error`` with its one-line message unless ``trust``."""
    result = check_poses(load, poses, pairs, names, where)
    if not result.ok and not trust:
        raise error(result.message(flag))
    return result


# --- internals ------------------------------------------------------------------------------------

def _median(values) -> float:
    return float(np.median(values))


@dataclass
class _Scan:
    source: np.ndarray      # (M, 3) thinned non-ground points: what is moved
    target: np.ndarray      # (K, 3) thinned non-ground points in range: what is matched against
    tree: object
    normals: np.ndarray     # (K, 3) of target, NaN until first needed (point-to-plane ICP)

    @classmethod
    def of(cls, points: np.ndarray, seed: int) -> "_Scan | None":
        from scipy.spatial import cKDTree

        from deltaflow.data.ground.fit import fit_ground_plane

        p = np.asarray(points, dtype=np.float64)
        p = p[np.isfinite(p).all(axis=1)]
        r = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])     # = norm(p[:, :2], axis=1), bit for bit
        p = _voxel_thin(p[(r >= MIN_RANGE_M) & (r <= MAX_RANGE_M)], TARGET_VOXEL_M)
        if len(p) < MIN_POINTS:
            return None
        rng = np.random.default_rng(seed)
        sample = p if len(p) <= 10000 else p[rng.choice(len(p), 10000, replace=False)]
        plane = fit_ground_plane(sample, 0.2, max_score_points=5000, seed=seed)
        p = p[p @ plane[:3] + plane[3] > 0.2]
        if len(p) < MIN_POINTS:
            return None
        source = _voxel_thin(p, SOURCE_VOXEL_M)
        if len(source) > MAX_SOURCE_POINTS:
            source = source[rng.choice(len(source), MAX_SOURCE_POINTS, replace=False)]
        return cls(source, p, cKDTree(p), np.full_like(p, np.nan))

    def normals_at(self, idx: np.ndarray) -> np.ndarray:
        todo = np.unique(idx[np.isnan(self.normals[idx, 0])])
        if len(todo):
            _, nb = self.tree.query(self.target[todo], k=min(ICP_NORMAL_NEIGHBOURS, len(self.target)))
            q = self.target[nb] - self.target[nb].mean(axis=1, keepdims=True)
            self.normals[todo] = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]
        return self.normals[idx]


def _voxel_thin(p: np.ndarray, size: float) -> np.ndarray:
    """One point per occupied voxel (the first), so dense near returns do not outvote the scene."""
    if not len(p):
        return p
    key = np.floor(p / size).astype(np.int64)
    key -= [key[:, k].min() for k in range(3)]        # per column: faster than reducing (N, 3) along N
    span = [key[:, k].max() + 1 for k in range(3)]
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    return p[np.sort(np.unique(flat, return_index=True)[1])]


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _residual(a: _Scan, b: _Scan, T: np.ndarray) -> float:
    return float(np.median(b.tree.query(_apply(T, a.source), workers=-1)[0]))


def _icp(a: _Scan, b: _Scan, T: np.ndarray) -> np.ndarray:
    """Point-to-plane ICP of a's thinned points onto b, from T (small-angle Gauss–Newton steps)."""
    T = T.copy()
    for step in range(ICP_STEPS):
        gate = np.interp(step, [0, ICP_STEPS - 1], ICP_MAX_PAIR_M)
        s = _apply(T, a.source)
        d, idx = b.tree.query(s, distance_upper_bound=gate, workers=-1)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        s, q, n = s[ok], b.target[idx[ok]], b.normals_at(idx[ok])
        r = np.einsum("ij,ij->i", s - q, n)
        J = np.c_[np.cross(s, n), n]
        w = 1.0 / np.maximum(np.abs(r) / 0.1, 1.0)          # Huber-like: big residuals count less
        H = J.T @ (J * w[:, None]) + 1e-9 * np.eye(6)
        x = -np.linalg.solve(H, J.T @ (w * r))
        T = _se3_exp(x) @ T
        if np.abs(x).max() < 1e-5 and gate <= ICP_MAX_PAIR_M[1] * 2:
            break
    return T


def _se3_exp(x: np.ndarray) -> np.ndarray:
    """Rotation vector x[:3] (Rodrigues) and translation x[3:] as a 4×4 transform."""
    w, t = x[:3], x[3:]
    theta = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = np.eye(3) if theta < 1e-12 else (np.eye(3) + np.sin(theta) / theta * K
                                         + (1 - np.cos(theta)) / theta ** 2 * K @ K)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _fit_pair(a: _Scan, b: _Scan, rel: np.ndarray, frames: tuple[str, str]) -> PairFit:
    with_poses, no_motion = _residual(a, b, rel), _residual(a, b, np.eye(4))
    T_p, from_poses = _icp_from(a, b, rel, with_poses)
    T, icp = T_p, from_poses
    if no_motion < with_poses:   # the scans' own best fit may lie nearer no motion
        T_0, from_zero = _icp_from(a, b, np.eye(4), no_motion)
        if from_zero < icp:
            T, icp = T_0, from_zero
    away = inverse_se3(rel) @ T_p
    return PairFit(frames, with_poses, no_motion, icp, from_poses, float(np.linalg.norm(away[:3, 3])),
                   _angle_deg(away), rel, T)


def _icp_from(a: _Scan, b: _Scan, start: np.ndarray, start_residual: float) -> tuple[np.ndarray, float]:
    """ICP from ``start`` and its residual; never worse than where it started."""
    T = _icp(a, b, start)
    r = _residual(a, b, T)
    return (T, r) if r < start_residual else (start, start_residual)


def _margin(rule: tuple[float, float], residual: float) -> float:
    return max(rule[0], rule[1] * residual)


def _angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


def _likely_cause(result: PoseCheck, poses: np.ndarray, rels: dict, scan) -> str:
    """Try the usual mistakes on the same pairs; every one that fits is named (on a straight drive, say,
    inverted poses and a reversed list move the scans alike)."""
    inverted = inverse_se3(poses)
    keys = list(rels)
    icp = _median([p.icp for p in result.pairs])

    def fits(motion: Callable[[int], np.ndarray]) -> bool:
        res = [_residual(scan(i), scan(i + 1), motion(i)) for i in keys]
        return _median(res) <= icp + _margin(TOLERANCE, icp)

    cam = inverse_se3(VELO_TO_CAM)
    candidates = [
        (lambda i: inverse_se3(inverted[i + 1]) @ inverted[i],
         "inverted poses: the file holds frame_SE3_world, not world_SE3_frame (invert each pose)"),
        (lambda i: cam @ rels[i] @ VELO_TO_CAM,
         "camera-frame poses (KITTI's poses.txt is cam0's): convert them with the LiDAR-to-camera extrinsic Tr "
         "as inv(Tr)·P·Tr, or use `deltaflow preprocess kitti` for KITTI sequences"),
        (lambda i: inverse_se3(rels[i]),
         "poses that run backwards: frames and poses in opposite orders (a reversed or misaligned list)"),
    ]
    named = [why for motion, why in candidates if fits(motion)]
    still = all(np.linalg.norm(p.poses_motion[:3, 3]) < 0.02 and _angle_deg(p.poses_motion) < 0.1 for p in result.pairs)
    moving = any(np.linalg.norm(p.icp_motion[:3, 3]) > 0.03 or _angle_deg(p.icp_motion) > 0.3 for p in result.pairs)
    if still and moving:
        return "the poses stand still while the scans move (constant or repeated poses)"
    if not moving and not still:
        return "the poses move while the scans stand still (poses of another log or another time)"
    # Motion seen from another frame keeps its rotation angle and (nearly) its translation length.
    same_size = all(abs(_angle_deg(p.poses_motion) - _angle_deg(p.icp_motion)) <= max(0.5, 0.2 * _angle_deg(p.icp_motion))
                    and abs(np.linalg.norm(p.poses_motion[:3, 3]) - np.linalg.norm(p.icp_motion[:3, 3]))
                    <= max(0.1, 0.2 * np.linalg.norm(p.icp_motion[:3, 3])) for p in result.pairs)
    if same_size and moving and not any(why.startswith("inverted") for why in named):
        named.append("a motion of the right size in another frame: the poses are of another frame than the points "
                     "(sensor vs base frame, a missing or wrong extrinsic)")
    if named:
        return " or ".join(named)
    return "poses of another log, or out of step with the scans (other timestamps, frames dropped or reordered)"
