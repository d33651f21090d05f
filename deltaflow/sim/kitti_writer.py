"""Simulated streets written as SemanticKITTI sequences (``deltaflow simulate --format kitti``): real
KITTI conventions, so ``deltaflow preprocess kitti`` and its poses check are tested on what the
dataset gives, with a known truth.

* ``velodyne/NNNNNN.bin``: float32 x, y, z, reflectance of each sweep in the sensor (Velodyne) frame of
  the rig's first unit (the ``hdl64`` preset: an HDL-64E 1.73 m above the ground, as KITTI's).
* ``poses.txt``: the **left camera's** poses, as KITTI publishes them: ``Tr · W_i · inv(Tr)`` with W_i
  the Velodyne's pose relative to its first scan and Tr the extrinsic of ``calib.txt``.
* ``calib.txt``: P0–P3 and ``Tr`` (Velodyne → cam0), with KITTI sequence 00's published values.
* ``times.txt``: seconds since the first scan.
* ``labels/NNNNNN.label``: uint32, semantic id (low 16 bits) | instance (high 16 bits, agent index + 1).
  Ground is road (40), structures building (50); agents take the SemanticKITTI class of their AV2
  category, the moving variant (252–259) while their centre moves 0.05 m or more in the next 0.1 s
  (0.5 m/s, the eval's dynamic threshold at 10 Hz).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from deltaflow.atomic_write import atomic_path, write_text
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import FRAME_INTERVAL_NS, SimConfig
from deltaflow.sim.simulate import log_rng, simulate_log
from deltaflow.sim.simulated_log import SimulatedLog

# KITTI odometry sequence 00, calib.txt (published numbers): projection matrices and Tr (velo → cam0).
KITTI_00_TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0]])
KITTI_00_P = {
    "P0": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 "
          "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
          "1.000000000000e+00 0.000000000000e+00",
    "P1": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 "
          "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
          "1.000000000000e+00 0.000000000000e+00",
}

# AV2 category of a simulated agent → SemanticKITTI (static id, moving id).
_SEMANTIC = {"REGULAR_VEHICLE": (10, 252), "BICYCLIST": (31, 253), "BICYCLE": (11, 253), "PEDESTRIAN": (30, 254),
             "MOTORCYCLIST": (32, 255), "BUS": (13, 257), "BOX_TRUCK": (18, 258), "TRUCK": (18, 258),
             "LARGE_VEHICLE": (20, 259), "WHEELED_DEVICE": (99, 259)}
ROAD, BUILDING, OTHER_OBJECT = 40, 50, 99
MOVING_DISPLACEMENT_M = 0.05


def _rows(T: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in T[:3].ravel())


def sensor_frame_poses(log: SimulatedLog) -> np.ndarray:
    """(F, 4, 4) the first unit's poses relative to its first sweep: KITTI's Velodyne poses W_i."""
    city_SE3_sensor = log.city_SE3_ego @ log.units[0].ego_SE3_sensor
    return inverse_se3(city_SE3_sensor[0]) @ city_SE3_sensor


def semantic_labels(log: SimulatedLog, i: int) -> np.ndarray:
    """uint32 SemanticKITTI labels of sweep i (see the module doc)."""
    sweep = log.sweeps[i]
    n_agents = len(log.scene.agents)
    oid = sweep.object_id
    labels = np.where(oid == 0, ROAD, BUILDING).astype(np.uint32)
    g, t = log.scene.ground, log.time_s(i)
    for k in np.unique(oid[(oid >= 1) & (oid <= n_agents)]):
        agent = log.scene.agents[k - 1]
        still, moving = _SEMANTIC.get(agent.category, (OTHER_OBJECT, 259))
        shift = agent.city_SE3_object(g, t + FRAME_INTERVAL_NS * 1e-9)[:3, 3] - agent.city_SE3_object(g, t)[:3, 3]
        semantic = moving if np.linalg.norm(shift) >= MOVING_DISPLACEMENT_M else still
        labels[oid == k] = np.uint32(semantic) | (np.uint32(k) << 16)
    return labels


def write_sequence(log: SimulatedLog, seq_dir: str | Path) -> Path:
    """Write one simulated log as a SemanticKITTI sequence folder (every file atomically)."""
    seq_dir = Path(seq_dir)
    (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq_dir / "labels").mkdir(exist_ok=True)
    ego_SE3_sensor = log.units[0].ego_SE3_sensor
    W = sensor_frame_poses(log)
    for i, sweep in enumerate(log.sweeps):
        pts = transform_points(inverse_se3(ego_SE3_sensor), sweep.points_ego.astype(np.float64))
        rec = np.c_[pts, sweep.intensity / 255.0].astype("<f4")
        with atomic_path(seq_dir / "velodyne" / f"{i:06d}.bin") as tmp:
            rec.tofile(tmp)
        with atomic_path(seq_dir / "labels" / f"{i:06d}.label") as tmp:
            semantic_labels(log, i).astype("<u4").tofile(tmp)
    cam = KITTI_00_TR @ W @ inverse_se3(KITTI_00_TR)
    write_text(seq_dir / "poses.txt", "".join(_rows(T) + "\n" for T in cam))
    write_text(seq_dir / "times.txt", "".join(f"{i * FRAME_INTERVAL_NS * 1e-9:.6e}\n" for i in range(len(log.sweeps))))
    calib = [f"{k}: {v}" for k, v in KITTI_00_P.items()] + [f"P2: {KITTI_00_P['P0']}", f"P3: {KITTI_00_P['P1']}",
                                                              f"Tr: {_rows(KITTI_00_TR)}"]
    write_text(seq_dir / "calib.txt", "\n".join(calib) + "\n")
    return seq_dir


def simulate_kitti(out_dir: str | Path, num_sequences: int, num_frames: int, seed: int = 0,
                   preset: str | SimConfig = "hdl64", progress: bool = True) -> list[Path]:
    """``num_sequences`` simulated streets as ``out_dir/00``, ``01``, … (SemanticKITTI sequences)."""
    from deltaflow.sim.presets import get_preset

    if num_sequences < 1:
        raise ValueError(f"num_sequences must be ≥ 1, got {num_sequences}")
    config = get_preset(preset) if isinstance(preset, str) else preset
    out = []
    with tqdm(total=num_sequences * num_frames, desc="simulate kitti", unit="scan", disable=not progress) as bar:
        for k in range(num_sequences):
            log = simulate_log(config, num_frames, log_rng(seed, k), on_sweep=lambda *_: bar.update(1))
            out.append(write_sequence(log, Path(out_dir) / f"{k:02d}"))
    return out
