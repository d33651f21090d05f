"""Run with .venv-waymo's python: parse TFRecords with the official ``waymo_open_dataset.dataset_pb2``.

    python official_judge.py SEGMENT.tfrecord OUT.npz

Reads the TFRecord framing itself (lengths only: the CRCs are checked by our reader's tests), parses
each record with the official ``Frame`` class, decodes the TOP first-return range images (zlib +
official ``MatrixFloat``) and converts returns to vehicle-frame points with the formulas of the official
``range_image_utils`` (written out in numpy here: the wheel's versions need TensorFlow). Writes per
frame ``f<i>_<name>`` arrays. Imports nothing from deltaflow.
"""
import struct
import sys
import zlib

import numpy as np
from waymo_open_dataset import dataset_pb2, label_pb2


def records(path):
    with open(path, "rb") as fh:
        while True:
            head = fh.read(12)
            if not head:
                return
            (n,) = struct.unpack("<Q", head[:8])
            data = fh.read(n)
            fh.read(4)
            yield data


def matrix(blob):
    m = dataset_pb2.MatrixFloat()
    m.ParseFromString(zlib.decompress(blob))
    return np.array(m.data, dtype=np.float32).reshape(list(m.shape.dims))


def rotation(roll, pitch, yaw):   # transform_utils.get_rotation_matrix: Rz(yaw) Ry(pitch) Rx(roll)
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    one, zero = np.ones_like(roll), np.zeros_like(roll)
    rx = np.stack([one, zero, zero, zero, cr, -sr, zero, sr, cr], -1).reshape(roll.shape + (3, 3))
    ry = np.stack([cp, zero, sp, zero, one, zero, -sp, zero, cp], -1).reshape(roll.shape + (3, 3))
    rz = np.stack([cy, -sy, zero, sy, cy, zero, zero, zero, one], -1).reshape(roll.shape + (3, 3))
    return rz @ ry @ rx


def top_points(frame, ri, pose_img):
    calib = [c for c in frame.context.laser_calibrations if c.name == dataset_pb2.LaserName.TOP][0]
    h, w = ri.shape[:2]
    extrinsic = np.array(calib.extrinsic.transform).reshape(4, 4)
    inclination = np.array(calib.beam_inclinations)[::-1]            # frame_utils reverses: row 0 = highest
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(w, 0, -1) - 0.5) / w                          # compute_range_image_polar
    azimuth = (ratios * 2.0 - 1.0) * np.pi - az_correction
    rng = ri[..., 0]
    cos_i = np.cos(inclination)[:, None]
    xyz = np.stack([np.cos(azimuth)[None] * cos_i * rng, np.sin(azimuth)[None] * cos_i * rng,
                    np.sin(inclination)[:, None] * rng], -1)          # compute_range_image_cartesian
    xyz = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    R = rotation(pose_img[..., 0].astype(np.float64), pose_img[..., 1].astype(np.float64),
                 pose_img[..., 2].astype(np.float64))
    world = np.einsum("hwij,hwj->hwi", R, xyz) + pose_img[..., 3:6]
    frame_pose = np.array(frame.pose.transform).reshape(4, 4)
    xyz = (world - frame_pose[:3, 3]) @ frame_pose[:3, :3]            # back into the frame's vehicle frame
    mask = rng > 0
    return xyz[mask], mask


def main(path, out):
    arrays = {}
    for i, data in enumerate(records(path)):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data)
        laser = [laser for laser in frame.lasers if laser.name == dataset_pb2.LaserName.TOP][0]
        ri = matrix(laser.ri_return1.range_image_compressed)
        flow = matrix(laser.ri_return1.range_image_flow_compressed)
        pose_img = matrix(laser.ri_return1.range_image_pose_compressed)
        points, mask = top_points(frame, ri, pose_img)
        calib = [c for c in frame.context.laser_calibrations if c.name == dataset_pb2.LaserName.TOP][0]
        labels = list(frame.laser_labels)
        arrays.update({
            f"f{i}_timestamp_micros": np.int64(frame.timestamp_micros),
            f"f{i}_context_name": np.array(frame.context.name),
            f"f{i}_pose": np.array(frame.pose.transform).reshape(4, 4),
            f"f{i}_extrinsic": np.array(calib.extrinsic.transform).reshape(4, 4),
            f"f{i}_beam_inclinations": np.array(calib.beam_inclinations),
            f"f{i}_range_image": ri, f"f{i}_flow_image": flow, f"f{i}_pose_image": pose_img,
            f"f{i}_points": points, f"f{i}_velocity": flow[mask][:, :3], f"f{i}_flow_class": flow[mask][:, 3],
            f"f{i}_label_ids": np.array([lab.id for lab in labels]),
            f"f{i}_label_types": np.array([lab.type for lab in labels], dtype=np.int64),
            f"f{i}_label_type_names": np.array([label_pb2.Label.Type.Name(lab.type) for lab in labels]),
            f"f{i}_label_boxes": np.array([[lab.box.center_x, lab.box.center_y, lab.box.center_z, lab.box.length,
                                            lab.box.width, lab.box.height, lab.box.heading] for lab in labels]),
            f"f{i}_label_num_top_points": np.array([lab.num_top_lidar_points_in_box for lab in labels]),
        })
    arrays["num_frames"] = np.int64(i + 1)
    np.savez(out, **arrays)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
