"""ZOD object classes → AV2 categories (the table of docs/zod.md).

The reference writes no labels for ZOD, so it has no class map; this one is ours. ZOD names a class and,
for vehicles and vulnerable vehicles, a type; a ridden cycle (``with_rider``) is AV2's rider class. Classes
AV2 has no counterpart for (poles, beacons, signals, traffic guides, barriers, unclear objects) are NONE.
``MOVABLE`` are the classes whose motion ZOD's single annotated frame cannot tell: their points are not
valid in the keyframe labels (docs/zod.md).
"""
from __future__ import annotations

from deltaflow.categories import CATEGORY_TO_INDEX

VEHICLE_TYPES: dict[str, str] = {
    "Car": "REGULAR_VEHICLE", "Van": "REGULAR_VEHICLE", "Truck": "TRUCK", "Bus": "BUS",
    "Trailer": "VEHICULAR_TRAILER", "TramTrain": "RAILED_VEHICLE", "HeavyEquip": "LARGE_VEHICLE",
    "Emergency": "REGULAR_VEHICLE", "Other": "LARGE_VEHICLE",
}
# vulnerable vehicle type → (AV2 without a rider, AV2 with one)
VULNERABLE_TYPES: dict[str, tuple[str, str]] = {
    "Bicycle": ("BICYCLE", "BICYCLIST"), "Motorcycle": ("MOTORCYCLE", "MOTORCYCLIST"),
    "Stroller": ("STROLLER", "STROLLER"), "Wheelchair": ("WHEELCHAIR", "WHEELCHAIR"),
    "PersonalTransporter": ("WHEELED_DEVICE", "WHEELED_RIDER"), "Other": ("WHEELED_DEVICE", "WHEELED_RIDER"),
}
PLAIN_CLASSES: dict[str, str] = {
    "Pedestrian": "PEDESTRIAN", "Animal": "ANIMAL", "TrafficSign": "SIGN", "PoleObject": "NONE",
    "TrafficBeacon": "NONE", "TrafficSignal": "NONE", "TrafficGuide": "NONE", "DynamicBarrier": "NONE",
    "Unclear": "NONE", "Inconclusive": "NONE",
}
MOVABLE = frozenset({"Vehicle", "VulnerableVehicle", "Pedestrian", "Animal", "Unclear", "Inconclusive"})
CLASSES = ("Vehicle", "VulnerableVehicle", *PLAIN_CLASSES)

assert set(VEHICLE_TYPES.values()) | {c for pair in VULNERABLE_TYPES.values() for c in pair} \
    | set(PLAIN_CLASSES.values()) <= set(CATEGORY_TO_INDEX)


def av2_category(name: str, object_type: str | None = None, with_rider: bool | None = None) -> str:
    """AV2 category of a ZOD class, its type and its rider flag; an unknown class or type is an error
    (a missing type: the class's most common one, Car or Bicycle)."""
    if name == "Vehicle":
        table, key = VEHICLE_TYPES, object_type or "Car"
    elif name == "VulnerableVehicle":
        table, key = VULNERABLE_TYPES, object_type or "Bicycle"
    elif name in PLAIN_CLASSES:
        return PLAIN_CLASSES[name]
    else:
        raise ValueError(f"unknown ZOD class {name!r} (known: {', '.join(CLASSES)})")
    if object_type == "Inconclusive":
        return "NONE"
    if key not in table:
        raise ValueError(f"unknown ZOD {name} type {object_type!r} (known: {', '.join(table)})")
    value = table[key]
    return value if isinstance(value, str) else value[bool(with_rider)]
