"""Ground-truth flow of a nuScenes keyframe to the next 10 Hz frame, from the keyframe's boxes.

nuScenes annotates boxes at keyframes only (2 Hz), so only a keyframe t0 carries labels, for the
pair (t0, t1 = the next 10 Hz frame, 0.1 s later; never the next keyframe, 0.5 s later). A point of
sweep t0 inside a box moves with the box's rigid motion from t0 to t1; every other point gets the
ego flow ``inv(E1)·E0·p − p``. The box's pose at t1 lies on the screw motion (the SE(3) geodesic)
from its annotation at t0 to the instance's next annotation: exact for any motion of constant
speed and turn rate, where the devkit's linear centre + slerp interpolation (``get_boxes``) cuts
the chord of a turn, and where the reference (box velocity × Δt) drops the rotation.

Points are *not valid* inside a box whose track ends at t0 (no next annotation: its motion is
unknown, like AV2's box without a successor) or whose ``num_lidar_pts`` ≤ ``min_box_points`` (the
reference's rule for sparse boxes). Boxes are tested in table order (a later box overwrites), grown
by ``box_scale_lw`` in length and width (the reference's ``wlh_factor`` 1.1) and ``box_scale_h`` in
height (1.0: nuScenes boxes stand on the road, and a taller box would take road returns along).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.config import StrictModel
from deltaflow.data import schema
from deltaflow.data.point_index import PointGrid
from deltaflow.data.nuscenes.tables import Box
from deltaflow.geometry import inverse_se3, relative_pose, transform_points


class NuScenesGTOptions(StrictModel):
    """How labels, ground and points are made; recorded in each file's ``gt_options`` attribute."""

    box_scale_lw: float = Field(1.1, gt=0.0)
    box_scale_h: float = Field(1.0, gt=0.0)
    min_box_points: int = Field(5, ge=0)        # boxes with num_lidar_pts ≤ this: their points are not valid
    ground: str = "linefit"                     # linefit | ransac | none (deltaflow.data.ground)
    ground_threshold_m: float = Field(0.3, ge=0.0)
    # reference: the reference's rule for the dataset (its linefit parameters, its frame, its low points);
    # deltaflow: linefit's default parameters on the frame placed at its RANSAC plane (deltaflow.data.ground)
    ground_rule: Literal["reference", "deltaflow"] = "reference"
    remove_ego_returns: bool = True             # drop returns off the ego's own roof (the reference's box)


# Returns within this box around the sensor are the ego's own body (the reference's 4.084 × 1.730 m).
EGO_BOX_HALF_LENGTH_M = 4.084 / 2
EGO_BOX_HALF_WIDTH_M = 1.730 / 2


def ego_return_mask(points_ego: np.ndarray, ego_SE3_sensor: np.ndarray) -> np.ndarray:
    """True for returns inside the ego box centred under the sensor (ego x forward, y left)."""
    d = points_ego[:, :2] - ego_SE3_sensor[:2, 3]
    return (np.abs(d[:, 0]) < EGO_BOX_HALF_LENGTH_M) & (np.abs(d[:, 1]) < EGO_BOX_HALF_WIDTH_M)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _v_matrix(w: np.ndarray) -> np.ndarray:
    """The left Jacobian of SO(3): exp of the twist (w, u) translates by V(w)·u."""
    theta = float(np.linalg.norm(w))
    W = _skew(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta ** 2 * W
            + (theta - np.sin(theta)) / theta ** 3 * W @ W)


def interpolate_se3(A: np.ndarray, B: np.ndarray, alpha: float) -> np.ndarray:
    """The pose a fraction ``alpha`` along the screw motion from A to B: ``A · exp(alpha · log(A⁻¹B))``."""
    D = inverse_se3(A) @ B
    w = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    u = np.linalg.solve(_v_matrix(w), D[:3, 3])
    step = np.eye(4)
    step[:3, :3] = Rotation.from_rotvec(alpha * w).as_matrix()
    step[:3, 3] = _v_matrix(alpha * w) @ (alpha * u)
    return A @ step


def box_pose_at(box: Box, t0_us: int, t_us: int) -> np.ndarray | None:
    """world_SE3_box at ``t_us`` (t0 ≤ t ≤ the next annotation's time), None when the track ends at t0."""
    if box.next_world_SE3_box is None:
        return None
    span = box.next_timestamp_us - t0_us
    if span <= 0:
        return None
    return interpolate_se3(box.world_SE3_box, box.next_world_SE3_box, (t_us - t0_us) / span)


def points_in_box(index: PointGrid, points: np.ndarray, ego_SE3_box: np.ndarray, size_lwh: np.ndarray) -> np.ndarray:
    """Indices of ``points`` (ego frame, indexed by ``index``) inside the box of ``size_lwh``, faces included."""
    half = 0.5 * np.asarray(size_lwh, dtype=np.float64)
    near = index.near(ego_SE3_box[:3, 3], float(np.linalg.norm(half)) + 1e-6)
    if len(near) == 0:
        return near
    local = transform_points(inverse_se3(ego_SE3_box), points[near])
    return near[np.all(np.abs(local) <= half, axis=1)]


def compute_flow_labels(points_ego0: np.ndarray, world_SE3_ego0: np.ndarray, world_SE3_ego1: np.ndarray,
                        t0_us: int, t1_us: int, boxes: list[Box], instance_ids: dict[str, int],
                        options: NuScenesGTOptions) -> dict[str, np.ndarray]:
    """flow (N, 3) float32 total flow t0 → t1 in metres per frame, flow_is_valid, category (AV2 index),
    instance (1 + index of the instance token in the scene's sorted list, 0 = none)."""
    p0 = np.asarray(points_ego0, dtype=np.float64)
    n = len(p0)
    p1 = transform_points(relative_pose(world_SE3_ego1, world_SE3_ego0), p0)   # static: the ego motion
    valid = np.ones(n, dtype=bool)
    category = np.zeros(n, dtype=np.uint8)
    instance = np.zeros(n, dtype=np.int16)
    index = PointGrid(p0) if boxes else None
    ego1_SE3_world = inverse_se3(world_SE3_ego1)
    ego0_SE3_world = inverse_se3(world_SE3_ego0)
    scale = np.array([options.box_scale_lw, options.box_scale_lw, options.box_scale_h])
    for box in boxes:
        inside = points_in_box(index, p0, ego0_SE3_world @ box.world_SE3_box, box.size_lwh * scale)
        if len(inside) == 0:
            continue
        category[inside] = CATEGORY_TO_INDEX[box.av2_category]
        instance[inside] = instance_ids[box.instance_token]
        pose1 = box_pose_at(box, t0_us, t1_us)
        if pose1 is None or box.num_lidar_pts <= options.min_box_points:
            valid[inside] = False
            p1[inside] = transform_points(relative_pose(world_SE3_ego1, world_SE3_ego0), p0[inside])
            continue
        motion = ego1_SE3_world @ pose1 @ inverse_se3(box.world_SE3_box) @ world_SE3_ego0   # ego0 → ego1
        p1[inside] = transform_points(motion, p0[inside])
    return {"flow": (p1 - p0).astype(np.float32), "is_valid": valid, "category": category, "instance": instance}


def keyframe_pair_labels(boxes: dict[str, list[Box]], instance_ids: dict[str, int], options: NuScenesGTOptions,
                         compute=compute_flow_labels):
    """The ``labels`` of a :class:`~deltaflow.data.ingest.frames.LogPlan` whose frames carry their keyframe
    sweep in ``data`` (nuScenes and TruckScenes): keyframes only, as they annotate 2 Hz; the frames between
    get no pair datasets at all. ``boxes``: keyframe sample token → its boxes; ``compute``: the box rule
    (``compute_flow_labels`` or one of its signature)."""
    def labels(cur, nxt, arrays: dict) -> dict | None:
        sweep, nxt_sweep = cur.data, nxt.data
        if not sweep.is_key_frame:
            return None
        out = compute(cur.points, sweep.world_SE3_ego, nxt_sweep.world_SE3_ego, sweep.timestamp_us,
                      nxt_sweep.timestamp_us, boxes.get(sweep.sample_token, []), instance_ids, options)
        return {schema.FLOW: out["flow"], schema.FLOW_IS_VALID: out["is_valid"],
                schema.FLOW_CATEGORY: out["category"], schema.FLOW_INSTANCE: out["instance"],
                schema.EVAL_MASK: ~arrays[schema.GROUND_MASK]}

    return labels
