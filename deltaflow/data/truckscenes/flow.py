"""The reference's keyframe labels (``--box-flow reference``, OpenSceneFlow ``extract_truckscenes.py``).

Each box moves by the devkit's ``box_velocity`` (world; centre difference over the prev and next
annotations, no rotation; ``Box.velocity``) turned into the keyframe's ego frame, times Δt = the time
from the keyframe sweep to the next sweep. Its test box is grown by |v|·Δt/2 in length and 0.2 m in
height, then × ``box_scale_lw`` (the devkit's ``wlh_factor``, 1.1) in all three sizes. A point's flow is
the ego flow plus the box's v·Δt (in the keyframe's ego frame); where boxes overlap the larger |v·Δt|
wins, and only a winning box gives its instance (a standing box none). Boxes without a velocity are
skipped (their points stay valid background); a box holding ≤ ``min_box_points`` points of the merged
cloud makes its points not valid. Every box with a velocity sets its class (the reference's map, a
later box overwriting). The other rule, ``next-box``, is :func:`deltaflow.data.nuscenes.flow.compute_flow_labels`.
"""
from __future__ import annotations

import numpy as np

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.nuscenes.flow import NuScenesGTOptions, points_in_box
from deltaflow.data.nuscenes.tables import Box
from deltaflow.data.point_index import PointGrid
from deltaflow.data.truckscenes.categories import REFERENCE_TO_AV2
from deltaflow.geometry import inverse_se3, relative_pose, transform_points

HEIGHT_GROWTH_M = 0.2      # the reference's: truck tops lose returns


def reference_flow_labels(points_ego0: np.ndarray, world_SE3_ego0: np.ndarray, world_SE3_ego1: np.ndarray,
                          t0_us: int, t1_us: int, boxes: list[Box], instance_ids: dict[str, int],
                          options: NuScenesGTOptions) -> dict[str, np.ndarray]:
    """As :func:`~deltaflow.data.nuscenes.flow.compute_flow_labels` returns, by the reference's rule."""
    p0 = np.asarray(points_ego0, dtype=np.float64)
    n = len(p0)
    flow = transform_points(relative_pose(world_SE3_ego1, world_SE3_ego0), p0) - p0
    box_flow = np.zeros((n, 3))
    best = np.zeros(n, dtype=np.float32)  # |v·Δt| of the box that gave box_flow (float32 as the reference's)
    valid = np.ones(n, dtype=bool)
    category = np.zeros(n, dtype=np.uint8)
    instance = np.zeros(n, dtype=np.int16)
    dt = (t1_us - t0_us) * 1e-6
    index = PointGrid(p0) if boxes else None
    ego0_R_world = world_SE3_ego0[:3, :3].T
    ego0_SE3_world = inverse_se3(world_SE3_ego0)
    for box in boxes:
        if np.isnan(box.velocity).any():
            continue
        v = ego0_R_world @ box.velocity
        size = box.size_lwh + np.array([np.linalg.norm(v) * dt / 2, 0.0, HEIGHT_GROWTH_M])
        inside = points_in_box(index, p0, ego0_SE3_world @ box.world_SE3_box,
                               size * options.box_scale_lw)
        category[inside] = CATEGORY_TO_INDEX[REFERENCE_TO_AV2[box.category]]
        if len(inside) <= options.min_box_points:
            valid[inside] = False
            continue
        step = v * dt
        wins = inside[np.linalg.norm(step) > best[inside]]
        box_flow[wins] = step
        best[wins] = np.linalg.norm(step)
        instance[wins] = instance_ids[box.instance_token]
    return {"flow": (flow + box_flow).astype(np.float32), "is_valid": valid, "category": category,
            "instance": instance}
