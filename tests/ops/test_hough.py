"""VoteFlow's Hough voting (deltaflow/ops/hough.py): votes by hand, the kernel's rules (negative cells, bins
outside the volume, missing neighbours, float indices truncated), the adjoint backward, and a loop written from
the CUDA kernel's text on random inputs."""
import numpy as np
import pytest
import torch

from deltaflow.ops.hough import hough_votes


def _case():
    feats = torch.tensor([[[[1.0], [2.0]], [[3.0], [4.0]]]], requires_grad=True)      # (1, P=2, n=2, C=1)
    vox_src = torch.tensor([[[5.0, 5.0], [6.0, 4.0]]])                                   # (y, x) of p0, p1
    vox_dst = torch.tensor([[[5.0, 6.0], [7.0, 5.0], [6.0, 4.0]]])                       # d0, d1, d2
    idxs_src = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]])                                  # query 0: p0, p1; query 1: p0 twice
    idxs_dst = torch.tensor([[[0.0, 1.0], [2.0, -1.0]]])                                 # p0 → d0, d1; p1 → d2, none
    return feats, vox_src, vox_dst, idxs_src, idxs_dst


def test_votes_by_hand_and_their_gradient():
    feats, vs, vd, isrc, idst = _case()
    vol = hough_votes(feats, vs, vd, isrc, idst, h=5, w=5)
    assert vol.shape == (1, 2, 1, 5, 5)
    want = torch.zeros(2, 5, 5)
    # query 0: p0 → d0 Δ(0, +1) → bin (2, 3) += 1; p0 → d1 Δ(+2, 0) → (4, 2) += 2; p1 → d2 Δ(0, 0) → (2, 2) += 3
    want[0, 2, 3], want[0, 4, 2], want[0, 2, 2] = 1.0, 2.0, 3.0
    # query 1: p0's votes twice
    want[1, 2, 3], want[1, 4, 2] = 2.0, 4.0
    assert torch.equal(vol[0, :, 0], want)
    vol.sum().backward()
    # each feature's gradient = how many votes it cast (the adjoint of the scatter)
    assert feats.grad.view(-1).tolist() == [3.0, 3.0, 1.0, 0.0]


def test_the_kernels_rules():
    feats, vs, vd, isrc, idst = _case()
    # a bin outside the 3 × 3 volume (Δy = +2 from p0 to d1) is dropped, the others stay
    vol = hough_votes(feats.detach(), vs, vd, isrc, idst, h=3, w=3)[0, :, 0]
    assert vol[0].sum().item() == 1.0 + 3.0 and vol[0, 1, 2].item() == 1.0 and vol[0, 1, 1].item() == 3.0
    # a negative cell drops every vote of that point
    vd2 = vd.clone()
    vd2[0, 0, 1] = -1.0
    assert hough_votes(feats.detach(), vs, vd2, isrc, idst, 5, 5)[0, 0, 0, 2, 3].item() == 0.0
    # float indices are truncated like the kernel's int casts: 1.7 → 1
    i2 = isrc.clone()
    i2[0, 0, 1] = 1.7
    assert torch.equal(hough_votes(feats.detach(), vs, vd, i2, idst, 5, 5),
                       hough_votes(feats.detach(), vs, vd, isrc, idst, 5, 5))
    with pytest.raises(ValueError, match=r"idxs_dst must be \(B, P, n\)"):
        hough_votes(feats, vs, vd, isrc, idst[:, :1], 5, 5)


def _kernel_loop(feats, vs, vd, isrc, idst, h, w):
    """The CUDA kernel's loops, transcribed: one thread per (b, l, c, m, n)."""
    B, P, n, C = feats.shape
    L, m = isrc.shape[1:]
    vol = np.zeros((B, L, C, h, w))
    for b in range(B):
        for l in range(L):
            for c in range(C):
                for j in range(m):
                    s = int(isrc[b, l, j])
                    if s < 0:
                        continue
                    for k in range(n):
                        d = int(idst[b, s, k])
                        if d < 0:
                            continue
                        ys, xs, yd, xd = int(vs[b, s, 0]), int(vs[b, s, 1]), int(vd[b, d, 0]), int(vd[b, d, 1])
                        bx, by = xd - xs + w // 2, yd - ys + h // 2
                        if min(ys, xs, yd, xd) >= 0 and 0 <= bx < w and 0 <= by < h:
                            vol[b, l, c, by, bx] += feats[b, s, k, c]
    return vol


def test_equals_the_kernel_on_random_inputs():
    rng = np.random.default_rng(0)
    B, P, Q, L, m, n, C, h, w = 2, 12, 15, 6, 4, 5, 3, 7, 9
    feats = rng.normal(size=(B, P, n, C)).astype(np.float32)
    vs = rng.integers(-1, 8, size=(B, P, 2)).astype(np.float32)
    vd = rng.integers(-1, 8, size=(B, Q, 2)).astype(np.float32)
    isrc = rng.integers(-1, P, size=(B, L, m)).astype(np.float32)
    idst = rng.integers(-1, Q, size=(B, P, n)).astype(np.float32)
    ours = hough_votes(*(torch.from_numpy(a) for a in (feats, vs, vd, isrc, idst)), h=h, w=w).numpy()
    ref = _kernel_loop(feats, vs, vd, isrc, idst, h, w)
    assert np.abs(ours - ref).max() < 1e-5 and np.count_nonzero(ref) > 20


def test_pooled_votes_equal_the_direct_definition():
    from deltaflow.ops.hough import hough_votes_pooled

    feats, vs, vd, isrc, idst = _case()
    direct = hough_votes(feats.detach(), vs, vd, isrc, idst, 5, 5)
    assert torch.equal(hough_votes_pooled(feats.detach(), vs, vd, isrc, idst, 5, 5), direct)
    # random inputs with missing neighbours, negative cells and out-of-volume bins; and the same gradient
    rng = np.random.default_rng(1)
    B, P, Q, L, m, n, C, h, w = 2, 12, 15, 12, 4, 5, 2, 7, 9
    f = torch.from_numpy(rng.normal(size=(B, P, n, C)).astype(np.float32)).requires_grad_()
    vs = torch.from_numpy(rng.integers(-1, 8, size=(B, P, 2)).astype(np.float32))
    vd = torch.from_numpy(rng.integers(-1, 8, size=(B, Q, 2)).astype(np.float32))
    isrc = torch.from_numpy(rng.integers(-1, P, size=(B, L, m)).astype(np.float32))
    idst = torch.from_numpy(rng.integers(-1, Q, size=(B, P, n)).astype(np.float32))
    a = hough_votes(f, vs, vd, isrc, idst, h, w)
    b = hough_votes_pooled(f, vs, vd, isrc, idst, h, w)
    assert torch.allclose(a, b, atol=1e-6) and torch.count_nonzero(a) > 20
    g = torch.randn_like(a)
    ga, = torch.autograd.grad((a * g).sum(), f)
    gb, = torch.autograd.grad((b * g).sum(), f)
    assert torch.allclose(ga, gb, atol=1e-5)
