"""ZOD classes → AV2: every class and type the devkit knows has a category; unknown ones are errors."""
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.zod.categories import av2_category


def test_every_class_and_type_maps_into_av2():
    zod = pytest.importorskip("zod", reason="zod==0.8.0 (a test dependency) is not installed")
    from zod.anno import object as devkit

    for name in devkit.OBJECT_CLASSES:
        types = {"Vehicle": devkit.VEHICLE_SUBCLASSES,
                 "VulnerableVehicle": [t for t in devkit.VULNERABLE_VEHICLE_SUBCLASSES if t != "NoRider"]}.get(name, [None])
        for t in types:
            for rider in (None, True, False):
                assert av2_category(name, t, rider) in CATEGORY_TO_INDEX
    assert zod is not None


def test_riders_and_examples():
    assert av2_category("VulnerableVehicle", "Bicycle", True) == "BICYCLIST"
    assert av2_category("VulnerableVehicle", "Bicycle", False) == "BICYCLE"
    assert av2_category("VulnerableVehicle", "PersonalTransporter", True) == "WHEELED_RIDER"
    assert av2_category("Vehicle", "TramTrain") == "RAILED_VEHICLE"
    assert av2_category("TrafficSign") == "SIGN" and av2_category("PoleObject") == "NONE"
    assert av2_category("Vehicle", "Inconclusive") == "NONE"


def test_unknown_class_or_type():
    with pytest.raises(ValueError, match="unknown ZOD class 'Spaceship'"):
        av2_category("Spaceship")
    with pytest.raises(ValueError, match="unknown ZOD Vehicle type 'Hovercraft'"):
        av2_category("Vehicle", "Hovercraft")
