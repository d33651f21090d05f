import torch

from deltaflow.ops.point_features import PointFeatureNet, decorate_points
from deltaflow.ops.scatter import scatter_sum
from deltaflow.ops.voxelize import voxelize


def test_nine_value_decoration_by_hand():
    voxel, rng = (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 4.0, 4.0, 4.0)
    pts = torch.tensor([[0.2, 0.4, 0.6], [0.4, 0.8, 0.2], [2.5, 2.5, 2.5]])
    vox = voxelize(pts, torch.zeros(3, dtype=torch.long), voxel, rng, (4, 4, 4))
    assert vox.kept_rows.tolist() == [0, 1, 2]
    dec = decorate_points(pts[vox.kept_rows], vox, voxel, rng[:3])
    # voxel (0,0,0): mean (0.3, 0.6, 0.4), centre (0.5, 0.5, 0.5)
    expected = torch.tensor([
        [0.2, 0.4, 0.6, -0.1, -0.2, 0.2, -0.3, -0.1, 0.1],
        [0.4, 0.8, 0.2, 0.1, 0.2, -0.2, -0.1, 0.3, -0.3],
        [2.5, 2.5, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ])
    assert torch.allclose(dec, expected, atol=1e-6)


def test_voxel_feature_is_mean_of_point_features():
    torch.manual_seed(0)
    net = PointFeatureNet(16).eval()
    pts = torch.rand(50, 3) * 2
    vox = voxelize(pts, torch.zeros(50, dtype=torch.long), (0.5,) * 3, (0, 0, 0, 2, 2, 2), (4, 4, 4))
    pf, vf = net(decorate_points(pts[vox.kept_rows], vox, (0.5,) * 3, (0, 0, 0)), vox)
    assert pf.shape == (50, 16) and (pf >= 0).all()
    for v in range(vox.num_voxels):
        assert torch.allclose(vf[v], pf[vox.point_to_voxel == v].mean(0), atol=1e-6)
    assert torch.allclose(scatter_sum(pf, vox.point_to_voxel, vox.num_voxels) / vox.num_points[:, None], vf)


def test_folded_eval_encoder_equals_decorate_then_net():
    """Eval mode folds BatchNorm into the Linear and never builds the (K, 9) decoration; same result."""
    torch.manual_seed(0)
    net = PointFeatureNet(16)
    with torch.no_grad():  # non-trivial running statistics and affine parameters
        bn = net.pfn_layers[0][1]
        bn.running_mean.uniform_(-1, 1), bn.running_var.uniform_(0.5, 2), bn.weight.uniform_(0.5, 2)
        bn.bias.uniform_(-0.5, 0.5)
    net.eval()
    voxel, rng = (0.15, 0.15, 0.15), (-38.4, -38.4, -3.0, 38.4, 38.4, 3.0)
    pts = torch.rand(5000, 3) * torch.tensor([76.8, 76.8, 6.0]) + torch.tensor([-38.4, -38.4, -3.0])
    vox = voxelize(pts, torch.zeros(5000, dtype=torch.long), voxel, rng, (512, 512, 40))
    kept = pts[vox.kept_rows]
    pf_ref, vf_ref = net(decorate_points(kept, vox, voxel, rng[:3]), vox)
    pf, vf = net.encode(kept, vox, voxel, rng[:3])
    assert (pf_ref > 0).float().mean() > 0.2  # the ReLU is active on a good share of points
    assert torch.allclose(pf, pf_ref, atol=2e-5) and torch.allclose(vf, vf_ref, atol=2e-5)
    net.train()  # training uses batch statistics: the plain path
    pf_train, _ = net.encode(kept, vox, voxel, rng[:3])
    assert torch.equal(pf_train, net(decorate_points(kept, vox, voxel, rng[:3]), vox)[0])
