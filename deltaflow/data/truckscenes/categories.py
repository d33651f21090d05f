"""MAN TruckScenes classes → AV2 categories (the table of docs/truckscenes.md).

The reference's map (OpenSceneFlow ``ManNamMap``), with the changes deltaflow's nuScenes map makes
where the dataset says more than the class name (``deltaflow/data/nuscenes/categories.py``): ANIMAL
for ``animal``, WHEELED_RIDER for ``human.pedestrian.personal_mobility``, BICYCLIST / MOTORCYCLIST for
a cycle with the attribute ``cycle.with_rider``; and ``vehicle.train`` is AV2's RAILED_VEHICLE (the
reference: NONE). The truck's own trailer (``vehicle.ego_trailer``) is NONE: it keeps its box motion
and instance but counts as background, as in the reference.
"""
from __future__ import annotations

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.nuscenes.categories import NUSCENES_TO_AV2, RIDDEN, WITH_RIDER

TRUCKSCENES_TO_AV2: dict[str, str] = {
    **NUSCENES_TO_AV2,                       # the 23 classes TruckScenes shares with nuScenes
    "static_object.traffic_sign": "SIGN",
    "vehicle.train": "RAILED_VEHICLE",
    "vehicle.other": "NONE",
    "vehicle.ego_trailer": "NONE",
}

# The reference's own map (by class name only), which ``--box-flow reference`` labels with.
REFERENCE_TO_AV2: dict[str, str] = {**TRUCKSCENES_TO_AV2, "animal": "NONE",
                                    "human.pedestrian.personal_mobility": "PEDESTRIAN", "vehicle.train": "NONE"}

assert len(TRUCKSCENES_TO_AV2) == 27 and set(TRUCKSCENES_TO_AV2.values()) <= set(CATEGORY_TO_INDEX)


def av2_category(name: str, attributes: list[str] | tuple[str, ...] = ()) -> str:
    """AV2 category of a TruckScenes class name and its attribute names; an unknown class is an error."""
    if name not in TRUCKSCENES_TO_AV2:
        raise ValueError(f"unknown TruckScenes category {name!r} (known: the 27 classes of v1.0, "
                         f"see docs/truckscenes.md)")
    if name in RIDDEN and WITH_RIDER in attributes:
        return RIDDEN[name]
    return TRUCKSCENES_TO_AV2[name]
