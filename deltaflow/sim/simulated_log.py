"""``SimulatedLog``: one simulated log in memory — its scene, LiDAR units, sweep times, ego poses and
returns — with the analytic ground truth (boxes, interior points, flow) that the writers and the tests
read. Made by ``simulate_log`` (simulate.py); written by the format writers (av2_writer.py, …)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import FRAME_INTERVAL_NS
from deltaflow.sim.lidar import LidarUnit, SweepReturns
from deltaflow.sim.scene import Scene


@dataclass
class SimulatedLog:
    log_id: str
    scene: Scene
    units: list[LidarUnit]
    timestamps_ns: np.ndarray        # (F,) int64, FRAME_INTERVAL_NS apart
    city_SE3_ego: np.ndarray         # (F, 4, 4) float64
    sweeps: list[SweepReturns]       # points_ego already rounded to float32 (what the files hold)

    @property
    def frame_interval_s(self) -> float:
        return FRAME_INTERVAL_NS * 1e-9

    def time_s(self, i: int) -> float:
        return i * self.frame_interval_s

    def agent_boxes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Annotated cuboids at sweep i: ego_SE3_box (A, 4, 4) and size lwh (A, 3)."""
        ego_SE3_city = inverse_se3(self.city_SE3_ego[i])
        poses = np.stack([ego_SE3_city @ a.city_SE3_object(self.scene.ground, self.time_s(i))
                          for a in self.scene.agents]) if self.scene.agents else np.zeros((0, 4, 4))
        lwh = np.stack([a.annotation_lwh for a in self.scene.agents]) if self.scene.agents else np.zeros((0, 3))
        return poses, lwh

    def num_interior_points(self, i: int) -> np.ndarray:
        """(A,) number of returns of sweep i inside each annotated cuboid (closed box test)."""
        poses, lwh = self.agent_boxes(i)
        pts = self.sweeps[i].points_ego.astype(np.float64)
        order = np.argsort(pts[:, 0], kind="stable")   # x-sorted: each box reads a contiguous slice
        xs = pts[order, 0]
        counts = np.zeros(len(poses), dtype=np.int64)
        for k in range(len(poses)):
            half = 0.5 * lwh[k]
            r = float(np.linalg.norm(half))
            cx = poses[k, 0, 3]
            lo, hi = np.searchsorted(xs, cx - r, "left"), np.searchsorted(xs, cx + r, "right")
            local = transform_points(inverse_se3(poses[k]), pts[order[lo:hi]])
            counts[k] = int(np.all(np.abs(local) <= half, axis=1).sum())
        return counts

    def analytic_flow(self, i: int) -> dict[str, np.ndarray]:
        """Ground truth for the returns of sweep i → i+1, in the ego frame at i (metres per frame).

        A return of agent k moves with k's rigid motion between the two sweep times; every other
        return is static, so its flow is the ego motion ``ego1_SE3_ego0 · p − p`` (float64).
        ``instance`` = agent index + 1 (0 = none), ``category`` = AV2 index (0 = NONE).
        """
        if not 0 <= i < len(self.sweeps) - 1:
            raise ValueError(f"analytic_flow: sweep index {i} has no next sweep (log has {len(self.sweeps)})")
        sweep = self.sweeps[i]
        p0_ego = sweep.points_ego.astype(np.float64)
        p0_city = transform_points(self.city_SE3_ego[i], p0_ego)
        p1_city = p0_city.copy()
        n_agents = len(self.scene.agents)
        is_agent = (sweep.object_id >= 1) & (sweep.object_id <= n_agents)
        instance = np.where(is_agent, sweep.object_id, 0).astype(np.int64)
        category = np.zeros(len(p0_ego), dtype=np.uint8)
        g, t0, t1 = self.scene.ground, self.time_s(i), self.time_s(i + 1)
        for k in np.unique(instance[is_agent]):
            agent = self.scene.agents[k - 1]
            T = agent.city_SE3_object(g, t1) @ inverse_se3(agent.city_SE3_object(g, t0))
            m = instance == k
            p1_city[m] = transform_points(T, p0_city[m])
            category[m] = CATEGORY_TO_INDEX[agent.category]
        p1_ego1 = transform_points(inverse_se3(self.city_SE3_ego[i + 1]), p1_city)
        return {"flow": (p1_ego1 - p0_ego).astype(np.float32), "instance": instance, "category": category}
