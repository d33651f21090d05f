"""Small preprocessed HDF5 logs written here for the eval/submit tests (tests/metrics, tests/cli)."""
from __future__ import annotations

import numpy as np

from deltaflow.data import schema
from deltaflow.data.h5io import LogWriter

NUM_SWEEPS = 7
EVAL_POSITIONS = (0, 5)
LOG_ID = "log-a"


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def write_log(path, rng, labels: bool = True, eval_positions=EVAL_POSITIONS, num_sweeps: int = NUM_SWEEPS):
    """``num_sweeps`` sweeps, ego driving ~1 m/frame while turning; cars/pedestrians moving; stored
    predictions ``pred`` = GT + noise. ``labels=False``: a test split (points, poses, ground and
    predictions only). Returns the arrays of each sweep with a successor, by position."""
    poses = []
    for i in range(num_sweeps):
        T = np.eye(4)
        T[:3, :3] = _yaw(0.02 * i)
        T[:3, 3] = [1.0 * i + 100, 0.3 * i, 0.0]
        poses.append(T)
    frames = {}
    with LogWriter(path, {schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego",
                          schema.ATTR_UNITS: "m", schema.ATTR_FRAME_RATE: 10.0}) as w:
        for i in range(num_sweeps):
            n = int(rng.integers(250, 400))
            points = rng.uniform(-50, 50, size=(n, 3)).astype(np.float32)
            points[:, 2] = rng.uniform(-2, 2, n)
            arrays = {schema.LIDAR: points, schema.POSE: poses[i], schema.GROUND_MASK: points[:, 2] < -1.5}
            if i + 1 < num_sweeps:
                ego1_SE3_ego0 = np.linalg.inv(poses[i + 1]) @ poses[i]
                p = points.astype(np.float64)
                ego = p @ ego1_SE3_ego0[:3, :3].T + ego1_SE3_ego0[:3, 3] - p
                category = rng.choice([0, 0, 19, 17, 5, 3], size=n).astype(np.uint8)
                residual = np.zeros((n, 3))
                moving = (category != 0) & (rng.uniform(size=n) < 0.7)
                residual[moving] = rng.normal(0, 0.6, size=(moving.sum(), 3))
                gt = (ego + residual).astype(np.float32)
                pred = (gt + rng.normal(0, 0.05, size=(n, 3))).astype(np.float32)
                if labels:
                    arrays.update({schema.FLOW: gt, schema.FLOW_IS_VALID: rng.uniform(size=n) > 0.03,
                                   schema.FLOW_CATEGORY: category, schema.FLOW_INSTANCE: np.zeros(n, np.int16),
                                   schema.EGO_MOTION: ego1_SE3_ego0})
                arrays["pred"] = pred
                if i in eval_positions:
                    arrays[schema.EVAL_MASK] = (np.abs(points[:, :2]) <= 45).all(axis=1) & ~arrays[schema.GROUND_MASK]
                frames[i] = arrays
            w.add_frame(1000 + 100 * i, arrays)
    return frames
