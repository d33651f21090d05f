"""The keyframe labels of a ZOD sequence (``--labels keyframe``; the reference writes none).

ZOD annotates one frame per sequence (its keyframe) with 3D boxes and no motion: no velocity and no
track to a next box. So the pair (keyframe, next frame) gets what the boxes do tell: every point moves
with the ego motion (the static world), points in a box of a movable class (vehicles, vulnerable
vehicles, pedestrians, animals, unclear objects: parked or moving, ZOD cannot say) are not valid, and
so are points of a box holding ≤ ``min_box_points`` of them. Each box gives its points its AV2 category
(:mod:`.categories`) and its instance (1 + the box's position among the sequence's sorted uuids). Boxes are
tested grown by ``box_scale_lw`` in length and width, ``box_scale_h`` in height, faces included; a
later box overwrites an earlier one.
"""
from __future__ import annotations

import numpy as np

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data import schema
from deltaflow.data.nuscenes.flow import NuScenesGTOptions, points_in_box
from deltaflow.data.point_index import PointGrid
from deltaflow.data.zod.categories import MOVABLE, av2_category
from deltaflow.data.zod.sensors import ObjectBox
from deltaflow.geometry import transform_points


def keyframe_flow_labels(points: np.ndarray, ego_motion: np.ndarray, boxes: list[ObjectBox], frame_SE3_key: np.ndarray,
                         instance_ids: dict[str, int], options: NuScenesGTOptions) -> dict[str, np.ndarray]:
    """flow (N, 3) float32 in metres per frame, is_valid, category (AV2 index), instance of the keyframe's
    points (LiDAR frame); ``frame_SE3_key`` moves the boxes from the keyframe time to the frame's."""
    p0 = np.asarray(points, dtype=np.float64)
    flow = transform_points(ego_motion, p0) - p0
    valid = np.ones(len(p0), dtype=bool)
    category = np.zeros(len(p0), dtype=np.uint8)
    instance = np.zeros(len(p0), dtype=np.int16)
    index = PointGrid(p0) if boxes else None
    scale = np.array([options.box_scale_lw, options.box_scale_lw, options.box_scale_h])
    for box in boxes:
        inside = points_in_box(index, p0, frame_SE3_key @ box.lidar_SE3_box, box.size_lwh * scale)
        category[inside] = CATEGORY_TO_INDEX[av2_category(box.name, box.object_type, box.with_rider)]
        instance[inside] = instance_ids[box.uuid]
        if box.name in MOVABLE or box.unclear or len(inside) <= options.min_box_points:
            valid[inside] = False
    return {"flow": flow.astype(np.float32), "is_valid": valid, "category": category, "instance": instance}


def keyframe_pair_labels(key_index: int, boxes: list[ObjectBox], frame_SE3_key: np.ndarray, options: NuScenesGTOptions):
    """The ``labels`` of a :class:`~deltaflow.data.ingest.frames.LogPlan` whose frames carry their position in
    ``data``: the keyframe's pair gets the box labels, every other pair its ego motion only."""
    instance_ids = {u: i + 1 for i, u in enumerate(sorted({b.uuid for b in boxes}))}

    def labels(cur, nxt, arrays: dict) -> dict:
        if cur.data != key_index:
            return {}
        out = keyframe_flow_labels(cur.points, arrays[schema.EGO_MOTION], boxes, frame_SE3_key, instance_ids, options)
        return {schema.FLOW: out["flow"], schema.FLOW_IS_VALID: out["is_valid"], schema.FLOW_CATEGORY: out["category"],
                schema.FLOW_INSTANCE: out["instance"], schema.EVAL_MASK: ~arrays[schema.GROUND_MASK]}

    return labels
