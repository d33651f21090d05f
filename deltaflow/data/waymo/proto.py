"""Our own protobuf classes for the subset of Waymo Open's ``dataset.proto``/``label.proto`` we read and write.

The field numbers, types and package name (``waymo.open_dataset``) follow the published schema (read
from the descriptors of the official ``waymo-open-dataset`` wheel, 1.6.x), so bytes we write parse
with the official classes and the official files parse with ours. Messages and fields we do not
need (cameras, projections, segmentation, map features…) are left out: protobuf keeps them as
unknown fields on read. Built at import time from a ``FileDescriptorProto`` in a private pool, so
it works with any protobuf ≥ 4 and never clashes with the official classes in one process.
"""
from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "waymo.open_dataset"
_F = descriptor_pb2.FieldDescriptorProto
_T = {"double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "int64": _F.TYPE_INT64, "int32": _F.TYPE_INT32,
      "string": _F.TYPE_STRING, "bytes": _F.TYPE_BYTES, "msg": _F.TYPE_MESSAGE, "enum": _F.TYPE_ENUM}
_L = {"opt": _F.LABEL_OPTIONAL, "rep": _F.LABEL_REPEATED}

# message → [(number, name, label, type, type name for msg/enum, packed)]; proto2 as published
# (MatrixFloat.data and MatrixInt32.data are declared packed there).
_MESSAGES = {
    "LaserName": [],                       # holds only the enum Name
    "MatrixShape": [(1, "dims", "rep", "int32", None, False)],
    "MatrixFloat": [(1, "data", "rep", "float", None, True), (2, "shape", "opt", "msg", "MatrixShape", False)],
    "MatrixInt32": [(1, "data", "rep", "int32", None, True), (2, "shape", "opt", "msg", "MatrixShape", False)],
    "Transform": [(1, "transform", "rep", "double", None, False)],
    "Vector3d": [(1, "x", "opt", "double", None, False), (2, "y", "opt", "double", None, False),
                 (3, "z", "opt", "double", None, False)],
    "Polygon2dProto": [(1, "x", "rep", "double", None, False), (2, "y", "rep", "double", None, False),
                       (3, "id", "opt", "string", None, False)],
    "LaserCalibration": [(1, "name", "opt", "enum", "LaserName.Name", False),
                         (2, "beam_inclinations", "rep", "double", None, False),
                         (3, "beam_inclination_min", "opt", "double", None, False),
                         (4, "beam_inclination_max", "opt", "double", None, False),
                         (5, "extrinsic", "opt", "msg", "Transform", False)],
    "Context": [(1, "name", "opt", "string", None, False),
                (3, "laser_calibrations", "rep", "msg", "LaserCalibration", False)],
    "RangeImage": [(2, "range_image_compressed", "opt", "bytes", None, False),
                   (3, "camera_projection_compressed", "opt", "bytes", None, False),
                   (4, "range_image_pose_compressed", "opt", "bytes", None, False),
                   (5, "range_image_flow_compressed", "opt", "bytes", None, False),
                   (6, "segmentation_label_compressed", "opt", "bytes", None, False)],
    "Laser": [(1, "name", "opt", "enum", "LaserName.Name", False), (2, "ri_return1", "opt", "msg", "RangeImage", False),
              (3, "ri_return2", "opt", "msg", "RangeImage", False)],
    "Label": [(1, "box", "opt", "msg", "Label.Box", False), (2, "metadata", "opt", "msg", "Label.Metadata", False),
              (3, "type", "opt", "enum", "Label.Type", False), (4, "id", "opt", "string", None, False),
              (7, "num_lidar_points_in_box", "opt", "int32", None, False),
              (13, "num_top_lidar_points_in_box", "opt", "int32", None, False)],
    "Frame": [(1, "context", "opt", "msg", "Context", False), (2, "timestamp_micros", "opt", "int64", None, False),
              (3, "pose", "opt", "msg", "Transform", False), (5, "lasers", "rep", "msg", "Laser", False),
              (6, "laser_labels", "rep", "msg", "Label", False),
              (7, "no_label_zones", "rep", "msg", "Polygon2dProto", False),
              (11, "map_pose_offset", "opt", "msg", "Vector3d", False)],
}
_NESTED = {
    "Label": {"Box": [(1, "center_x", "opt", "double", None, False), (2, "center_y", "opt", "double", None, False),
                      (3, "center_z", "opt", "double", None, False), (4, "width", "opt", "double", None, False),
                      (5, "length", "opt", "double", None, False), (6, "height", "opt", "double", None, False),
                      (7, "heading", "opt", "double", None, False)],
              "Metadata": [(1, "speed_x", "opt", "double", None, False), (2, "speed_y", "opt", "double", None, False),
                           (3, "accel_x", "opt", "double", None, False), (4, "accel_y", "opt", "double", None, False),
                           (5, "speed_z", "opt", "double", None, False), (6, "accel_z", "opt", "double", None, False)]},
}
_ENUMS = {  # message holding the enum → (enum name, values)
    "LaserName": ("Name", [("UNKNOWN", 0), ("TOP", 1), ("FRONT", 2), ("SIDE_LEFT", 3), ("SIDE_RIGHT", 4), ("REAR", 5)]),
    "Label": ("Type", [("TYPE_UNKNOWN", 0), ("TYPE_VEHICLE", 1), ("TYPE_PEDESTRIAN", 2), ("TYPE_SIGN", 3),
                       ("TYPE_CYCLIST", 4)]),
}

LASER_TOP = 1
TYPE_UNKNOWN, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_CYCLIST = range(5)


def _add_fields(msg, fields) -> None:
    for number, name, label, typ, type_name, packed in fields:
        f = msg.field.add(name=name, number=number, label=_L[label], type=_T[typ])
        if type_name is not None:
            f.type_name = f".{PACKAGE}.{type_name}"
        if packed:
            f.options.packed = True


def _build():
    fd = descriptor_pb2.FileDescriptorProto(name="deltaflow/waymo_subset.proto", package=PACKAGE, syntax="proto2")
    for name, fields in _MESSAGES.items():
        msg = fd.message_type.add(name=name)
        _add_fields(msg, fields)
        for nested, nfields in _NESTED.get(name, {}).items():
            _add_fields(msg.nested_type.add(name=nested), nfields)
        if name in _ENUMS:
            enum_name, values = _ENUMS[name]
            enum = msg.enum_type.add(name=enum_name)
            for vname, number in values:
                enum.value.add(name=vname, number=number)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    file_desc = pool.FindFileByName(fd.name)
    return {name: message_factory.GetMessageClass(file_desc.message_types_by_name[name])
            for name in _MESSAGES}


_CLASSES = _build()
Frame = _CLASSES["Frame"]
Label = _CLASSES["Label"]
MatrixFloat = _CLASSES["MatrixFloat"]
MatrixInt32 = _CLASSES["MatrixInt32"]
RangeImage = _CLASSES["RangeImage"]
LaserCalibration = _CLASSES["LaserCalibration"]
