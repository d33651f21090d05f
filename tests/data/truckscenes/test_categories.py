"""TruckScenes classes → AV2: every class the devkit knows is mapped, and the rules beyond the name."""
import pytest

from deltaflow.data.truckscenes.categories import TRUCKSCENES_TO_AV2, av2_category


def test_the_map_covers_exactly_the_devkit_classes():
    colormap = pytest.importorskip("truckscenes.utils.colormap", reason="truckscenes-devkit is not installed")
    assert set(TRUCKSCENES_TO_AV2) == set(colormap.get_colormap())     # its 27 classes


def test_truck_classes_and_rider_rule():
    assert av2_category("vehicle.truck") == "TRUCK"
    assert av2_category("vehicle.trailer") == "VEHICULAR_TRAILER"
    assert av2_category("vehicle.ego_trailer") == "NONE"
    assert av2_category("vehicle.train") == "RAILED_VEHICLE"
    assert av2_category("static_object.traffic_sign") == "SIGN"
    assert av2_category("vehicle.bicycle", ["cycle.with_rider"]) == "BICYCLIST"
    assert av2_category("vehicle.bicycle", ["cycle.without_rider"]) == "BICYCLE"
    with pytest.raises(ValueError, match="unknown TruckScenes category 'vehicle.spaceship'"):
        av2_category("vehicle.spaceship")


def test_reference_map_differs_where_the_docs_say():
    from deltaflow.data.truckscenes.categories import REFERENCE_TO_AV2

    assert {k: v for k, v in REFERENCE_TO_AV2.items() if TRUCKSCENES_TO_AV2[k] != v} == {
        "animal": "NONE", "human.pedestrian.personal_mobility": "PEDESTRIAN", "vehicle.train": "NONE"}
