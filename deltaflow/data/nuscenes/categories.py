"""nuScenes classes → AV2 categories (the table of docs/nuscenes.md).

The reference's map, with two changes where nuScenes says more than its class name:

* ``vehicle.bicycle`` / ``vehicle.motorcycle`` with the attribute ``cycle.with_rider`` are
  BICYCLIST / MOTORCYCLIST (AV2 tells a ridden cycle from a parked one; the reference does not);
* ``human.pedestrian.personal_mobility`` (a person upright on a skateboard, scooter or segway, the
  box holding both) is WHEELED_RIDER, AV2's "person riding a wheeled device" (the reference: PEDESTRIAN).

Classes with no AV2 counterpart (barrier, debris, pushable_pullable, bicycle_rack) are NONE: their
points keep the box's motion and instance but count as background.
"""
from __future__ import annotations

from deltaflow.categories import CATEGORY_TO_INDEX

NUSCENES_TO_AV2: dict[str, str] = {
    "animal": "ANIMAL",
    "human.pedestrian.adult": "PEDESTRIAN",
    "human.pedestrian.child": "PEDESTRIAN",
    "human.pedestrian.construction_worker": "PEDESTRIAN",
    "human.pedestrian.personal_mobility": "WHEELED_RIDER",
    "human.pedestrian.police_officer": "PEDESTRIAN",
    "human.pedestrian.stroller": "STROLLER",
    "human.pedestrian.wheelchair": "WHEELCHAIR",
    "movable_object.barrier": "NONE",
    "movable_object.debris": "NONE",
    "movable_object.pushable_pullable": "NONE",
    "movable_object.trafficcone": "CONSTRUCTION_CONE",
    "static_object.bicycle_rack": "NONE",
    "vehicle.bicycle": "BICYCLE",
    "vehicle.bus.bendy": "ARTICULATED_BUS",
    "vehicle.bus.rigid": "BUS",
    "vehicle.car": "REGULAR_VEHICLE",
    "vehicle.construction": "LARGE_VEHICLE",
    "vehicle.emergency.ambulance": "LARGE_VEHICLE",
    "vehicle.emergency.police": "REGULAR_VEHICLE",
    "vehicle.motorcycle": "MOTORCYCLE",
    "vehicle.trailer": "VEHICULAR_TRAILER",
    "vehicle.truck": "TRUCK",
}
WITH_RIDER = "cycle.with_rider"
RIDDEN: dict[str, str] = {"vehicle.bicycle": "BICYCLIST", "vehicle.motorcycle": "MOTORCYCLIST"}

assert set(NUSCENES_TO_AV2.values()) <= set(CATEGORY_TO_INDEX)


def av2_category(name: str, attributes: list[str] | tuple[str, ...] = ()) -> str:
    """AV2 category of a nuScenes class name and its attribute names; an unknown class is an error."""
    if name not in NUSCENES_TO_AV2:
        raise ValueError(f"unknown nuScenes category {name!r} (known: the 23 classes of v1.0, see docs/nuscenes.md)")
    if name in RIDDEN and WITH_RIDER in attributes:
        return RIDDEN[name]
    return NUSCENES_TO_AV2[name]
