"""FixedOrderBatchNorm1d: the same function as nn.BatchNorm1d (outputs, gradients, running statistics to float32
round-off), and a training step of ΔFlow whose every gradient has the same bits at 1 and at 2 threads."""
import copy

import numpy as np
import pytest
import torch
from torch import nn

from deltaflow.models.base import frames_from_numpy
from deltaflow.models.registry import build_config, build_model
from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d, tree_sum_rows
from deltaflow.ops.threads import thread_policy


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_tree_sum_by_hand_and_against_float64():
    x = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0], [5.0, 50.0]])
    assert tree_sum_rows(x).tolist() == [15.0, 150.0]
    assert tree_sum_rows(x[:1]).tolist() == [1.0, 10.0] and tree_sum_rows(x[:0]).tolist() == [0.0, 0.0]
    g = torch.Generator().manual_seed(0)
    big = torch.randn(100_003, 7, generator=g)
    exact = big.double().sum(0)
    assert torch.allclose(tree_sum_rows(big).double(), exact, rtol=0, atol=1e-3)


def test_same_function_as_torch_batch_norm():
    g = torch.Generator().manual_seed(1)
    x = (torch.randn(5000, 16, generator=g) * 3 + 2).requires_grad_(True)
    ours, theirs = FixedOrderBatchNorm1d(16, eps=1e-3, momentum=0.01), nn.BatchNorm1d(16, eps=1e-3, momentum=0.01)
    with torch.no_grad():
        for m in (ours, theirs):
            m.weight.copy_(torch.linspace(0.5, 1.5, 16))
            m.bias.copy_(torch.linspace(-0.2, 0.2, 16))
    upstream = torch.randn(5000, 16, generator=g)
    outs = []
    for m in (ours, theirs):
        xi = x.detach().clone().requires_grad_(True)
        y = m.train()(xi)
        (y * upstream).sum().backward()
        outs.append((y.detach(), xi.grad, m.weight.grad, m.bias.grad))
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        assert torch.allclose(getattr(ours, name).double(), getattr(theirs, name).double(), rtol=1e-5, atol=1e-6)
    # evaluation: torch's own kernel on the running statistics, so exactly torch's result
    x_eval = torch.randn(100, 16, generator=g)
    theirs.load_state_dict(ours.state_dict())
    assert torch.equal(ours.eval()(x_eval), theirs.eval()(x_eval))
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        ours.train()(torch.randn(1, 16))


def test_training_step_has_the_same_bits_at_1_and_2_threads(restore_threads):
    cfg = build_config({"name": "deltaflow", "voxel_size": [0.2, 0.2, 0.2],
                        "point_cloud_range": [-12.8, -12.8, -3.2, 12.8, 12.8, 3.2], "num_frames": 3,
                        "planes": [16, 16, 32, 32, 64, 64, 32, 32, 16, 16], "num_layer": [1] * 9})
    torch.manual_seed(0)
    model = build_model(cfg).train()
    rng = np.random.default_rng(0)
    frames = [rng.uniform([-14, -14, -2], [14, 14, 2], size=(6000, 3)).astype(np.float32) for _ in range(3)]
    poses = [np.eye(4) for _ in range(3)]
    for i, p in enumerate(poses):
        p[0, 3] = 0.5 * i
    batch = frames_from_numpy(frames, poses, None, 3)
    state = copy.deepcopy(model.state_dict())
    grads = {}
    for t in (1, 2):
        model.load_state_dict(state)
        model.zero_grad()
        torch.set_num_threads(t)
        with thread_policy("fixed"):
            out = model(batch)
            loss = (out.flow_residual ** 2).mean() + out.flow_residual.abs().sum() * 1e-3
            loss.backward()
        grads[t] = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
        grads[t]["running_var"] = torch.cat([b for k, b in model.named_buffers() if k.endswith("running_var")])
    assert len(grads[1]) > 50
    differ = [k for k in grads[1] if not torch.equal(grads[1][k], grads[2][k])]
    assert not differ, f"{len(differ)} differ, first {differ[:3]}"


def test_numba_kernels_and_the_torch_path_are_the_same_function():
    from deltaflow.ops.backend.cpu_kernels import numba_available, using_cpu_kernel
    from deltaflow.ops.batch_norm import _kernel

    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(30_001, 24, generator=g) * 5 + 1
    upstream = torch.randn(30_001, 24, generator=g)
    results = {}
    for kernel in ("torch", "numba"):
        with using_cpu_kernel(kernel):
            m = FixedOrderBatchNorm1d(24)
            with torch.no_grad():
                m.weight.copy_(torch.linspace(0.5, 2.0, 24))
            x = x0.clone().requires_grad_(True)
            y = m.train()(x)
            (y * upstream).sum().backward()
            results[kernel] = (y.detach(), x.grad, m.weight.grad, m.bias.grad, m.running_mean, m.running_var)
            if kernel == "numba" and numba_available():
                assert _kernel("forward") is not None and _kernel("backward") is not None
    for a, b in zip(results["torch"], results["numba"]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)
