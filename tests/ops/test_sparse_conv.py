"""The pure-PyTorch sparse conv backend against dense convolutions, a brute-force loop and spconv."""
import itertools
import warnings

import pytest
import torch
import torch.nn.functional as F

from deltaflow.ops.sparse_conv import InverseConv, StridedConv, SubMConv
from deltaflow.ops.sparse_tensor import SparseTensor


def random_sparse(n_sites, shape, channels, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    total = batch * int(torch.tensor(shape).prod())
    keys = torch.randperm(total, generator=g)[:n_sites].sort().values
    coords, rest = [], keys
    for s in reversed(shape):
        coords.append(rest % s)
        rest = rest // s
    coords.append(rest)
    coords = torch.stack(coords[::-1], 1)
    feats = torch.randn(n_sites, channels, generator=g)
    return SparseTensor(feats, coords, tuple(shape), batch)


def dense(x: SparseTensor):
    d = torch.zeros(x.batch_size, x.features.shape[1], *x.spatial_shape)
    d[(x.coords[:, 0], slice(None), *x.coords[:, 1:].T)] = x.features
    return d


def at(d, coords):
    return d[(coords[:, 0], slice(None), *coords[:, 1:].T)]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_submanifold_k3_equals_dense_conv_at_active_sites():
    x = random_sparse(300, (8, 9, 7), 5)
    conv = SubMConv(5, 4, 3)
    y = conv(x)
    ref = F.conv3d(dense(x), conv.weight.permute(0, 4, 1, 2, 3), padding=1)
    assert torch.equal(y.coords, x.coords)
    assert torch.allclose(y.features, at(ref, x.coords), atol=1e-5)


def test_1x1_conv_reads_weight_as_spconv_view_not_transpose():
    x = random_sparse(50, (4, 4, 4), 6)
    conv = SubMConv(6, 3, 1, bias=True)
    y = conv(x)
    expected = x.features @ conv.weight.reshape(6, 3) + conv.bias
    assert torch.allclose(y.features, expected, atol=1e-6)
    assert not torch.allclose(y.features, x.features @ conv.weight.reshape(3, 6).T + conv.bias, atol=1e-3)


def test_strided_and_inverse_equal_dense_conv_and_transpose():
    x = random_sparse(400, (8, 8, 8), 4)
    down, up = StridedConv(4, 6, 2, 2), InverseConv(6, 3, 2)
    y = down(x)
    ref = F.conv3d(dense(x), down.weight.permute(0, 4, 1, 2, 3), stride=2)
    active = (dense(x).abs().sum(1) > 0).float()
    coarse_active = F.max_pool3d(active[:, None], 2)[:, 0] > 0
    assert y.coords.shape[0] == int(coarse_active.sum())
    assert torch.allclose(y.features, at(ref, y.coords), atol=1e-5)
    z = up(y)
    assert torch.equal(z.coords, x.coords)
    ref_up = F.conv_transpose3d(dense(y), up.weight.permute(4, 0, 1, 2, 3), stride=2)
    assert torch.allclose(z.features, at(ref_up, x.coords), atol=1e-5)


@pytest.mark.parametrize("shape", [(8, 8, 8), (1, 9, 8), (5, 7, 6)])
def test_padded_strided_conv_and_inverse_equal_dense_conv_and_transpose(shape):
    """SSF's k3 s2 p1 conv: out(o) = Σ_k W_k · in(2o − 1 + k) at every coarse site some input reaches, on
    the grid ⌊(n − 1) / 2⌋ + 1 (odd and even axes, and a one-cell axis as SSF's z); its inverse returns
    to exactly the input sites through the same pairs (a transposed conv read at those sites)."""
    x = random_sparse(min(150, shape[0] * shape[1] * shape[2]), shape, 4)
    down, up = StridedConv(4, 6, 3, 2, padding=1), InverseConv(6, 3, 3, stride=2)
    y = down(x)
    ref = F.conv3d(dense(x), down.weight.permute(0, 4, 1, 2, 3), stride=2, padding=1)
    reached = F.max_pool3d((dense(x).abs().sum(1) > 0).float()[:, None], 3, stride=2, padding=1)[:, 0] > 0
    assert y.spatial_shape == tuple(ref.shape[2:]) and y.coords.shape[0] == int(reached.sum())
    assert torch.allclose(y.features, at(ref, y.coords), atol=1e-5)
    z = up(y)
    assert torch.equal(z.coords, x.coords)
    pad = [n - ((o - 1) * 2 - 2 + 3) for n, o in zip(shape, y.spatial_shape)]
    ref_up = F.conv_transpose3d(dense(y), up.weight.permute(4, 0, 1, 2, 3), stride=2, padding=1, output_padding=pad)
    assert torch.allclose(z.features, at(ref_up, x.coords), atol=1e-5)


def brute_subm(x: SparseTensor, weight, kernel):
    """Reference loop: out(p) = Σ_k W_k · in(p + k − centre), for any number of spatial dims."""
    site = {tuple(c.tolist()): i for i, c in enumerate(x.coords)}
    centre = [k // 2 for k in kernel]
    w = weight.reshape(weight.shape[0], -1, weight.shape[-1])
    out = torch.zeros(len(site), weight.shape[0])
    for i, c in enumerate(x.coords.tolist()):
        for k, off in enumerate(itertools.product(*[range(s) for s in kernel])):
            q = (c[0], *[ci + o - ce for ci, o, ce in zip(c[1:], off, centre)])
            if q in site:
                out[i] += w[:, k] @ x.features[site[q]]
    return out


@pytest.mark.parametrize("kernel", [(3, 3, 3, 1), (1, 1, 1, 3)])
def test_4d_submanifold_kernels_match_brute_force(kernel):
    x = random_sparse(120, (5, 5, 4, 3), 3)
    conv = SubMConv(3, 2, kernel, ndim=4)
    assert torch.allclose(conv(x).features, brute_subm(x, conv.weight.detach(), kernel), atol=1e-5)


@pytest.mark.parametrize("shape, kernel", [((4, 5, 3), (3, 3, 3)), ((6, 4, 4), (5, 3, 1)), ((3, 3, 3, 2), (3, 3, 3, 3))])
def test_submanifold_pairs_equal_brute_force_search(shape, kernel):
    """Shifted-key search with mirrored half-kernel: exactly the pairs of a coordinate lookup, sites in
    any order, two samples (no pair across samples or across a grid border)."""
    from deltaflow.ops.backend.kernel_maps import subm_map

    x = random_sparse(int(0.4 * 2 * torch.tensor(shape).prod()), shape, 1)
    x = SparseTensor(x.features, x.coords[torch.randperm(len(x.coords))], x.spatial_shape, 2)
    m = subm_map(x, kernel)
    row = {tuple(c): i for i, c in enumerate(x.coords.tolist())}
    offsets = list(itertools.product(*[range(k) for k in kernel]))
    assert m.center == offsets.index(tuple(k // 2 for k in kernel))
    for k, off in enumerate(offsets):
        expected = set()
        for c, i in row.items():
            nb = (c[0],) + tuple(v + o - kk // 2 for v, o, kk in zip(c[1:], off, kernel))
            if nb in row:
                expected.add((i, row[nb]))
        assert set(zip(m.out_idx[k].tolist(), m.in_idx[k].tolist())) == expected, off


def test_4d_strided_conv_with_unit_time_stride():
    x = random_sparse(150, (6, 6, 4, 3), 3)
    down = StridedConv(3, 2, (2, 2, 2, 1), (2, 2, 2, 1), ndim=4)
    y = down(x)
    assert y.spatial_shape == (3, 3, 2, 3)
    expected_sites = torch.unique(torch.cat([x.coords[:, :1], x.coords[:, 1:4] // 2, x.coords[:, 4:]], 1), dim=0)
    assert torch.equal(y.coords, expected_sites)
    z = InverseConv(2, 3, (2, 2, 2, 1), ndim=4)(y)
    assert torch.equal(z.coords, x.coords)


def test_indivisible_axis_drops_last_slab_like_spconv():
    coords = torch.tensor([[0, 0, 0, 4], [0, 0, 0, 1], [0, 1, 1, 3]])
    x = SparseTensor(torch.ones(3, 1), coords, (2, 2, 5), 1)
    down, up = StridedConv(1, 1, 2), InverseConv(1, 1, 2)
    torch.nn.init.ones_(down.weight)
    torch.nn.init.ones_(up.weight)
    y = down(x)
    assert y.coords.tolist() == [[0, 0, 0, 0], [0, 0, 0, 1]]
    assert up(y).features[:, 0].tolist() == [0.0, 1.0, 1.0]


def test_kernel_maps_are_shared_per_level():
    x = random_sparse(200, (8, 8, 8), 4)
    a, b = SubMConv(4, 4, 3), SubMConv(4, 4, 3)
    b(a(x))
    assert sum(1 for k in x.cache.maps if k[0] == "subm") == 1


def test_gradients_match_dense_conv():
    x = random_sparse(80, (5, 5, 5), 2, batch=1)
    feats = x.features.clone().requires_grad_(True)
    conv = SubMConv(2, 3, 3)
    conv(x.replace_features(feats)).features.square().sum().backward()
    d = torch.zeros(1, 2, 5, 5, 5)
    d[(x.coords[:, 0], slice(None), *x.coords[:, 1:].T)] = x.features
    d.requires_grad_(True)
    w = conv.weight.detach().permute(0, 4, 1, 2, 3).clone().requires_grad_(True)
    mask = torch.zeros(1, 1, 5, 5, 5)
    mask[(x.coords[:, 0], 0, *x.coords[:, 1:].T)] = 1
    (F.conv3d(d, w, padding=1) * mask).square().sum().backward()
    assert torch.allclose(feats.grad, at(d.grad, x.coords), atol=1e-4)
    assert torch.allclose(conv.weight.grad.permute(0, 4, 1, 2, 3), w.grad, atol=1e-4)


def test_two_threads_give_the_one_thread_result():
    x = random_sparse(5000, (64, 64, 16), 16, seed=3)
    convs = [SubMConv(16, 32, 3), StridedConv(32, 32, 2), SubMConv(32, 32, 3), InverseConv(32, 16, 2)]
    prev = torch.get_num_threads()
    outs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            y = SparseTensor(x.features, x.coords, x.spatial_shape, x.batch_size)
            for c in convs:
                y = c(y)
            outs.append(y.features)
    finally:
        torch.set_num_threads(prev)
    assert torch.allclose(outs[0], outs[1], atol=1e-5)


spconv = pytest.importorskip("spconv.pytorch", reason="spconv not installed (test extra)")


def _on_both_backends(x, run) -> dict:
    """``run(SparseTensor)`` on the torch and the spconv backend, one thread (spconv's CPU build is only
    trusted with one: it returns wrong rows with more)."""
    from deltaflow.ops.backend import using_backend

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = {}
        for name in ("torch", "spconv"):
            y = SparseTensor(x.features, x.coords, x.spatial_shape, x.batch_size)
            with using_backend(name), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                results[name] = run(y)
    finally:
        torch.set_num_threads(prev)
    return results


def _sorted(y):
    order = torch.argsort(y.keys)
    return y.coords[order], y.features[order].detach()


def test_same_as_spconv_single_thread():
    x = random_sparse(3000, (32, 32, 16), 8, seed=5)
    layers = [SubMConv(8, 16, 3), StridedConv(16, 16, 2), SubMConv(16, 8, 1, bias=True), InverseConv(8, 4, 2)]

    def run(y):
        for layer in layers:
            y = layer(y)
        return _sorted(y)
    results = _on_both_backends(x, run)
    assert torch.equal(results["torch"][0], results["spconv"][0])
    assert torch.allclose(results["torch"][1], results["spconv"][1], atol=1e-5)


def test_padded_strided_conv_same_as_spconv_single_thread():
    x = random_sparse(600, (1, 33, 32), 8, seed=6)     # SSF's one-cell-high grid
    layers = [SubMConv(8, 8, 3), StridedConv(8, 16, 3, 2, padding=1), SubMConv(16, 16, 3),
              StridedConv(16, 16, 3, 2, padding=1), InverseConv(16, 8, 3, stride=2), InverseConv(8, 4, 3, stride=2)]

    def run(y):
        coarse = layers[3](layers[2](layers[1](layers[0](y))))
        out = layers[5](layers[4](coarse))
        return (*_sorted(coarse), out.coords, out.features.detach())
    results = _on_both_backends(x, run)
    t, s = results["torch"], results["spconv"]
    assert torch.equal(t[0], s[0]) and torch.equal(t[2], s[2]) and torch.equal(t[2], x.coords)
    assert torch.allclose(t[1], s[1], atol=1e-5) and torch.allclose(t[3], s[3], atol=1e-5)


@pytest.mark.parametrize("layer", ["subm", "down", "up"])
def test_memory_lean_autograd_matches_gradcheck(layer):
    """The gather–GEMM–scatter Function's hand-written backward, checked numerically in float64."""
    from deltaflow.ops.backend.torch_backend import gather_gemm_scatter

    x = random_sparse(60, (4, 4, 4), 3, batch=1, seed=7)
    x = x.replace_features(x.features.double())
    if layer == "subm":
        from deltaflow.ops.backend.kernel_maps import subm_map

        m = subm_map(x, (3, 3, 3))
        args = (m.in_idx, m.out_idx, 60, m.center)
        kvol = 27
    else:
        from deltaflow.ops.backend.kernel_maps import down_map

        m = down_map(x, (2, 2, 2), (2, 2, 2))
        n_coarse = m.out_coords.shape[0]
        args = (m.in_idx, m.out_idx, n_coarse, -1) if layer == "down" else (m.out_idx, m.in_idx, 60, -1)
        kvol = 8
    n_in = 60 if layer != "up" else m.out_coords.shape[0]
    feats = torch.randn(n_in, 3, dtype=torch.float64, requires_grad=True)
    wk = torch.randn(kvol, 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: gather_gemm_scatter(f, w, *args), (feats, wk))
