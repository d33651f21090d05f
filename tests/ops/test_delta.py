"""The Δ scheme on hand-built 2–3 voxel cases (paper Eq. 3)."""
import pytest
import torch

from deltaflow.ops.delta import delta_coefficients, sparse_delta


def test_two_frames_is_plain_difference_over_union():
    # P_{t−1}: voxels 1, 2; P_t: voxels 2, 3. N = 1, λ irrelevant.
    keys = [torch.tensor([1, 2]), torch.tensor([2, 3])]
    feats = [torch.tensor([[1.0], [2.0]]), torch.tensor([[5.0], [7.0]])]
    union, d = sparse_delta(keys, feats, decay=0.4)
    assert union.tolist() == [1, 2, 3]
    # voxel 1: 0 − 1; voxel 2: 5 − 2; voxel 3: 7 − 0
    assert d[:, 0].tolist() == [-1.0, 3.0, 7.0]


def test_three_frames_decay_and_division_by_n():
    lam = 0.5
    # frames oldest → newest: P_{t−2}, P_{t−1}, P_t. N = 2.
    keys = [torch.tensor([10]), torch.tensor([10, 20]), torch.tensor([20])]
    feats = [torch.tensor([[4.0]]), torch.tensor([[2.0], [1.0]]), torch.tensor([[3.0]])]
    union, d = sparse_delta(keys, feats, decay=lam)
    # voxel 10: [λ^0 (0 − 2) + λ^1 (0 − 4)] / 2 = (−2 − 2) / 2 = −2
    # voxel 20: [λ^0 (3 − 1) + λ^1 (3 − 0)] / 2 = (2 + 1.5) / 2 = 1.75
    assert union.tolist() == [10, 20]
    assert d[:, 0].tolist() == pytest.approx([-2.0, 1.75])


def test_zero_features_are_kept_in_the_union():
    keys = [torch.tensor([1]), torch.tensor([1])]
    feats = [torch.tensor([[2.0, 1.0]]), torch.tensor([[2.0, 1.0]])]
    union, d = sparse_delta(keys, feats, decay=0.4)
    assert union.tolist() == [1] and d.abs().sum() == 0


def test_coefficients_follow_numeric_history_order():
    # 13 frames: history P_{t−12} … P_{t−1}; P_{t−n} weighs −λ^{n−1}/N (no string-sorting of 'pch10').
    c = delta_coefficients(13, 0.4)
    assert len(c) == 13
    n_hist = 12
    for n in range(1, 13):
        assert c[12 - n] == pytest.approx(-(0.4 ** (n - 1)) / n_hist)
    assert c[-1] == pytest.approx(sum(0.4 ** (n - 1) for n in range(1, 13)) / n_hist)


def test_constant_feature_size_whatever_n():
    keys = [torch.tensor([i]) for i in range(15)]
    feats = [torch.ones(1, 16) for _ in range(15)]
    union, d = sparse_delta(keys, feats, decay=0.4)
    assert d.shape == (15, 16)


def test_needs_two_frames():
    with pytest.raises(ValueError, match="at least 2 frames"):
        delta_coefficients(1, 0.4)


@pytest.mark.parametrize("base, spread", [(0, 1000), (2**40, 1000), (0, 2**33)])
def test_union_matches_brute_force_for_narrow_and_wide_key_spans(base, spread):
    """Keys spanning < 2³¹ are sorted as int32 offsets, wider ones as int64: same union and sums;
    an empty frame contributes nothing."""
    g = torch.Generator().manual_seed(0)
    keys = [torch.unique(torch.randint(0, spread, (n,), generator=g)) + base for n in (40, 0, 60, 50)]
    feats = [torch.randn(len(k), 3, generator=g, dtype=torch.float64) for k in keys]
    coefs = delta_coefficients(4, 0.4)
    expected: dict[int, torch.Tensor] = {}
    for f, (k, x) in enumerate(zip(keys, feats)):
        for key, row in zip(k.tolist(), x):
            expected[key] = expected.get(key, torch.zeros(3, dtype=torch.float64)) + coefs[f] * row
    union, d = sparse_delta(keys, feats, decay=0.4)
    assert union.dtype == torch.int64 and union.tolist() == sorted(expected)
    assert torch.allclose(d, torch.stack([expected[k] for k in sorted(expected)]), atol=1e-12)
