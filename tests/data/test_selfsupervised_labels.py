"""Self-supervision labels (deltaflow/data/selfsupervised.py): components, vote, clusters, DUFOMap on a
hand-made world, the empty cases, what is written into the HDF5 and resume."""
from __future__ import annotations

import importlib.util
import json

import h5py
import numpy as np
import pytest

from deltaflow.data import schema
from deltaflow.data.h5io import LogWriter, open_log
from deltaflow.data.selfsupervised import (
    LabelConfig, cluster_dynamic, component_vote, compute_log_labels, label_log, label_logs, voxel_components,
)

pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("dufomap", "hdbscan")),
    reason="the selfsupervised extra (dufomap, hdbscan) is not installed: pip install -e '.[selfsupervised]'")

ATTRS = {schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego", schema.ATTR_UNITS: "m",
         schema.ATTR_FRAME_RATE: 10.0, schema.ATTR_SOURCE: "test"}


def pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def write_log(path, sweeps, poses, attrs=ATTRS):
    with LogWriter(path, attrs) as w:
        for i, (p, T) in enumerate(zip(sweeps, poses)):
            p = np.asarray(p, dtype=np.float32).reshape(-1, 3)
            w.add_frame(1000 + i, {schema.LIDAR: p, schema.POSE: T,
                                   schema.GROUND_MASK: p[:, 2] < 0.05 if len(p) else np.zeros(0, bool)})
    return path


def box(center, size, step=0.1):
    """Points on the faces of an axis-aligned box (a solid object a beam cannot pass)."""
    c, s = np.asarray(center, float), np.asarray(size, float)
    axes = [np.arange(-s[k] / 2, s[k] / 2 + 1e-9, step) for k in range(3)]
    pts = []
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        ga, gb = np.meshgrid(axes[a], axes[b], indexing="ij")
        for sign in (-1, 1):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, k] = ga.ravel(), gb.ravel(), sign * s[k] / 2
            pts.append(p)
    return np.unique(np.round(np.concatenate(pts) + c, 4), axis=0)


def test_voxel_components_join_26_neighbours_only():
    pts = np.array([[0.05, 0.05, 0.05], [0.35, 0.35, 0.35],   # diagonal neighbours (0.3 m voxels) → one
                    [0.95, 0.05, 0.05],                        # two voxels away in x → its own
                    [5.0, 5.0, 5.0], [5.01, 5.0, 5.0]])        # one voxel → one component
    comp = voxel_components(pts, 0.3)
    assert comp[0] == comp[1] and len({comp[0], comp[2], comp[3]}) == 3 and comp[3] == comp[4]
    assert len(voxel_components(np.zeros((0, 3)), 0.3)) == 0


def test_component_vote_by_dynamic_share():
    a = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])      # 3 of 4 dynamic → all
    b = a + [10.0, 0, 0]                                                     # 1 of 4 dynamic → none
    pts = np.concatenate([a, b])
    dyn = np.array([1, 1, 1, 0, 1, 0, 0, 0], dtype=bool)
    out = component_vote(pts, dyn, 0.3, 0.35)
    assert out.tolist() == [True] * 4 + [False] * 4
    assert component_vote(pts, dyn, 0.3, 0.2).tolist() == [True] * 8      # 1/4 ≥ 0.2
    assert not component_vote(pts, np.zeros(8, bool), 0.3, 0.35).any()


def test_clusters_of_dynamic_points_and_too_few_points():
    rng = np.random.default_rng(0)
    blob1 = rng.normal(0, 0.15, (40, 3))
    blob2 = rng.normal(0, 0.15, (40, 3)) + [8.0, 0, 0]
    static = rng.normal(0, 0.15, (40, 3)) + [0, 8.0, 0]
    pts = np.concatenate([blob1, blob2, static])
    dyn = np.r_[np.ones(80, bool), np.zeros(40, bool)]
    cl = cluster_dynamic(pts, dyn, LabelConfig())
    assert cl.dtype == np.int32 and (cl[80:] == 0).all()
    assert len(set(cl[:40])) == 1 and len(set(cl[40:80])) == 1 and cl[0] != cl[40] and min(cl[0], cl[40]) >= 1
    few = np.zeros(120, bool)
    few[:19] = True                                   # fewer than min_cluster_size 20: no clusters, no crash
    assert (cluster_dynamic(pts, few, LabelConfig()) == 0).all()


def _world(t: int):
    """A wall of points at x = 12 m and a 2 m cube that moves +0.5 m/frame in y in front of it;
    the sensor stands still at the origin, 1 m up."""
    wall = np.stack(np.meshgrid([12.0], np.arange(-6, 6, 0.1), np.arange(0.1, 3, 0.1), indexing="ij"), -1).reshape(-1, 3)
    cube = box([7.0, -3.0 + 0.5 * t, 1.1], [2.0, 2.0, 2.0])
    ground = np.stack(np.meshgrid(np.arange(2, 12, 0.5), np.arange(-6, 6, 0.5), [0.0], indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([wall, cube, ground]), len(wall), len(cube)


def test_dufomap_labels_the_moving_cube_dynamic_and_the_wall_static(tmp_path):
    frames = [_world(t) for t in range(8)]
    path = write_log(tmp_path / "w.h5", [f[0] for f in frames], [np.eye(4)] * 8)
    labels, summary, _ = compute_log_labels(path, LabelConfig(sensor_origin_m=(0.0, 0.0, 1.0), num_threads=1))
    assert summary.sweeps == 8 and summary.clusters >= 1
    keys = sorted(labels, key=int)
    cube_dyn, wall_dyn = [], []
    for k, (pts, n_wall, n_cube) in zip(keys, frames):
        d = labels[k][schema.SSL_DYNAMIC].astype(bool)
        assert d.shape == (len(pts),) and labels[k][schema.SSL_CLUSTER].shape == (len(pts),)
        wall_dyn.append(d[:n_wall].mean())
        cube_dyn.append(d[n_wall:n_wall + n_cube].mean())
        assert not d[n_wall + n_cube:].any()                     # ground points: never dynamic
        cl = labels[k][schema.SSL_CLUSTER]
        assert (cl[~d] == 0).all()                                # clusters only on dynamic points
    assert max(wall_dyn) == 0.0
    # the vote makes a detected cube dynamic as a whole; DUFOMap needs seen-free space, so the cube
    # of the middle sweeps (whose old and new places were both seen) must be found
    assert np.mean(cube_dyn[2:6]) == 1.0


def test_empty_cases_give_valid_empty_labels(tmp_path):
    cube = box([5.0, 0, 1.1], [1.0, 1.0, 1.0])
    # one sweep
    one = write_log(tmp_path / "one.h5", [cube], [np.eye(4)])
    s = label_log(one, LabelConfig(num_threads=1))
    assert s.sweeps == 1 and s.dynamic_points == 0 and "one sweep" in s.notes[0]
    # an empty sweep in the middle, and a static world (nothing dynamic)
    empty = write_log(tmp_path / "empty.h5", [cube, np.zeros((0, 3)), cube, cube], [pose(0.1 * i) for i in range(4)])
    s = label_log(empty, LabelConfig(num_threads=1))
    assert s.sweeps == 4 and s.clusters == 0
    with open_log(empty) as r:
        for ts in r.timestamps:
            n = len(r.read(ts, schema.LIDAR))
            d, c = r.read(ts, schema.SSL_DYNAMIC), r.read(ts, schema.SSL_CLUSTER)
            assert d.shape == c.shape == (n,) and d.dtype == np.uint8 and c.dtype == np.int32
            assert (c == 0).all()
    # a log whose only sweeps are empty
    none = write_log(tmp_path / "none.h5", [np.zeros((0, 3))] * 2, [np.eye(4)] * 2)
    assert label_log(none, LabelConfig(num_threads=1)).points == 0


def test_labels_are_versioned_written_atomically_and_resumed(tmp_path):
    frames = [_world(t)[0] for t in range(8)]     # 8 sweeps: the cube is found dynamic and clustered
    path = write_log(tmp_path / "w.h5", frames, [np.eye(4)] * 8)
    cfg = LabelConfig(sensor_origin_m=(0.0, 0.0, 1.0), num_threads=1)
    first = label_logs(tmp_path, cfg, progress=False)
    assert len(first) == 1 and not first[0].skipped and first[0].error is None
    with open_log(path) as r:
        assert int(r.attrs[schema.ATTR_SSL_VERSION]) == schema.SSL_VERSION
        opts = json.loads(r.attrs[schema.ATTR_SSL_OPTIONS])
        assert opts["sensor_origin_m"] == [0.0, 0.0, 1.0] and opts["min_cluster_size"] == 20
        assert opts["cluster_epsilon_m"] == 0.7 and opts["resolution_m"] == 0.2
        assert int(r.attrs[schema.ATTR_SCHEMA_VERSION]) == schema.SCHEMA_VERSION   # still a schema-2 file
        before = {ts: r.read(ts, schema.SSL_DYNAMIC) for ts in r.timestamps}
        assert float(r.attrs[schema.ATTR_SSL_SECONDS]) == first[0].seconds > 0
    again = label_logs(tmp_path, cfg, progress=False)
    assert again[0].skipped                                     # same options: resume skips it
    assert again[0].seconds == first[0].seconds                 # … and still reports what labelling took
    for key in ("sweeps", "points", "dynamic_points", "clusters"):  # … and what the stored labels hold
        assert getattr(again[0], key) == getattr(first[0], key), key
    assert first[0].dynamic_points > 0 and first[0].clusters > 0
    other = label_logs(tmp_path, cfg.model_copy(update={"vote_min_fraction": None}), progress=False)
    assert not other[0].skipped                                 # other options: labelled again
    with open_log(path) as r:
        assert set(before) == set(r.timestamps)
    assert not list(tmp_path.glob(".*tmp*"))                    # no temp file left behind


def test_av2_logs_use_the_up_lidar_as_ray_origin_and_reference_files_stay_reference(tmp_path):
    from deltaflow.data.selfsupervised import sensor_origin

    path = write_log(tmp_path / "a.h5", [_world(0)[0]] * 2, [np.eye(4)] * 2,
                     {**ATTRS, schema.ATTR_SOURCE: "argoverse2-sensor:abc"})
    with open_log(path) as r:
        assert sensor_origin(r, LabelConfig()).tolist() == [1.35, 0.0, 1.64]
    # a reference-layout file (no deltaflow attributes) is labelled and keeps its layout
    ref = tmp_path / "ref.h5"
    with h5py.File(ref, "w") as h5:
        for i, p in enumerate([_world(t)[0] for t in range(3)]):
            g = h5.create_group(str(100 + i))
            g["lidar"], g["pose"], g["ground_mask"] = p.astype(np.float32), np.eye(4), p[:, 2] < 0.05
    label_log(ref, LabelConfig(num_threads=1))
    with open_log(ref, warn_reference_frame=False) as r:
        assert r.is_reference_layout and r.has(100, schema.SSL_DYNAMIC)


def test_a_broken_log_is_one_line_and_the_others_are_labelled(tmp_path):
    write_log(tmp_path / "good.h5", [_world(t)[0] for t in range(2)], [np.eye(4)] * 2)
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    out = {s.path.name: s for s in label_logs(tmp_path, LabelConfig(num_threads=1), progress=False)}
    assert out["good.h5"].error is None and "bad.h5" in out["bad.h5"].error and "\n" not in out["bad.h5"].error


@pytest.mark.slow
def test_dufomap_labels_of_a_simulated_av2_rig_log_match_the_true_dynamic_points(tmp_path):
    """Precision / recall of the dynamic labels against the points whose ground-truth flow minus ego flow
    is ≥ 0.05 m/frame (measured: 0.9999 / 0.83 on this 8-sweep log; 0.91 recall within 35 m)."""
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=8, seed=11, preset="av2", progress=False)
    assert preprocess_av2(tmp_path / "raw", tmp_path / "h5", progress=False).ok
    path = next((tmp_path / "h5").glob("*.h5"))
    s = label_log(path, LabelConfig(num_threads=1))
    assert s.clusters > 0
    tp = fp = fn = 0
    with open_log(path) as r:
        for ts in r.timestamps[:-1]:
            p = r.read(ts, schema.LIDAR).astype(np.float64)
            T = r.read(ts, schema.EGO_MOTION)
            truth = np.linalg.norm(r.read(ts, schema.FLOW) - (p @ T[:3, :3].T + T[:3, 3] - p), axis=1) >= 0.05
            keep = r.read(ts, schema.FLOW_IS_VALID) & ~r.read(ts, schema.GROUND_MASK)
            label = r.read(ts, schema.SSL_DYNAMIC).astype(bool)
            tp += int((label & truth & keep).sum())
            fp += int((label & ~truth & keep).sum())
            fn += int((~label & truth & keep).sum())
    assert tp / (tp + fp) >= 0.99 and tp / (tp + fn) >= 0.78


def test_auto_settings_follow_the_beam_spacing():
    from deltaflow.data.selfsupervised import DENSE_SETTINGS, SPARSE_SETTINGS

    auto = LabelConfig()
    for spacing, expect in ((None, DENSE_SETTINGS), (0.35, DENSE_SETTINGS), (1.33, SPARSE_SETTINGS),
                            (2.0, SPARSE_SETTINGS)):
        r = auto.resolved(spacing)
        assert {k: getattr(r, k) for k in expect} == expect, spacing
    mine = LabelConfig(resolution_m=0.25, vote_min_fraction=None).resolved(2.0)   # given values are kept
    assert (mine.resolution_m, mine.vote_voxel_m, mine.vote_min_fraction) == (0.25, 0.5, None)
    with pytest.raises(ValueError):
        LabelConfig(resolution_m=0)
    with pytest.raises(ValueError):
        LabelConfig(vote_min_fraction=1.5)


def test_a_sparse_unit_is_labelled_with_the_sparse_settings_from_the_files_sensor_origin(tmp_path):
    from tests.data.test_beam_spacing import VLP16, scan

    sweeps = [scan(VLP16, height_m=1.8, seed=i) for i in range(3)]
    attrs = {**ATTRS, schema.ATTR_SENSOR_ORIGIN: np.array([0.0, 0.0, 1.8])}
    path = write_log(tmp_path / "vlp16.h5", sweeps, [pose(0.5 * i) for i in range(3)], attrs)
    label_log(path, LabelConfig(num_threads=1))
    with open_log(path) as r:
        opts = json.loads(r.attrs[schema.ATTR_SSL_OPTIONS])
    assert opts["sensor_origin_m"] == [0.0, 0.0, 1.8]
    assert opts["beam_spacing_deg"] == pytest.approx(2.0, abs=0.03)
    assert (opts["resolution_m"], opts["vote_voxel_m"], opts["vote_min_fraction"]) == (0.3, 0.5, 0.2)
    assert label_logs(path, LabelConfig(num_threads=1), progress=False)[0].skipped      # resumes alike
