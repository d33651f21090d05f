"""Bird's-eye-view pictures of scene flow: hue = direction of motion in the x–y plane, saturation =
magnitude (white = static), the usual optical-flow colour wheel. Matplotlib (Agg), written atomically."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.atomic_write import atomic_path

MOVING_M = 0.05   # residual flow per frame above which a point moves (0.5 m/s at 10 Hz: the official threshold)


def flow_to_rgb(flow_xy: np.ndarray, max_magnitude: float) -> np.ndarray:
    """(N, 2) flow in metres → (N, 3) RGB in [0, 1]. Direction → hue (east = red, north = yellow-green…),
    magnitude / max_magnitude → saturation (clipped), value 1."""
    from matplotlib.colors import hsv_to_rgb

    flow_xy = np.asarray(flow_xy, dtype=np.float64)
    if flow_xy.ndim != 2 or flow_xy.shape[1] != 2:
        raise ValueError(f"flow_xy must have shape (N, 2), got {flow_xy.shape}")
    if max_magnitude <= 0:
        raise ValueError("max_magnitude must be > 0")
    angle = np.arctan2(flow_xy[:, 1], flow_xy[:, 0])
    hue = (angle / (2 * np.pi)) % 1.0
    sat = np.clip(np.linalg.norm(flow_xy, axis=1) / max_magnitude, 0.0, 1.0)
    hsv = np.stack([hue, sat, np.ones_like(hue)], axis=1)
    return hsv_to_rgb(hsv)


def movers_on_top(flow_xy: np.ndarray, point_size: float) -> tuple[np.ndarray, np.ndarray]:
    """(drawing order, marker sizes in that order) for points with x–y flow ``flow_xy``: slowest first, so
    that movers are drawn last, on top of the static world, and 4× larger (at least 3 pt²): they are a few
    hundred of ~100k points and would vanish otherwise."""
    mag = np.linalg.norm(flow_xy, axis=1)
    order = np.argsort(mag, kind="stable")
    return order, np.where(mag[order] > MOVING_M, max(4 * point_size, 3.0), point_size)


def save_bev(path: str | Path, points: np.ndarray, panels: dict[str, np.ndarray], extent_m: float = 35.0,
             max_magnitude: float | None = None, title: str | None = None, point_size: float | None = None,
             error: np.ndarray | None = None, error_title: str = "end-point error") -> Path:
    """One BEV panel per entry of ``panels`` (name → (N, 3) residual flow of ``points``), shared colour scale,
    plus a colour-wheel legend; ``error``: (N,) per-point error in metres, drawn as one more panel on a
    heat scale (black = none) with its colour bar. Returns the written PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = np.asarray(points)
    if not panels:
        raise ValueError("no flow panels to draw")
    for name, f in panels.items():
        if f.shape != (len(points), 3):
            raise ValueError(f"panel {name!r}: flow has shape {f.shape}, expected ({len(points)}, 3)")
    if max_magnitude is None:
        mags = np.concatenate([np.linalg.norm(f[:, :2], axis=1) for f in panels.values()])
        max_magnitude = float(max(np.nanpercentile(mags, 99.5), 0.05)) if len(mags) else 1.0
    near = (np.abs(points[:, 0]) <= extent_m) & (np.abs(points[:, 1]) <= extent_m)
    if point_size is None:  # sparse scans need bigger dots to be seen
        point_size = float(np.clip(30000 / max(int(near.sum()), 1), 0.3, 4.0))
    if error is not None and np.shape(error) != (len(points),):
        raise ValueError(f"error has shape {np.shape(error)}, expected ({len(points)},)")
    n = len(panels) + (error is not None)
    fig, axes = plt.subplots(1, n + 1, figsize=(5.2 * n + 1.6, 5.4),
                             gridspec_kw={"width_ratios": [1] * n + [0.3]})

    def frame(ax, name):
        ax.set_facecolor("0.15")
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("x (m, forward)")
        ax.set_ylabel("y (m, left)")

    for ax, (name, f) in zip(axes, panels.items()):
        xy = np.nan_to_num(f[near, :2])
        order, size = movers_on_top(xy, point_size)
        frame(ax, name)
        ax.scatter(points[near][order, 0], points[near][order, 1], c=flow_to_rgb(xy[order], max_magnitude), s=size,
                   linewidths=0)
    if error is not None:
        ax = axes[n - 1]
        frame(ax, error_title)
        e = np.nan_to_num(np.asarray(error, dtype=np.float64)[near])
        top = float(max(np.percentile(e, 99.5), 0.05)) if len(e) else 1.0
        order = np.argsort(e)   # the largest errors on top
        dots = ax.scatter(points[near][order, 0], points[near][order, 1], c=e[order], cmap="inferno", vmin=0.0,
                          vmax=top, s=point_size, linewidths=0)
        fig.colorbar(dots, cax=ax.inset_axes([1.02, 0.0, 0.035, 1.0]), label="m")   # the panel keeps its size
    _colour_wheel(axes[-1], max_magnitude)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return path


def _colour_wheel(ax, max_magnitude: float) -> None:
    r = np.linspace(-1, 1, 121)
    xx, yy = np.meshgrid(r, r)
    rgb = flow_to_rgb(np.stack([xx.ravel(), yy.ravel()], 1) * max_magnitude, max_magnitude).reshape(121, 121, 3)
    rgb[(xx**2 + yy**2) > 1] = 1.0
    ax.imshow(rgb, origin="lower", extent=(-1, 1, -1, 1))
    ax.set_title(f"flow\n(rim = {max_magnitude:.2f} m/frame)", fontsize=9)
    ax.axis("off")



def residual_gt(sample) -> tuple[np.ndarray, np.ndarray]:
    """(points, ground-truth residual flow) of the non-ground points of a sample's P_{t−1}."""
    from deltaflow.geometry import ego_flow, relative_pose

    f = sample.frames
    ego = ego_flow(relative_pose(f[-1].pose, f[-2].pose), f[-2].points.astype(np.float64)).astype(np.float32)
    keep = ~f[-2].ground_mask
    return f[-2].points[keep], (sample.labels.flow_total - ego)[keep]


def busiest_sample(dataset, extent_m: float = 35.0) -> int:
    """Index of the labelled sample whose P_{t−1} has the most moving non-ground points within the picture's
    ±``extent_m`` (movers beyond it are not drawn; the first on a tie)."""
    def movers(i):
        pts, res = residual_gt(dataset[i])
        inside = (np.abs(pts[:, :2]) <= extent_m).all(axis=1)
        return int(((np.linalg.norm(res, axis=1) > MOVING_M) & inside).sum())

    counts = [movers(i) for i in range(len(dataset))]
    if not counts:
        raise ValueError("no labelled samples to choose from")
    return int(np.argmax(counts))


def save_sample_bev(path: str | Path, model, sample, method: str = "ΔFlow prediction") -> Path:
    """The picture of one labelled dataset sample (``SceneFlowDataset`` item): ground-truth and predicted
    residual flow (ego motion removed) of the non-ground points of P_{t−1} and the error, side by side,
    titled with the log, the frame, the moving points and the mean EPE. ``model``: a loaded model
    (``predict`` on the sample's frames)."""
    from deltaflow.geometry import ego_flow, relative_pose

    frames = [f.points for f in sample.frames]
    poses = [f.pose for f in sample.frames]
    ground = [f.ground_mask for f in sample.frames]
    pred = model.predict(frames, poses, ground)
    ego = ego_flow(relative_pose(poses[-1], poses[-2]), frames[-2].astype(np.float64)).astype(np.float32)
    keep = ~ground[-2]
    pts = frames[-2][keep]
    gt_res = (sample.labels.flow_total - ego)[keep]
    pred_res = (pred - ego)[keep]
    epe = np.linalg.norm(pred_res - gt_res, axis=1)
    moving = np.linalg.norm(gt_res, axis=1) > MOVING_M
    on_moving = f", {epe[moving].mean():.3f} m on the {int(moving.sum())} moving" if moving.any() else ""
    return save_bev(path, pts, {"ground truth (ego motion removed)": gt_res, method: pred_res}, error=epe,
                    error_title="error |prediction − ground truth|",
                    title=f"{sample.log_id}  frame {sample.frames[-2].timestamp}  — mean EPE {epe.mean():.3f} m "
                          f"on {len(pts)} non-ground points{on_moving}")
