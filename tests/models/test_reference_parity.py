"""Every reference fixture (OpenSceneFlow's own checkpoints, inputs and outputs in ../shared/fixtures) loads
with no override and reproduces the reference. Expected values are the reference's arrays only.

- ``ego_precision="reference"``: the history frames and the ego flow equal the reference's bit for bit, and
  the total flow equals the reference's to ≤ 1e-4 m on every point.
- the float64 default: ≤ 1e-4 m on every point except near points that float64 puts in another voxel than
  the reference's float32 does (counted, and bounded here).
- network parity apart from ego motion: the reference's own ego-compensated frames fed with identity poses.
"""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import deltaflow
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.blocks.residual_flow import EgoCompensation
from deltaflow.ops.voxelize import linear_keys

TOL = 1e-4
# fixture → (model class name, reference model name, quirk words the load report must contain)
FIXTURES = {
    "deltaflow_small_5f": ("DeltaFlow", "deltaflow", []),
    "deltaflow_lb_small_5f": ("DeltaFlow", "deltaflow", ["512×512×40", "z not divisible by 16"]),
    "flow4d_5f": ("Flow4D", "flow4d", []),
    "deflow_2f": ("DeFlow", "deflow", ["[512, 512, 1]", "three-entry form"]),
    "deflowpp_3f": ("DeFlowPP", "deflowpp", ["[512, 512, 1]", "three-entry form"]),
}


@pytest.fixture(autouse=True, scope="module")
def two_threads():
    prev = torch.get_num_threads()
    torch.set_num_threads(min(2, prev if prev > 1 else 2))
    yield
    torch.set_num_threads(prev)


class Fixture:
    def __init__(self, root, name):
        d = root / name
        self.name, self.ckpt = name, d / "reference.ckpt"
        inp = np.load(d / "input.npz")
        self.expected = dict(np.load(d / "expected.npz"))
        n = int(inp["num_frames"])
        self.frames = [inp[f"frame{i}"] for i in range(n)]
        self.poses = [inp[f"pose{i}"] for i in range(n)]
        self.moved = [self.expected.get(f"moved_frame{i}") for i in range(n - 1)]

    def model(self, **overrides):
        return deltaflow.load(self.ckpt, device="cpu", **overrides)


_cache: dict = {}


@pytest.fixture(params=sorted(FIXTURES))
def fx(request, fixtures_dir):
    if request.param not in _cache:
        _cache[request.param] = Fixture(fixtures_dir, request.param)
    return _cache[request.param]


def voxel_flips(fx, config) -> np.ndarray:
    """Points of the history frames (in P_t's frame, reference arithmetic) whose voxel under float64 ego
    motion differs from their voxel under the reference's float32 arithmetic."""
    batch = frames_from_numpy(fx.frames, fx.poses, None, len(fx.frames))
    f64 = EgoCompensation(batch, "float64").points
    ref = EgoCompensation(batch, "reference").points
    size = np.asarray(config.voxel_size, np.float32)
    lo = np.asarray(config.point_cloud_range[:3], np.float32)
    out = []
    for a, b in zip(f64[:-1], ref[:-1]):
        a, b = a.numpy(), b.numpy()
        differs = (np.floor((a - lo) / size) != np.floor((b - lo) / size)).any(axis=1)
        out.append(b[differs])
    return np.concatenate(out)


def test_loads_with_no_override_and_reports_its_quirks(fx):
    model = fx.model()
    cls, ref_name, words = FIXTURES[fx.name]
    assert type(model).__name__ == cls and not model.training
    w = model.weights
    assert w is not None and w.format == "reference" and w.reference_model == ref_name and w.path == fx.ckpt
    report = w.report()
    assert str(fx.ckpt) in report and "ego_precision='reference'" in report
    for word in words:
        assert word in report
    if fx.name == "deltaflow_lb_small_5f":
        assert model.config.grid_size == (512, 512, 40) and model.config.allow_indivisible_grid


def test_reference_mode_equals_the_reference_on_every_point(fx):
    model = fx.model(ego_precision="reference")
    assert model.config.ego_precision == "reference"
    exp = fx.expected
    with torch.no_grad():
        out = model(frames_from_numpy(fx.frames, fx.poses, None, len(fx.frames)))
    # The reference's own ego compensation, bit for bit: history frames and ego flow. Our reference mode
    # spells out the rounding of a fusing float32 GEMM (MKL on Intel, where the fixtures were made);
    # deflowpp_3f was made where the GEMM does not fuse: its frames are the plain float32 product of the
    # same float32 transform, bit for bit, and its ego flow is within float32 rounding of ours.
    batch = frames_from_numpy(fx.frames, fx.poses, None, len(fx.frames))
    moved = EgoCompensation(batch, "reference").points
    fused = True
    for i, m in enumerate(fx.moved):
        if m is not None:
            if not np.array_equal(moved[i].numpy(), m):
                fused = False
                assert np.array_equal(_unfused_reference_move(fx, i), m), f"moved_frame{i}"
    if all(m is not None for m in fx.moved) and fused:   # the documented recipe on a fusing BLAS: bit for bit
        assert np.array_equal(out.flow_ego.numpy(), exp["ego_flow"])
    else:                                       # float32 rounding of another BLAS kernel
        assert np.abs(out.flow_ego.numpy() - exp["ego_flow"]).max() < 1e-5
    flow = model.predict(fx.frames, fx.poses)
    assert flow.shape == exp["total_flow"].shape
    err = np.abs(flow - exp["total_flow"]).max(axis=1)
    assert err.max() <= TOL, f"{int((err > TOL).sum())} points over {TOL} m (max {err.max():.2e})"
    assert np.array_equal(np.nonzero(out.in_range.numpy())[0], exp["valid_point_index"])


def _unfused_reference_move(fx, i: int) -> np.ndarray:
    """Frame i moved into P_t's frame as the reference writes it (``cal_pose0to1``: the relative pose in float64,
    rounded to float32; then ``p @ R.T + t`` in float32) on a BLAS whose float32 GEMM does not fuse."""
    p0, p1 = torch.from_numpy(fx.poses[i]).double(), torch.from_numpy(fx.poses[-1]).double()
    inv = torch.eye(4, dtype=torch.float64)
    inv[:3, :3] = p1[:3, :3].T
    inv[:3, 3] = (p1[:3, :3].T * -p1[:3, 3]).sum(axis=1)
    T = (inv @ p0).float()
    x, R = torch.from_numpy(fx.frames[i]), T[:3, :3]
    # each product rounded, summed in order (no fused multiply-add), as a non-fusing GEMM does for k = 3
    return ((x[:, 0:1] * R[:, 0] + x[:, 1:2] * R[:, 1]) + x[:, 2:3] * R[:, 2] + T[:3, 3]).numpy()


def test_float64_default_differs_only_near_voxel_flips(fx):
    model = fx.model()
    assert model.config.ego_precision == "float64"
    flow = model.predict(fx.frames, fx.poses)
    err = np.abs(flow - fx.expected["total_flow"]).max(axis=1)
    over = err > TOL
    flips = voxel_flips(fx, model.config)
    # Known from the fixtures: only the leaderboard grid (0.15 m voxels) has flips, one point in frame 0
    # and one in frame 3 (P_t−1).
    assert len(flips) == (2 if fx.name == "deltaflow_lb_small_5f" else 0)
    if not len(flips):
        assert not over.any(), f"{int(over.sum())} points over {TOL} m without any voxel flip"
        return
    batch = frames_from_numpy(fx.frames, fx.poses, None, len(fx.frames))
    p_prev = EgoCompensation(batch, "reference").points[-2].numpy()
    dist, _ = cKDTree(flips).query(p_prev[over])
    assert 1 <= over.sum() <= 50 * len(flips)
    assert dist.max() < 1.0, "a point far from every voxel flip differs from the reference"
    # Everywhere else float64 ego motion is within float32 rounding of the reference's.
    assert err[~over].max() <= TOL


def test_network_parity_on_the_references_own_ego_compensated_frames(fx):
    """Fed the reference's ego-compensated frames with identity poses, the residual is the reference's."""
    if any(m is None for m in fx.moved):
        pytest.skip(f"{fx.name} has no moved_frame* arrays")
    model = fx.model()
    frames = fx.moved + [fx.frames[-1]]
    residual = model.predict(frames, [np.eye(4)] * len(frames))   # ego flow 0
    assert np.abs(residual - fx.expected["residual_flow"]).max() <= TOL


@pytest.mark.parametrize("name", ["deltaflow_small_5f", "deltaflow_lb_small_5f"])
def test_deltaflow_intermediates(name, fixtures_dir):
    """Δ sparse tensor, point features of P_{t−1} and backbone output against the reference's."""
    f = Fixture(fixtures_dir, name)
    model = f.model(ego_precision="reference")
    exp = f.expected
    with torch.no_grad():
        out = model(frames_from_numpy(f.frames, f.poses, None, len(f.frames)))
    grid = model.config.grid_size
    assert out.num_delta_voxels == int(exp["num_delta_voxels"])
    ref_keys = linear_keys(torch.from_numpy(exp["delta_indices_bxyz"]).long(), grid)
    assert torch.equal(torch.sort(ref_keys).values, out.extras["delta_keys"])
    order = torch.argsort(ref_keys).numpy()
    assert np.allclose(out.extras["delta_features"].numpy(), exp["delta_features"][order], rtol=1e-5, atol=1e-5)
    rows = out.extras["point_rows"].numpy()
    assert np.array_equal(np.sort(rows), exp["valid_point_index"])
    ref_row = np.searchsorted(exp["valid_point_index"], rows)
    assert np.allclose(out.extras["point_features"].numpy(), exp["pc0_point_features"][ref_row], rtol=1e-5, atol=1e-5)
    ours = dict(zip(out.extras["backbone_keys"].tolist(), out.extras["backbone_features"].numpy()))
    ref_out = linear_keys(torch.from_numpy(exp["backbone_out_indices_bxyz"]).long(), grid).tolist()
    assert max(np.abs(ours[k] - exp["backbone_out_features"][i]).max() for i, k in enumerate(ref_out)) < 1e-4


def test_flow4d_intermediates(fixtures_dir):
    """Point features of P_{t−1} and the 4D network's output at P_{t−1}'s time slice."""
    f = Fixture(fixtures_dir, "flow4d_5f")
    model = f.model(ego_precision="reference")
    exp = f.expected
    with torch.no_grad():
        out = model(frames_from_numpy(f.frames, f.poses, None, len(f.frames)))
    rows = out.extras["point_rows"].numpy()
    ref_row = np.searchsorted(exp["valid_point_index"], rows)
    assert np.array_equal(np.sort(rows), exp["valid_point_index"])
    assert np.allclose(out.extras["point_features"].numpy(), exp["pc0_point_features"][ref_row], rtol=1e-5, atol=1e-5)
    coords = out.extras["backbone_coords"]
    at_prev = coords[:, -1] == len(f.frames) - 2
    assert int(at_prev.sum()) == int(exp["num_pc0_voxels"])
    grid = model.config.grid_size
    ours = dict(zip(linear_keys(coords[at_prev, :-1], grid).tolist(), out.extras["backbone_features"][at_prev].numpy()))
    ref_keys = linear_keys(torch.from_numpy(exp["backbone_out_indices_bxyz"]).long(), grid).tolist()
    assert sorted(ours) == sorted(ref_keys)
    assert max(np.abs(ours[k] - exp["backbone_out_features"][i]).max() for i, k in enumerate(ref_keys)) < 1e-4


def test_state_dicts_equal_the_reference_checkpoints(fixtures_dir):
    """Our model built from each checkpoint's config has exactly the reference's keys and shapes; FastFlow3D
    shares DeFlow's pillar encoder and U-Net."""
    from deltaflow.models.networks.fastflow3d import FastFlow3D

    for name in FIXTURES:
        f = Fixture(fixtures_dir, name)
        raw = torch.load(f.ckpt, map_location="cpu", weights_only=False)
        ref = {k[len("model."):]: tuple(v.shape) for k, v in raw["state_dict"].items() if k.startswith("model.")}
        assert {k: tuple(v.shape) for k, v in f.model().state_dict().items()} == ref, name
        if name == "deflow_2f":
            ours = {k: tuple(v.shape) for k, v in FastFlow3D().state_dict().items() if not k.startswith("head.")}
            assert ours == {k: s for k, s in ref.items() if not k.startswith("head.")}
