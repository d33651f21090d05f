"""The nuScenes-schema JSON tables of a simulated dataroot, shared by ``nuscenes_writer`` and
``truckscenes_writer`` (MAN TruckScenes keeps nuScenes' schema and class names): deterministic tokens,
the class and attribute vocabulary, and the records both write the same way — samples, ego poses,
calibrations, sample_data chains, box annotations and scenes.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from deltaflow.atomic_write import write_text

# Simulator categories → (nuScenes class, attributes besides the motion state). BOLLARD has no class.
SIM_TO_NUSCENES: dict[str, tuple[str, tuple[str, ...]]] = {
    "REGULAR_VEHICLE": ("vehicle.car", ()),
    "LARGE_VEHICLE": ("vehicle.construction", ()),
    "BUS": ("vehicle.bus.rigid", ()),
    "BOX_TRUCK": ("vehicle.truck", ()),
    "PEDESTRIAN": ("human.pedestrian.adult", ()),
    "BICYCLIST": ("vehicle.bicycle", ("cycle.with_rider",)),
    "MOTORCYCLIST": ("vehicle.motorcycle", ("cycle.with_rider",)),
    "WHEELED_DEVICE": ("human.pedestrian.personal_mobility", ()),
    "CONSTRUCTION_CONE": ("movable_object.trafficcone", ()),
}
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def token(*parts) -> str:
    """A stable token for ``parts`` (the same simulation writes the same tables)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def quat_wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return (q if q[0] >= 0 else -q).tolist()


def box_attributes(log, a: int, k: int) -> list[str]:
    """The nuScenes attributes of agent ``a`` at sweep ``k``: its class's, and its motion state."""
    agent = log.scene.agents[a]
    _, extra = SIM_TO_NUSCENES[agent.category]
    t = log.time_s(k)
    dt = 0.05
    p0, _ = agent.trajectory.at(max(t - dt, 0.0))
    p1, _ = agent.trajectory.at(t + dt)
    moving = float(np.linalg.norm(p1 - p0)) / (t + dt - max(t - dt, 0.0)) > 0.2
    if agent.category in ("PEDESTRIAN", "WHEELED_DEVICE"):
        state = ["pedestrian.moving" if moving else "pedestrian.standing"]
    elif agent.category == "CONSTRUCTION_CONE":
        state = []
    elif agent.category in ("BICYCLIST", "MOTORCYCLIST"):
        state = []
    else:
        state = ["vehicle.moving" if moving else ("vehicle.parked" if agent.trajectory.is_static else "vehicle.stopped")]
    return list(extra) + state


class SceneTables:
    """The JSON tables ``names`` of one dataroot, filled scene by scene; the vocabulary tables (classes
    ``categories``, attributes, visibility, the LiDARs ``channels``) are filled here."""

    def __init__(self, names: Iterable[str], categories: Iterable[str], channels: Iterable[str]):
        self.t: dict[str, list[dict]] = {name: [] for name in names}
        for name in categories:
            self.t["category"].append({"token": token("category", name), "name": name, "description": name})
        for name in ATTRIBUTES:
            self.t["attribute"].append({"token": token("attribute", name), "name": name, "description": name})
        for tok, level in VISIBILITY:
            self.t["visibility"].append({"token": tok, "level": level, "description": f"visibility {level}"})
        for name in channels:
            self.t["sensor"].append({"token": token("sensor", name), "channel": name, "modality": "lidar"})

    def add_samples(self, name: str, stamps: list[int], keyframe_every: int) -> tuple[list[int], list[str]]:
        """One sample per keyframe (every ``keyframe_every``th sweep), chained; their sweep positions and tokens."""
        keys = list(range(0, len(stamps), keyframe_every))
        sample_tokens = [token(name, "sample", k) for k in keys]
        for j, k in enumerate(keys):
            self.t["sample"].append({"token": sample_tokens[j], "timestamp": stamps[k],
                                     "scene_token": token(name, "scene"), "prev": sample_tokens[j - 1] if j else "",
                                     "next": sample_tokens[j + 1] if j + 1 < len(keys) else ""})
        return keys, sample_tokens

    def add_ego_pose(self, tok: str, stamp: int, pose: np.ndarray) -> None:
        self.t["ego_pose"].append({"token": tok, "timestamp": stamp, "rotation": quat_wxyz(pose[:3, :3]),
                                   "translation": pose[:3, 3].tolist()})

    def add_calibrated_sensor(self, tok: str, channel: str, ego_SE3_sensor: np.ndarray) -> None:
        self.t["calibrated_sensor"].append({"token": tok, "sensor_token": token("sensor", channel),
                                            "translation": ego_SE3_sensor[:3, 3].tolist(),
                                            "rotation": quat_wxyz(ego_SE3_sensor[:3, :3]), "camera_intrinsic": []})

    def add_sample_data(self, sd_tokens: list[str], i: int, sample_tokens: list[str], keyframe_every: int,
                        ego_token: str, cs_token: str, stamp: int, rel: str) -> None:
        """Sweep ``i`` of a chain ``sd_tokens``, its point file ``rel``; it belongs to its own keyframe's
        sample, else to the next one's (the devkit interpolates boxes from the previous sample to it)."""
        owner = min(-(-i // keyframe_every), len(sample_tokens) - 1)
        self.t["sample_data"].append({
            "token": sd_tokens[i], "sample_token": sample_tokens[owner], "ego_pose_token": ego_token,
            "calibrated_sensor_token": cs_token, "timestamp": stamp, "fileformat": "pcd",
            "is_key_frame": i % keyframe_every == 0, "height": 0, "width": 0, "filename": rel,
            "prev": sd_tokens[i - 1] if i else "", "next": sd_tokens[i + 1] if i + 1 < len(sd_tokens) else ""})

    def add_annotations(self, name: str, log, keys: list[int], sample_tokens: list[str]) -> None:
        """A box per agent and keyframe with a return in it, chained per instance, and the instances."""
        per_agent: dict[int, list[dict]] = {}
        for j, k in enumerate(keys):
            ego_poses, lwh = log.agent_boxes(k)
            counts = log.num_interior_points(k)
            for a, agent in enumerate(log.scene.agents):
                if agent.category not in SIM_TO_NUSCENES or counts[a] == 0:
                    continue       # no nuScenes class, or nothing seen: not annotated (as nuScenes)
                box = log.city_SE3_ego[k] @ ego_poses[a]
                per_agent.setdefault(a, []).append({
                    "token": token(name, "ann", a, k), "sample_token": sample_tokens[j],
                    "instance_token": token(name, "instance", a), "visibility_token": "4",
                    "attribute_tokens": [token("attribute", x) for x in box_attributes(log, a, k)],
                    "translation": box[:3, 3].tolist(), "size": [lwh[a, 1], lwh[a, 0], lwh[a, 2]],
                    "rotation": quat_wxyz(box[:3, :3]), "num_lidar_pts": int(counts[a]), "num_radar_pts": 0})
        for a, anns in per_agent.items():
            for m, ann in enumerate(anns):
                ann["prev"] = anns[m - 1]["token"] if m else ""
                ann["next"] = anns[m + 1]["token"] if m + 1 < len(anns) else ""
                self.t["sample_annotation"].append(ann)
            category = SIM_TO_NUSCENES[log.scene.agents[a].category][0]
            self.t["instance"].append({"token": token(name, "instance", a), "category_token": token("category", category),
                                       "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                       "last_annotation_token": anns[-1]["token"]})

    def add_scene_record(self, name: str, log, sample_tokens: list[str]) -> None:
        self.t["scene"].append({"token": token(name, "scene"), "name": name,
                                "description": f"simulated street ({log.log_id})", "log_token": token(name, "log"),
                                "nbr_samples": len(sample_tokens), "first_sample_token": sample_tokens[0],
                                "last_sample_token": sample_tokens[-1]})

    def write(self, root: Path, version: str) -> None:
        for name, rows in self.t.items():
            write_text(root / version / f"{name}.json", json.dumps(rows, indent=0))
