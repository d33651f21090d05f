"""The thread policy and the merged inference scatter: results do not depend on either, bit for bit."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.ops import threads
from deltaflow.ops.backend.torch_backend import PairPlan, _streamed_conv


def per_offset_conv(feats, wk, in_idx, out_idx, n_out, centre):
    """The inference conv as it was: one gather, GEMM and ``index_add_`` per kernel offset."""
    out = feats @ wk[centre] if centre >= 0 else feats.new_zeros((n_out, wk.shape[2]))
    for k, (i, o) in enumerate(zip(in_idx, out_idx)):
        if k != centre and i.numel():
            out.index_add_(0, o, feats.index_select(0, i) @ wk[k])
    return out


@pytest.mark.parametrize("chunk, budget", [(64, 2 << 20), (65536, 2 << 20), (65536, 4 * 40 * 700), (65536, 1)])
def test_merged_scatter_equals_one_index_add_per_offset(monkeypatch, chunk, budget):
    import deltaflow.ops.backend.torch_backend as tb

    monkeypatch.setattr(tb, "PAIRS_PER_CHUNK", chunk)
    monkeypatch.setattr(tb, "INFERENCE_PRODUCT_BYTES", budget)   # one group per chunk … one offset per group
    g = torch.Generator().manual_seed(0)
    n, kvol, centre = 900, 27, 13
    feats = torch.randn(n, 24, generator=g)
    wk = torch.randn(kvol, 24, 40, generator=g)
    in_idx, out_idx = [], []
    for k in range(kvol):
        m = int(torch.randint(0, 600, (1,), generator=g)) if k != centre else n
        in_idx.append(torch.randint(0, n, (m,), generator=g))
        out_idx.append(torch.randint(0, n, (m,), generator=g))   # repeated rows: order matters
    in_idx[5], out_idx[5] = in_idx[5][:0], out_idx[5][:0]          # an empty offset
    plan = PairPlan(in_idx, out_idx, n, n, centre)
    assert len(plan.chunks) > 1 or chunk == 65536
    for t in (1, 2):
        torch.set_num_threads(t)
        assert torch.equal(_streamed_conv(feats, wk, plan), per_offset_conv(feats, wk, in_idx, out_idx, n, centre))


def test_thread_policy_changes_no_result_and_restores_torch(fixtures_dir):
    d = fixtures_dir / "deltaflow_lb_small_5f"
    inp = np.load(d / "input.npz")
    frames, poses = [inp[f"frame{i}"] for i in range(5)], [inp[f"pose{i}"] for i in range(5)]
    model = deltaflow.load(d / "reference.ckpt", device="cpu")
    before = torch.get_num_threads()
    try:
        results = {}
        for t in (1, 2):
            torch.set_num_threads(t)
            for policy in threads.THREAD_POLICIES:
                with threads.thread_policy(policy):
                    results[t, policy] = model.predict(frames, poses)
                assert torch.get_num_threads() == t       # restored after every forward
    finally:
        torch.set_num_threads(before)
    first = results[1, "fixed"]
    assert all(np.array_equal(first, r) for r in results.values())


def test_auto_policy_uses_only_free_cores(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(threads, "_usable_cores", lambda: 4)
    try:
        torch.set_num_threads(4)
        for others, expected in ((0, 4), (1, 3), (3, 1), (9, 1)):
            monkeypatch.setattr(threads, "runnable_elsewhere", lambda o=others: o)
            assert threads.threads_for_forward() == expected
            with threads.forward_threads() as n:
                assert n == expected == torch.get_num_threads()
            assert torch.get_num_threads() == 4
        with threads.thread_policy("fixed"):
            assert threads.threads_for_forward() == 4
        assert threads.get_thread_policy() == "auto"
        monkeypatch.setattr(threads, "runnable_elsewhere", lambda: None)   # no /proc: torch's count
        assert threads.threads_for_forward() == 4
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="thread policy must be one of"):
        threads.set_thread_policy("fast")


def test_runnable_elsewhere_reads_the_kernel():
    others = threads.runnable_elsewhere()
    assert others is None or others >= 0
    assert threads.describe_thread_policy().startswith("auto")
