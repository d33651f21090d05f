"""The fused numba CPU kernel against the pure-PyTorch path it replaces (kept as the reference path)."""
import numpy as np
import pytest
import torch

from deltaflow.ops.backend import cpu_kernels
from deltaflow.ops.backend.fused_conv import FusedConv, fused_products
from deltaflow.ops.backend.fused_kernels_source import TARGET, render
from deltaflow.ops.backend.kernel_maps import down_map, subm_map
from deltaflow.ops.backend.torch_backend import PairPlan, _PlannedConv, _streamed_conv
from tests.ops.test_sparse_conv import random_sparse

pytestmark = pytest.mark.skipif(not cpu_kernels.numba_available(), reason="numba is not installed")


def test_generated_kernel_file_is_up_to_date():
    assert TARGET.read_text() == render(), "run: python -m deltaflow.ops.backend.fused_kernels_source"


def _maps(layer: str, n_sites: int = 700, seed: int = 3):
    x = random_sparse(n_sites, (12, 12, 8), 1, batch=2, seed=seed)
    if layer == "subm":
        m = subm_map(x, (3, 3, 3))
        return m.in_idx, m.out_idx, n_sites, n_sites, m.center
    m = down_map(x, (2, 2, 2), (2, 2, 2))
    n_coarse = m.out_coords.shape[0]
    if layer == "down":
        return m.in_idx, m.out_idx, n_sites, n_coarse, -1
    return m.out_idx, m.in_idx, n_coarse, n_sites, -1


def _random_pairs(seed: int = 0, n: int = 500, kvol: int = 27, centre: int = 13):
    """Arbitrary pairs, output rows repeated within an offset and an empty offset: order matters."""
    g = torch.Generator().manual_seed(seed)
    in_idx, out_idx = [], []
    for k in range(kvol):
        m = n if k == centre else int(torch.randint(0, 400, (1,), generator=g))
        in_idx.append(torch.randint(0, n, (m,), generator=g))
        out_idx.append(torch.randint(0, n, (m,), generator=g))
    in_idx[4], out_idx[4] = in_idx[4][:0], out_idx[4][:0]
    return in_idx, out_idx, n, n, centre


# Channel counts: one 16-wide tile, several, and counts whose tail is the kernels' plain loops.
CHANNELS = [(16, 16), (32, 48), (3, 5), (20, 37), (64, 16)]


@pytest.mark.parametrize("layer", ["subm", "down", "up", "random"])
@pytest.mark.parametrize("c_in, c_out", CHANNELS)
def test_forward_equals_the_torch_path(layer, c_in, c_out):
    in_idx, out_idx, n_in, n_out, centre = _random_pairs() if layer == "random" else _maps(layer)
    plan = PairPlan(in_idx, out_idx, n_in, n_out, centre)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(n_in, c_in, generator=g)
    wk = torch.randn(len(in_idx), c_in, c_out, generator=g)
    fused = fused_products(feats, wk, plan.layout(), n_out, centre)
    reference = _streamed_conv(feats, wk, plan)
    exact = (feats.double() @ wk.double()[centre] if centre >= 0 else torch.zeros(n_out, c_out, dtype=torch.float64))
    for k, (i, o) in enumerate(zip(in_idx, out_idx)):
        if k != centre:
            exact.index_add_(0, o, feats.double()[i] @ wk.double()[k])
    scale = exact.abs().max().item()
    assert (fused.double() - exact).abs().max().item() <= 1e-6 * scale
    assert (fused - reference).abs().max().item() <= 2e-6 * scale


@pytest.mark.parametrize("layer", ["subm", "down", "up", "random"])
@pytest.mark.parametrize("c_in, c_out", [(16, 16), (20, 37), (3, 5), (48, 40), (64, 32), (80, 64)])   # weight grad: direct, buffered, torch
def test_gradients_equal_the_torch_path_to_round_off(layer, c_in, c_out):
    in_idx, out_idx, n_in, n_out, centre = _random_pairs(1) if layer == "random" else _maps(layer, seed=4)
    g = torch.Generator().manual_seed(2)
    feats0 = torch.randn(n_in, c_in, generator=g)
    wk0 = torch.randn(len(in_idx), c_in, c_out, generator=g)
    grad_out = torch.randn(n_out, c_out, generator=g)
    grads = {}
    for name, fn, dtype in (("fused", FusedConv, torch.float32), ("torch", _PlannedConv, torch.float32),
                            ("exact", _PlannedConv, torch.float64)):
        feats = feats0.to(dtype).clone().requires_grad_()
        wk = wk0.to(dtype).clone().requires_grad_()
        out = fn.apply(feats, wk, PairPlan(in_idx, out_idx, n_in, n_out, centre))
        out.backward(grad_out.to(dtype))
        grads[name] = (out.detach().double(), feats.grad.double(), wk.grad.double())
    for fused, torch_path, exact in zip(grads["fused"], grads["torch"], grads["exact"]):
        scale = exact.abs().max().item()
        assert (fused - exact).abs().max().item() <= 2e-6 * scale
        assert (fused - torch_path).abs().max().item() <= 4e-6 * scale


def test_same_bits_at_any_thread_count_and_split(monkeypatch):
    in_idx, out_idx, n_in, n_out, centre = _maps("subm", n_sites=1500, seed=9)
    g = torch.Generator().manual_seed(5)
    feats0 = torch.randn(n_in, 32, generator=g)
    wk0 = torch.randn(27, 32, 32, generator=g)
    grad_out = torch.randn(n_out, 32, generator=g)
    before = torch.get_num_threads()
    results = []
    try:
        for threads, min_work in ((1, cpu_kernels.MIN_FMAS_PER_THREAD), (2, 1), (3, 1)):
            torch.set_num_threads(threads)
            monkeypatch.setattr(cpu_kernels, "MIN_FMAS_PER_THREAD", min_work)   # force the split
            feats, wk = feats0.clone().requires_grad_(), wk0.clone().requires_grad_()
            out = FusedConv.apply(feats, wk, PairPlan(in_idx, out_idx, n_in, n_out, centre))
            out.backward(grad_out)
            results.append((out.detach(), feats.grad, wk.grad))
    finally:
        torch.set_num_threads(before)
    assert cpu_kernels.split_blocks(np.ones(40), 3) == [(0, 13), (13, 26), (26, 40)]   # 40 pairs in thirds
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(results[0], other))


def test_dispatch_float32_cpu_shapes_and_the_torch_fallback(monkeypatch):
    f32 = torch.zeros(2, 16)
    assert cpu_kernels.use_fused(f32, 27, 16, 16)
    assert not cpu_kernels.use_fused(f32.double(), 27, 16, 16)        # float64: the torch path
    assert not cpu_kernels.use_fused(f32, 27, 256, 256)               # wide GEMMs: MKL wins
    assert not cpu_kernels.use_fused(f32, 8, 128, 64)
    with cpu_kernels.using_cpu_kernel("torch"):
        assert not cpu_kernels.use_fused(f32, 27, 16, 16)
        assert cpu_kernels.cpu_kernel_name().startswith("torch")
    monkeypatch.setenv("DELTAFLOW_CPU_KERNEL", "torch")
    assert not cpu_kernels.use_fused(f32, 27, 16, 16)
    monkeypatch.setenv("DELTAFLOW_CPU_KERNEL", "cuda")
    with pytest.raises(ValueError, match="choose one of"):
        cpu_kernels.requested_cpu_kernel()
    monkeypatch.delenv("DELTAFLOW_CPU_KERNEL")
    assert cpu_kernels.cpu_kernel_name().startswith("numba")
    # numba missing: every conv takes the torch path, and info says why
    monkeypatch.setattr(cpu_kernels, "_compiled", {})
    monkeypatch.setattr(cpu_kernels, "numba_available", lambda: False)
    assert not cpu_kernels.use_fused(f32, 27, 16, 16)
    assert "numba is not installed" in cpu_kernels.cpu_kernel_name()


def test_a_network_trains_the_same_on_both_kernels():
    """A small MinkUNet, train mode (batch statistics): output and every weight's gradient on both paths."""
    from deltaflow.models.blocks.minkunet import MinkUNet
    from deltaflow.ops.sparse_tensor import SparseTensor

    torch.manual_seed(0)
    net = MinkUNet(planes=(16, 16, 32, 32, 64, 64, 32, 32, 16, 16), num_layer=(1,) * 9)
    x = random_sparse(4000, (64, 64, 16), 16, batch=1, seed=11)
    res = {}
    for name in ("torch", "numba"):
        with cpu_kernels.using_cpu_kernel(name):
            net.zero_grad()
            y = net(SparseTensor(x.features, x.coords, x.spatial_shape, 1))
            (y.features ** 2).sum().backward()
            res[name] = (y.features.detach(), torch.cat([p.grad.flatten() for p in net.parameters()]))
    (ya, ga), (yb, gb) = res["torch"], res["numba"]
    assert (ya - yb).abs().max().item() <= 1e-5 * ya.abs().max().item()
    assert ((ga - gb).norm() / ga.norm()).item() <= 1e-5


def test_info_names_the_kernel_in_use(capsys):
    from deltaflow.cli.main import main

    assert main(["info"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("cpu conv"))
    assert "numba" in line and "fused gather–GEMM–scatter" in line
    with cpu_kernels.using_cpu_kernel("torch"):
        assert main(["info"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("cpu conv"))
    assert line.split()[2] == "torch"
