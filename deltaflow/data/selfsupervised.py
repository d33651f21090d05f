"""Self-supervision labels of a preprocessed log (SeFlow's recipe, SPEC §8), computed offline on CPU.

For every sweep of a log, in the world frame:

1. **DUFOMap** (``dufomap`` on PyPI) integrates all non-ground sweeps of the log (rays from the
   sensor origin to each point) and then labels each point dynamic (it lies in space that some
   sweep saw as free) or static. Settings (sensors with beams under 1° apart; sparser ones see
   SPARSE_SETTINGS below): resolution 0.2 m, d_s 0.2 m, d_p 1 — the SeFlow reference's values (as we
   know its label script) and the best of a sweep on one simulated AV2-rig
   log of 40 sweeps (before the vote below; precision / recall): resolution 0.1 → 0.99 / 0.51,
   0.3 → 0.93 / 0.64; d_s 0.4 → 0.99 / 0.66; d_p 0 → 0.17 / 0.95, d_p 2 → 1.00 / 0.46; the chosen
   0.96 / 0.67. Rays must start at the sensor: from the ego origin (on the ground) 0.87 / 0.71.
2. **Component vote** (ours, not in the reference): the non-ground points of a sweep are split into
   connected components of occupied ``vote_voxel_m`` voxels (26-neighbourhood); a component whose
   DUFOMap-dynamic share is at least ``vote_min_fraction`` becomes dynamic as a whole, any other
   static. DUFOMap marks only the parts of a moving object whose space was seen free (a car driving
   away along the beams shows only its back). On two simulated 40-sweep logs, within 35 m, the vote
   took precision / recall from 0.95 / 0.88 to 1.00 / 0.99 (fraction 0.35; 0.5 gave 1.00 / 0.98;
   voxels 0.25 and 0.4 m the same as 0.3). ``vote_min_fraction: null`` switches it off.
3. **HDBSCAN** (the ``hdbscan`` package) clusters the dynamic points of each sweep: min cluster size 20,
   cluster_selection_epsilon 0.7 m (the reference's values); noise and static points get cluster 0.

Empty cases give valid empty labels instead of the reference's crash: a sweep with no points gets
empty arrays, a sweep with fewer dynamic points than the min cluster size gets no clusters, a log of
one sweep is all static (DUFOMap has nothing to compare it with).

The labels are written into the log's HDF5 (schema.SSL_DYNAMIC, schema.SSL_CLUSTER, versioned by
schema.ATTR_SSL_VERSION / ATTR_SSL_OPTIONS) in one atomic rewrite per log; a log already labelled
with the same options is skipped (resume).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from deltaflow.config import StrictModel
from deltaflow.data import schema
from deltaflow.data.beam_spacing import vertical_beam_spacing_deg
from deltaflow.data.h5io import LogReader, add_datasets, open_log

# The dufomap binding logs its settings with glog at INFO level for every map it makes; glog reads
# this when the binding is imported (a user's own setting wins).
os.environ.setdefault("GLOG_minloglevel", "1")

# Ray origins (sensor position in the points' frame) by the prefix of the file's `source` attribute.
# AV2 (and the simulator, which writes AV2 logs): the up LiDAR's mounting in the ego frame (AV2
# calibration, rounded). Other sources store points in the sensor frame or a base frame near it.
SENSOR_ORIGINS_BY_SOURCE = {"argoverse2-sensor": (1.35, 0.0, 1.64)}


# The settings of the DUFOMap voxel and the vote that depend on how far apart the sensor's beams are
# (deltaflow/data/beam_spacing.py), "auto" in LabelConfig. Dense rings (AV2's VLP-32C pair, OS1-128,
# HDL-64E, about 0.35° apart) keep the reference's 0.2 m voxel. Sparse ones (≥ 1°: VLP-16, HDL-32E) see
# too little of a mover's vacated space through 0.2 m voxels: on simulated 30-sweep logs within 35 m,
# precision / recall of the dynamic label, dense settings → "auto" (rays from each log's own sensor
# origin): HDL-32E-like 1.00 / 0.41 → 0.91 / 0.69, VLP-16-like 0.95 / 0.03 → 0.99 / 0.67; the dense rigs
# keep theirs (AV2 0.89 / 0.99, OS1-128 0.91 / 0.97). The sparse settings would cost the dense rigs
# precision (measured with AV2's mounting as every rig's ray origin: OS1-128 0.96 → 0.73, AV2 0.89 → 0.89).
# The vote's voxel must bridge the gap between rings on an object (1.33° at 20 m is 0.46 m).
SPARSE_BEAMS_DEG = 1.0
DENSE_SETTINGS = {"resolution_m": 0.2, "vote_voxel_m": 0.3, "vote_min_fraction": 0.35}
SPARSE_SETTINGS = {"resolution_m": 0.3, "vote_voxel_m": 0.5, "vote_min_fraction": 0.2}
SPACING_SWEEPS = 5        # sweeps of a log (evenly spread) whose beam spacing is measured


class LabelConfig(StrictModel):
    """Settings of the self-supervision labelling (stored with the labels in ATTR_SSL_OPTIONS); "auto":
    by the sensor's measured beam spacing (DENSE_SETTINGS / SPARSE_SETTINGS)."""

    resolution_m: float | Literal["auto"] = Field("auto", description="DUFOMap voxel size")
    d_s: float = Field(0.2, ge=0, description="DUFOMap: hits are inflated by this distance (metres)")
    d_p: int = Field(1, ge=0, description="DUFOMap: free space must be this many voxels clear of hits")
    hit_extension: bool = True
    sensor_origin_m: tuple[float, float, float] | None = Field(
        None, description="ray origin in the points' frame; null = the file's sensor_origin_m, else by its "
                          "source (AV2: up LiDAR, else 0)")
    vote_voxel_m: float | Literal["auto"] = Field("auto", description="voxel of the connected components of the vote")
    vote_min_fraction: float | Literal["auto"] | None = Field(
        "auto", description="dynamic share that makes a component dynamic; null = no vote")
    min_cluster_size: int = Field(20, ge=2, description="HDBSCAN min_cluster_size (reference 20)")
    cluster_epsilon_m: float = Field(0.7, ge=0, description="HDBSCAN cluster_selection_epsilon (reference 0.7)")
    num_threads: int = Field(0, ge=0, description="DUFOMap threads; 0 = all")

    @field_validator("resolution_m", "vote_voxel_m")
    @classmethod
    def _positive(cls, v):
        if v != "auto" and not v > 0:
            raise ValueError(f"must be > 0 or 'auto', got {v}")
        return v

    @field_validator("vote_min_fraction")
    @classmethod
    def _fraction(cls, v):
        if v not in ("auto", None) and not 0 < v <= 1:
            raise ValueError(f"must be in (0, 1], 'auto' or null, got {v}")
        return v

    def resolved(self, beam_spacing_deg: float | None) -> "LabelConfig":
        """These settings with every "auto" replaced by the dense or sparse value for this beam spacing
        (None, nothing measured: dense, the reference's)."""
        sparse = beam_spacing_deg is not None and beam_spacing_deg >= SPARSE_BEAMS_DEG
        chosen = SPARSE_SETTINGS if sparse else DENSE_SETTINGS
        return self.model_copy(update={k: v for k, v in chosen.items() if getattr(self, k) == "auto"})


@dataclass
class LogLabelSummary:
    path: Path
    sweeps: int = 0
    points: int = 0
    dynamic_points: int = 0
    clusters: int = 0
    seconds: float = 0.0
    skipped: bool = False
    error: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def seconds_per_sweep(self) -> float:
        return self.seconds / max(1, self.sweeps)

    def add_sweep(self, dynamic: np.ndarray, cluster: np.ndarray) -> None:
        """Count one sweep's labels (per point: dynamic flag, cluster id, 0 = none)."""
        self.sweeps += 1
        self.points += len(dynamic)
        self.dynamic_points += int(np.count_nonzero(dynamic))
        self.clusters += int(cluster.max(initial=0))


def sensor_origin(reader: LogReader, config: LabelConfig) -> np.ndarray:
    if config.sensor_origin_m is not None:
        return np.asarray(config.sensor_origin_m, dtype=np.float64)
    if schema.ATTR_SENSOR_ORIGIN in reader.attrs:
        return np.asarray(reader.attrs[schema.ATTR_SENSOR_ORIGIN], dtype=np.float64).reshape(3)
    source = str(reader.attrs.get(schema.ATTR_SOURCE, ""))
    for prefix, origin in SENSOR_ORIGINS_BY_SOURCE.items():
        if source.startswith(prefix):
            return np.asarray(origin, dtype=np.float64)
    return np.zeros(3)


def _world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return (points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)


def dufomap_dynamic(sweeps: list[np.ndarray], poses: list[np.ndarray], origin: np.ndarray,
                    config: LabelConfig) -> list[np.ndarray]:
    """(N_i,) bool dynamic per sweep (points in their own frame, poses world_SE3_frame)."""
    out = [np.zeros(len(p), dtype=bool) for p in sweeps]
    if sum(len(p) > 0 for p in sweeps) < 2:
        return out  # one sweep (or none with points): nothing to tell dynamic from static
    from dufomap import dufomap

    mapper = dufomap(config.resolution_m, config.d_s, config.d_p, num_threads=config.num_threads,
                     hit_extension=config.hit_extension, ray_passthrough_hits=False)
    sensor = np.eye(4)
    sensor[:3, 3] = origin
    worlds = [_world(p, T) for p, T in zip(sweeps, poses)]
    for pw, T in zip(worlds, poses):
        if len(pw):
            mapper.run(pw, T @ sensor, cloud_transform=False)
    mapper.oncePropagateCluster(if_propagate=True, if_cluster=False)
    for i, (pw, T) in enumerate(zip(worlds, poses)):
        if len(pw):
            out[i] = np.asarray(mapper.segment(pw, T @ sensor, cloud_transform=False)).astype(bool)
    return out


def voxel_components(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N,) component id of each point: occupied voxels joined with their 26 neighbours."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(points / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0) - 1                      # ≥ 1, so every neighbour code stays ≥ 0
    span = keys.max(axis=0) + 2
    code = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    uniq, inverse = np.unique(code, return_inverse=True)
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) <= (0, 0, 0):
                    continue  # the 13 "positive" offsets give every edge once
                j = np.searchsorted(uniq, uniq + (dx * span[1] + dy) * span[2] + dz)
                j = np.minimum(j, len(uniq) - 1)
                hit = uniq[j] == uniq + (dx * span[1] + dy) * span[2] + dz
                rows.append(np.flatnonzero(hit))
                cols.append(j[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(len(uniq), len(uniq)))
    _, comp = connected_components(graph, directed=False)
    return comp[inverse.ravel()]


def component_vote(points: np.ndarray, dynamic: np.ndarray, voxel_m: float, min_fraction: float) -> np.ndarray:
    """Each connected component becomes dynamic iff at least ``min_fraction`` of its points are."""
    if not dynamic.any():
        return dynamic.copy()
    comp = voxel_components(points, voxel_m)
    share = np.bincount(comp, weights=dynamic.astype(np.float64)) / np.bincount(comp)
    return share[comp] >= min_fraction


def cluster_dynamic(points: np.ndarray, dynamic: np.ndarray, config: LabelConfig) -> np.ndarray:
    """(N,) int32 cluster id 1.. of the dynamic points (HDBSCAN), 0 = static, noise or too few points."""
    out = np.zeros(len(points), dtype=np.int32)
    idx = np.flatnonzero(dynamic)
    if len(idx) < config.min_cluster_size:
        return out  # HDBSCAN needs at least min_cluster_size points (the reference crashes here)
    # The `hdbscan` package: scikit-learn 1.9's HDBSCAN fails in its epsilon search under numpy 2.4
    # ("only 0-dimensional arrays can be converted to Python scalars") on real sweeps.
    from hdbscan import HDBSCAN

    labels = HDBSCAN(min_cluster_size=config.min_cluster_size,
                     cluster_selection_epsilon=config.cluster_epsilon_m).fit(points[idx].astype(np.float64)).labels_
    out[idx] = labels.astype(np.int32) + 1   # noise −1 → 0
    return out


def log_beam_spacing(reader: LogReader, origin: np.ndarray) -> float | None:
    """Median beam spacing (degrees) of up to SPACING_SWEEPS sweeps spread over the log; None: no rings seen."""
    keys = reader.group_keys
    if not keys:
        return None
    picks = sorted({int(round(i)) for i in np.linspace(0, len(keys) - 1, min(SPACING_SWEEPS, len(keys)))})
    found = [vertical_beam_spacing_deg(np.asarray(reader.read(keys[i], schema.LIDAR)).reshape(-1, 3), origin)
             for i in picks]
    found = [v for v in found if v is not None]
    return round(float(np.median(found)), 3) if found else None


def log_settings(reader: LogReader, config: LabelConfig) -> tuple[LabelConfig, np.ndarray, str]:
    """The settings a log is labelled with (no "auto" left), its ray origin and their JSON record."""
    origin = sensor_origin(reader, config)
    spacing = log_beam_spacing(reader, origin)
    resolved = config.resolved(spacing)
    d = resolved.model_dump(mode="json")
    d["sensor_origin_m"] = [float(x) for x in origin]
    d["beam_spacing_deg"] = spacing
    return resolved, origin, json.dumps(d, sort_keys=True)


def is_labelled(reader: LogReader, config: LabelConfig) -> bool:
    """The file has labels of this version written with these options."""
    a = reader.attrs
    return (int(a.get(schema.ATTR_SSL_VERSION, -1)) == schema.SSL_VERSION
            and a.get(schema.ATTR_SSL_OPTIONS) == log_settings(reader, config)[2])


def compute_log_labels(path: str | Path, config: LabelConfig | None = None,
                       progress=None) -> tuple[dict[str, dict[str, np.ndarray]], LogLabelSummary, str]:
    """The labels of every sweep of one log (nothing written): frames, summary, options JSON."""
    config = config or LabelConfig()
    path = Path(path)
    summary = LogLabelSummary(path=path)
    t0 = time.perf_counter()
    with open_log(path, warn_reference_frame=False) as r:
        config, origin, options = log_settings(r, config)
        keys = r.group_keys
        points, grounds, poses = [], [], []
        for ts in keys:
            p = r.read(ts, schema.LIDAR)
            g = r.read(ts, schema.GROUND_MASK).astype(bool) if r.has(ts, schema.GROUND_MASK) \
                else np.zeros(len(p), dtype=bool)
            if g.shape != (len(p),):
                raise ValueError(f"{path}: frame {ts}: {schema.GROUND_MASK} has shape {g.shape}, "
                                 f"{schema.LIDAR} has {len(p)} points")
            points.append(np.asarray(p, dtype=np.float32).reshape(-1, 3))
            grounds.append(g)
            poses.append(r.read(ts, schema.POSE).astype(np.float64))
    above = [p[~g] for p, g in zip(points, grounds)]
    dyn_above = dufomap_dynamic(above, poses, origin, config)
    frames = {}
    for ts, p, g, a, d in zip(keys, points, grounds, above, dyn_above):
        if config.vote_min_fraction is not None and len(a):
            d = component_vote(a, d, config.vote_voxel_m, config.vote_min_fraction)
        cl = cluster_dynamic(a, d, config)
        dynamic = np.zeros(len(p), dtype=np.uint8)
        cluster = np.zeros(len(p), dtype=np.int32)
        dynamic[~g] = d
        cluster[~g] = cl
        frames[ts] = {schema.SSL_DYNAMIC: dynamic, schema.SSL_CLUSTER: cluster}
        summary.add_sweep(dynamic, cluster)
        if progress is not None:
            progress.update(1)
    if summary.sweeps == 1:
        summary.notes.append("one sweep: all points static")
    summary.seconds = time.perf_counter() - t0
    return frames, summary, options


def label_log(path: str | Path, config: LabelConfig | None = None, overwrite: bool = False,
              progress=None) -> LogLabelSummary:
    """Compute and write the labels of one log file (skipped when already labelled alike)."""
    config = config or LabelConfig()
    path = Path(path)
    with open_log(path, warn_reference_frame=False) as r:
        if not overwrite and is_labelled(r, config):
            if progress is not None:
                progress.update(len(r.group_keys))
            # what the stored labels hold and the time they took, so that a resumed run reports the same
            summary = LogLabelSummary(path=path, skipped=True, seconds=float(r.attrs.get(schema.ATTR_SSL_SECONDS, 0.0)))
            for ts in r.group_keys:
                d = r.read(ts, schema.SSL_DYNAMIC)
                summary.add_sweep(d, r.read(ts, schema.SSL_CLUSTER) if r.has(ts, schema.SSL_CLUSTER)
                                  else np.zeros(0, dtype=np.int32))
            return summary
    frames, summary, options = compute_log_labels(path, config, progress)
    add_datasets(path, frames, overwrite=True,
                 attrs={schema.ATTR_SSL_VERSION: schema.SSL_VERSION, schema.ATTR_SSL_OPTIONS: options,
                        schema.ATTR_SSL_SECONDS: summary.seconds})
    return summary


def require_packages() -> None:
    """A clear error when the selfsupervised extra is not installed (rather than an ImportError later)."""
    import importlib.util

    missing = [m for m in ("dufomap", "hdbscan") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(f"self-supervision labels need {' and '.join(missing)}: "
                         f"pip install 'deltaflow[selfsupervised]'")


def label_logs(paths, config: LabelConfig | None = None, overwrite: bool = False,
               progress: bool = True) -> list[LogLabelSummary]:
    """Label every log; a log that fails is reported (one line) and the others go on."""
    from tqdm import tqdm

    require_packages()

    from deltaflow.data.index import list_log_files

    files = []
    for p in ([paths] if isinstance(paths, (str, Path)) else paths):
        files.extend(list_log_files(p))
    total = 0
    for f in files:
        try:
            with open_log(f, warn_reference_frame=False) as r:
                total += len(r.group_keys)
        except (ValueError, OSError):
            pass  # reported when its turn comes
    out = []
    with tqdm(total=total, desc="label", unit="sweep", disable=not progress) as bar:
        for f in files:
            try:
                out.append(label_log(f, config, overwrite, bar))
            except (ValueError, KeyError, OSError) as err:
                out.append(LogLabelSummary(path=Path(f), error=str(err).strip("'\"")))
    return out
