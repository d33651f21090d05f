import pytest
import torch

from deltaflow.ops.grouping import group_keys
from deltaflow.ops.scatter import Segments, scatter_sum


def test_hand_built_groups():
    g = group_keys(torch.tensor([7, 3, 7, 9, 3, 3]))
    assert g.unique.tolist() == [3, 7, 9]
    assert g.inverse.tolist() == [1, 0, 1, 2, 0, 0]
    assert g.counts.tolist() == [3, 2, 1]
    assert g.order.tolist() == [1, 4, 5, 0, 2, 3]  # rows by group, ascending within a group
    assert g.first.tolist() == [1, 0, 3]
    assert g.unique.dtype == g.inverse.dtype == g.counts.dtype == torch.int64


@pytest.mark.parametrize("low, span", [(0, 10_000), (5 * 2**40, 10_000_000), (-(2**40), 2**45)])
def test_equals_torch_unique(low, span):
    """Narrow key ranges (int32 sort path, also far from zero) and wide ones (int64 path)."""
    gen = torch.Generator().manual_seed(0)
    keys = low + torch.randint(0, span, (20_000,), generator=gen)
    keys = torch.cat([keys, keys[:5000]])  # duplicates
    g = group_keys(keys)
    u, inv, cnt = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    assert torch.equal(g.unique, u) and torch.equal(g.inverse, inv) and torch.equal(g.counts, cnt)
    assert torch.equal(g.inverse[g.order], torch.sort(g.inverse, stable=True).values)
    assert torch.equal(keys[g.first], u)


def test_empty_and_single():
    g = group_keys(torch.zeros(0, dtype=torch.int64))
    assert g.unique.numel() == g.inverse.numel() == g.counts.numel() == 0
    g = group_keys(torch.tensor([42]))
    assert g.unique.tolist() == [42] and g.inverse.tolist() == [0] and g.counts.tolist() == [1]


def test_rejects_non_1d():
    with pytest.raises(ValueError, match="1-D"):
        group_keys(torch.zeros(2, 2, dtype=torch.int64))


def test_segments_sum_and_mean_by_hand():
    seg = Segments(group_keys(torch.tensor([5, 2, 5, 5])))
    v = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [5.0, 50.0]])
    with torch.no_grad():
        assert seg.sum(v).tolist() == [[2.0, 20.0], [9.0, 90.0]]
        assert seg.mean(v).tolist() == [[2.0, 20.0], [3.0, 30.0]]
        w = torch.tensor([1.0, 0.5, -1.0, 2.0])
        assert seg.sum(v, weights=w).tolist() == [[1.0, 10.0], [8.0, 80.0]]


@pytest.mark.parametrize("threads", [1, 2])
def test_segments_fast_path_equals_index_add(threads):
    """The CSR product (no autograd) and index_add_ (autograd) agree at any thread count."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(1)
        keys = torch.randint(0, 3000, (50_000,), generator=gen)
        seg = Segments(group_keys(keys))
        v = torch.randn(50_000, 16, generator=gen)
        w = torch.rand(50_000, generator=gen)
        ref = scatter_sum(v * w[:, None], seg.index, seg.num_segments)
        with torch.no_grad():
            fast = seg.sum(v, weights=w)
        assert torch.allclose(fast, ref, atol=1e-4, rtol=1e-5)
        v.requires_grad_(True)
        slow = seg.sum(v, weights=w)  # autograd path
        slow.sum().backward()
        assert torch.allclose(slow.detach(), ref, atol=1e-4, rtol=1e-5)
        assert torch.allclose(v.grad, w[:, None].expand(-1, 16))
    finally:
        torch.set_num_threads(old)
