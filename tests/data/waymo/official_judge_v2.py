"""Run with .venv-waymo's python: check our v2 Parquet files against the official v2 component classes.

    python official_judge_v2.py ROOT CONTEXT OUT.npz

Loads ``waymo_open_dataset.v2.perception`` component modules (bypassing the package ``__init__``s,
which import dask and pandas, and with a stand-in ``tensorflow`` module: those modules use it only in
type annotations and tensor properties), compares every column of our files with the official
``Component.schema()`` (name and Arrow type; every key column present), then decodes the TOP rows with
the official formulas of ``official_judge.py`` and writes the same ``f<i>_…`` arrays. Imports nothing
from deltaflow.
"""
import importlib
import sys
import types
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import waymo_open_dataset

sys.path.insert(0, str(Path(__file__).parent))
from official_judge import top_points  # noqa: E402

V2 = Path(list(waymo_open_dataset.__path__)[0]) / "v2"
for name, path in (("waymo_open_dataset.v2", V2), ("waymo_open_dataset.v2.perception", V2 / "perception")):
    pkg = types.ModuleType(name)
    pkg.__path__ = [str(path)]
    sys.modules[name] = pkg
tf = types.ModuleType("tensorflow")
tf.Tensor = object
sys.modules.setdefault("tensorflow", tf)
lidar = importlib.import_module("waymo_open_dataset.v2.perception.lidar")
context = importlib.import_module("waymo_open_dataset.v2.perception.context")
pose = importlib.import_module("waymo_open_dataset.v2.perception.pose")
box = importlib.import_module("waymo_open_dataset.v2.perception.box")
TAG_BY_COMPONENT = {lidar.LiDARComponent: "lidar", lidar.LiDARPoseComponent: "lidar_pose",
                    context.LiDARCalibrationComponent: "lidar_calibration", pose.VehiclePoseComponent: "vehicle_pose",
                    box.LiDARBoxComponent: "lidar_box", lidar.LiDARFlowComponent: "lidar_flow"}


class _Frame:   # the attributes top_points reads, from v2 rows
    def __init__(self, extrinsic, inclinations, world_from_vehicle):
        calib = types.SimpleNamespace(name=1, extrinsic=types.SimpleNamespace(transform=extrinsic),
                                      beam_inclinations=inclinations)
        self.context = types.SimpleNamespace(laser_calibrations=[calib])
        self.pose = types.SimpleNamespace(transform=world_from_vehicle)


def image(row, comp):
    return np.asarray(row[f"[{comp}].range_image_return1.values"], np.float32).reshape(
        row[f"[{comp}].range_image_return1.shape"])


def main(root, ctx, out):
    root = Path(root)
    tables = {}
    for comp, tag in TAG_BY_COMPONENT.items():
        table = pq.read_table(root / tag / f"{ctx}.parquet")
        official = comp.schema()
        for field in table.schema:
            assert field.name in official.names, f"{tag}: column {field.name} not in the official {comp.__name__}"
            assert official.field(field.name).type == field.type, (tag, field.name, field.type)
        keys = [n for n in official.names if n.startswith("key.")]
        assert all(k in table.schema.names for k in keys), (tag, keys)
        tables[tag] = table.to_pylist()
    calib = [r for r in tables["lidar_calibration"] if r["key.laser_name"] == 1][0]
    poses = {r["key.frame_timestamp_micros"]: r for r in tables["vehicle_pose"]}
    by_ts = {tag: {r["key.frame_timestamp_micros"]: r for r in tables[tag] if r["key.laser_name"] == 1}
             for tag in ("lidar", "lidar_pose", "lidar_flow")}
    arrays = {}
    for i, ts in enumerate(sorted(by_ts["lidar"])):
        world_from_vehicle = poses[ts]["[VehiclePoseComponent].world_from_vehicle.transform"]
        frame = _Frame(calib["[LiDARCalibrationComponent].extrinsic.transform"],
                       calib["[LiDARCalibrationComponent].beam_inclination.values"], world_from_vehicle)
        ri = image(by_ts["lidar"][ts], "LiDARComponent")
        flow = image(by_ts["lidar_flow"][ts], "LiDARFlowComponent")
        points, mask = top_points(frame, ri, image(by_ts["lidar_pose"][ts], "LiDARPoseComponent"))
        boxes = [r for r in tables["lidar_box"] if r["key.frame_timestamp_micros"] == ts]
        b = "[LiDARBoxComponent]"
        arrays.update({
            f"f{i}_timestamp_micros": np.int64(ts), f"f{i}_pose": np.array(world_from_vehicle).reshape(4, 4),
            f"f{i}_points": points, f"f{i}_velocity": flow[mask][:, :3], f"f{i}_flow_class": flow[mask][:, 3],
            f"f{i}_label_ids": np.array([r["key.laser_object_id"] for r in boxes]),
            f"f{i}_label_types": np.array([r[f"{b}.type"] for r in boxes], dtype=np.int64),
            f"f{i}_label_boxes": np.array([[r[f"{b}.box.center.{a}"] for a in "xyz"] + [r[f"{b}.box.size.{a}"] for a in "xyz"]
                                           + [r[f"{b}.box.heading"]] for r in boxes]),
        })
    arrays["num_frames"] = np.int64(len(by_ts["lidar"]))
    arrays["components_checked"] = np.array(sorted(TAG_BY_COMPONENT.values()))
    np.savez(out, **arrays)


if __name__ == "__main__":
    main(*sys.argv[1:4])
