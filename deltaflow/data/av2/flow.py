"""Ground-truth scene flow for a sweep pair (t, t+1), equal to av2's ``Flow.from_sweep_pair``.

Per point of sweep t (ego frame at t): static points follow the ego motion (T·p − p, T =
ego1_SE3_ego0); points in a cuboid whose track also has a cuboid at t+1 follow that cuboid's rigid
motion (c1_SE3_c0 = ego1_SE3_obj1 · inv(ego0_SE3_obj0), both in their own ego frame, so the result is
the total flow "point at t+1 in ego1 coordinates − point at t in ego0 coordinates") and take its
category and instance; points in a cuboid without a successor are not valid. Boxes are grown by
0.2 m in length and width (av2 BOUNDING_BOX_EXPANSION), tested in file order (later boxes overwrite
earlier ones), and boxes with ``num_interior_pts == 0`` are dropped (the av2 loader; the 2024 bucketed
label script keeps them — ``drop_empty_boxes=False`` reproduces that, 11 points differ on the sample).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.config import StrictModel
from deltaflow.data.av2.log import Cuboids
from deltaflow.data.av2.official_f32 import transform_points_f32
from deltaflow.data.point_index import PointGrid
from deltaflow.geometry import ego_flow, inverse_se3, se3_from_rt

# Corner order of av2's Cuboid.vertices_m (the interior test uses corners 1, 2, 3, 6).
_UNIT_CORNERS = np.array(
    [[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]],
    dtype=np.float64,
)


class GTOptions(StrictModel):
    """How labels are computed; recorded in each file's ``gt_options`` attribute."""

    # "official": ego motion, rigid flow and the map ground test use av2's float32 arithmetic, so the
    # labels equal the official ones (static flow differs from float64 by up to 0.84 mm on the sample).
    # "float64": everything in float64. The model's ego compensation is float64 in both cases.
    arithmetic: Literal["official", "float64"] = "official"
    box_growth_m: float = 0.2            # added to length and width (av2 BOUNDING_BOX_EXPANSION)
    drop_empty_boxes: bool = True        # av2 loader drops boxes with num_interior_pts == 0
    ground_threshold_m: float = 0.3
    allow_missing_annotations: bool = False  # missing annotations.feather = "no objects" (else an error)
    # HiMo velocity-aware growth (off by default): a box whose corners move more than himo_min_move_m
    # between t and t+1 (measured in the city frame, ego motion removed) grows its length by
    # box_growth_m + min(move / 2, himo_max_extra_m) and its width and height by box_growth_m.
    himo: bool = False
    himo_min_move_m: float = 0.04
    himo_max_extra_m: float = 2.0


@dataclass
class AV2PairLabels:
    """Ground truth of one AV2 sweep pair (numpy), as preprocessing writes it; a training batch carries
    the torch form, ``deltaflow.data.batch.FlowLabels``."""

    flow_total: np.ndarray     # (N, 3) float32 metres per frame, ego motion included
    is_valid: np.ndarray       # (N,) bool
    category: np.ndarray       # (N,) uint8 AV2 index
    instance: np.ndarray       # (N,) int16, 1 + index into the log's sorted track list, 0 = none


def cuboid_poses(c: Cuboids) -> np.ndarray:
    """(K, 4, 4) float64 ego_SE3_object, rotations from scipy as in av2 (``quat_to_mat``)."""
    if len(c) == 0:
        return np.zeros((0, 4, 4))
    R = Rotation.from_quat(c.quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    return se3_from_rt(R, c.translation)


def interior_indices(points: np.ndarray, ego_SE3_obj: np.ndarray, size_lwh: np.ndarray,
                     index: PointGrid | None = None) -> np.ndarray:
    """Sorted indices of the points inside one cuboid, with av2's exact arithmetic
    (``compute_interior_points_mask``)."""
    corners_obj = (size_lwh / 2.0) * _UNIT_CORNERS
    corners = corners_obj @ ego_SE3_obj[:3, :3].T + ego_SE3_obj[:3, 3]
    # Conservative pre-filter (half diagonal + 1 cm): it only skips points that cannot pass the test.
    reach = 0.5 * float(np.linalg.norm(size_lwh)) + 0.01
    centre = ego_SE3_obj[:3, 3]
    if index is None:
        near = np.flatnonzero((np.abs(points - centre) <= reach).all(axis=1))
    else:
        near = index.near(centre, reach)
    if len(near) == 0:
        return near
    edges_from = np.stack((corners[6], corners[3], corners[1]))
    ref = corners[2]
    uvw = ref - edges_from
    sim_points = points[near] @ uvw.T
    sim_ref = uvw @ ref
    sim_corners = np.diag(uvw @ edges_from.T)
    a = (sim_ref <= sim_points) & (sim_points <= sim_corners)
    b = (sim_ref >= sim_points) & (sim_points >= sim_corners)
    return near[(a | b).all(axis=1)]


def box_motion_m(city_SE3_obj0: np.ndarray, city_SE3_obj1: np.ndarray, size_lwh: np.ndarray) -> float:
    """Largest displacement of the box's corners from t to t+1 in the city frame (per-corner norms).

    The displacement of a point under the box's rigid motion is affine in the point, so its norm is
    largest at a corner: this is the largest motion of any point of the box. Rotation is included (a
    turning car's front corners move more than its centre) and ego motion is not (both poses are in
    the city frame), unlike a norm of ego-frame centre offsets.
    """
    corners = (size_lwh / 2.0) * _UNIT_CORNERS
    p0 = corners @ city_SE3_obj0[:3, :3].T + city_SE3_obj0[:3, 3]
    p1 = corners @ city_SE3_obj1[:3, :3].T + city_SE3_obj1[:3, 3]
    return float(np.linalg.norm(p1 - p0, axis=1).max())


def usable_cuboids(c: Cuboids, options: GTOptions) -> Cuboids:
    if options.drop_empty_boxes and c.num_interior_pts is not None and len(c):
        return c.select(c.num_interior_pts > 0)
    return c


def compute_flow_labels(
    points_ego0: np.ndarray,
    cuboids0: Cuboids,
    cuboids1: Cuboids,
    ego1_SE3_ego0: np.ndarray,
    track_to_instance: dict[str, int],
    options: GTOptions,
    city_SE3_ego0: np.ndarray | None = None,
    city_SE3_ego1: np.ndarray | None = None,
) -> AV2PairLabels:
    """Labels for the points of sweep t. ``ego1_SE3_ego0`` is float32 (official arithmetic, from
    :func:`official_f32.ego1_SE3_ego0_f32`) or float64; the city poses are needed only with HiMo."""
    points = np.asarray(points_ego0, dtype=np.float32)
    n = len(points)
    if ego1_SE3_ego0.dtype == np.float32:
        rigid = transform_points_f32(ego1_SE3_ego0, points) - points
    else:
        rigid = ego_flow(ego1_SE3_ego0, points)
    flow = rigid.astype(np.float32, copy=True)
    is_valid = np.ones(n, dtype=bool)
    category = np.zeros(n, dtype=np.uint8)
    instance = np.zeros(n, dtype=np.int16)

    c0 = usable_cuboids(cuboids0, options)
    c1 = usable_cuboids(cuboids1, options)
    T0 = cuboid_poses(c0)
    T1 = cuboid_poses(c1)
    # Like av2's dict(zip(uuids, cuboids)): the last box of a track wins.
    next_of = {str(u): i for i, u in enumerate(c1.track_uuid)}
    index = PointGrid(points) if len(c0) else None
    if options.himo and (city_SE3_ego0 is None or city_SE3_ego1 is None):
        raise ValueError("HiMo box growth needs city_SE3_ego0 and city_SE3_ego1")
    for k in range(len(c0)):
        uuid = str(c0.track_uuid[k])
        size = c0.size_lwh[k].copy()
        j = next_of.get(uuid)
        size[:2] += options.box_growth_m
        if options.himo and j is not None:
            move = box_motion_m(city_SE3_ego0 @ T0[k], city_SE3_ego1 @ T1[j], c0.size_lwh[k])
            if move > options.himo_min_move_m:
                size[0] += min(move / 2.0, options.himo_max_extra_m)
                size[2] += options.box_growth_m
        inside = interior_indices(points, T0[k], size, index)  # sorted, as av2's boolean mask orders them
        if len(inside) == 0:
            continue
        name = str(c0.category[k])
        if name not in CATEGORY_TO_INDEX:
            raise ValueError(f"unknown AV2 category {name!r} for track {uuid}")
        category[inside] = CATEGORY_TO_INDEX[name]
        instance[inside] = track_to_instance[uuid]
        if j is None:
            is_valid[inside] = False
        else:
            c1_SE3_c0 = T1[j] @ inverse_se3(T0[k])
            obj = points[inside]
            moved = obj @ c1_SE3_c0[:3, :3].T + c1_SE3_c0[:3, 3]
            flow[inside] = moved.astype(np.float32) - obj
    return AV2PairLabels(flow, is_valid, category, instance)
