"""Run with .venv-nuscenes' python (nuscenes-devkit, numpy < 2): what the official devkit reads from a
dataroot, dumped to an .npz that the tests compare with the simulator and with our reader.

    python devkit_dump.py DATAROOT VERSION OUT.npz

Per scene (key prefix ``<scene name>/``), per LIDAR_TOP sample_data in its prev/next chain order
(``sd<i>/``): timestamp, is_key_frame, the points of ``LidarPointCloud.from_file`` (4, N), and the
boxes of ``get_sample_data`` (sensor frame) — centre, wlh, rotation matrix, class name, instance —
and of ``get_boxes`` (global frame, interpolated between samples for sweeps). Also the devkit's
official split lists (``splits/<name>``).
"""
import sys

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils import splits
from nuscenes.utils.data_classes import LidarPointCloud


def boxes_arrays(prefix, boxes, nusc, out):
    out[prefix + "center"] = np.array([b.center for b in boxes]).reshape(-1, 3)
    out[prefix + "wlh"] = np.array([b.wlh for b in boxes]).reshape(-1, 3)
    out[prefix + "rotation"] = np.array([b.rotation_matrix for b in boxes]).reshape(-1, 3, 3)
    out[prefix + "name"] = np.array([b.name for b in boxes], dtype=str)
    out[prefix + "instance"] = np.array([nusc.get("sample_annotation", b.token)["instance_token"] for b in boxes],
                                        dtype=str)


def main(dataroot, version, out_path):
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    out = {}
    for name in ("train", "val", "mini_train", "mini_val"):
        out[f"splits/{name}"] = np.array(getattr(splits, name), dtype=str)
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        token = sample["data"]["LIDAR_TOP"]
        i = 0
        while token:
            sd = nusc.get("sample_data", token)
            p = f"{scene['name']}/sd{i}/"
            out[p + "timestamp"] = np.array(sd["timestamp"])
            out[p + "is_key_frame"] = np.array(sd["is_key_frame"])
            out[p + "points"] = LidarPointCloud.from_file(nusc.get_sample_data_path(token)).points
            path, boxes, _ = nusc.get_sample_data(token)
            boxes_arrays(p + "sensor_boxes/", boxes, nusc, out)
            boxes_arrays(p + "global_boxes/", nusc.get_boxes(token), nusc, out)
            token = sd["next"]
            i += 1
        out[f"{scene['name']}/num_sweeps"] = np.array(i)
    np.savez(out_path, **out)


if __name__ == "__main__":
    main(*sys.argv[1:4])
