"""FastFlow3D: parameter count of the reference, layout, shapes, frame roles and batching."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.networks.fastflow3d import FastFlow3D, FastFlow3DConfig
from deltaflow.models.blocks.unet2d import FastFlow3DUNet
from tests.models.test_deflow import (  # noqa: F401 - one_thread is a fixture
    SMALL_RANGE, batch_of, make_pair, n_params, one_thread, randomize_batchnorm)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_parameter_count_equals_reference():
    # OpenSceneFlow FastFlow3D = DynamicEmbedder(32) + FastFlow3DUNet + LinearDecoder, counted from its
    # source: PFN 9·32 + BN 2·32 = 352; U-Net 6,810,944; head (3·128 + 128) + (256·32 + 32) + (32·3 + 3) = 8,835.
    assert n_params(FastFlow3DUNet()) == 6_810_944
    assert n_params(FastFlow3D().head) == 8_835
    assert n_params(FastFlow3D()) == 352 + 6_810_944 + 8_835 == 6_820_131


def test_head_names_follow_the_reference():
    shapes = {k: tuple(v.shape) for k, v in FastFlow3D().state_dict().items() if k.startswith("head.")}
    assert shapes == {"head.offset_encoder.weight": (128, 3), "head.offset_encoder.bias": (128,),
                      "head.decoder.0.weight": (32, 256), "head.decoder.0.bias": (32,),
                      "head.decoder.2.weight": (3, 32), "head.decoder.2.bias": (3,)}


def test_unet_output_shape_and_input_check():
    unet = FastFlow3DUNet().eval()
    with torch.no_grad():
        out = unet(torch.randn(2, 32, 64, 48), torch.randn(2, 32, 64, 48))
    assert out.shape == (2, 64, 64, 48)
    with pytest.raises(ValueError, match=r"pseudo-image 1 \(oldest first\) must be \(B, 32, H, W\)"):
        unet(torch.randn(1, 32, 16, 16), torch.randn(1, 16, 16, 16))
    with pytest.raises(ValueError, match="fuses 2 pseudo-images, got 3"):
        unet(*(torch.randn(1, 32, 16, 16) for _ in range(3)))


def test_shapes_roles_and_batching():
    model = randomize_batchnorm(FastFlow3D(FastFlow3DConfig(point_cloud_range=SMALL_RANGE))).eval()
    a, b = make_pair(seed=3, n0=400, n1=400), make_pair(seed=4, n0=250, n1=330)
    flow_a = model.predict(*a)
    assert flow_a.shape == (400, 3) and np.isfinite(flow_a).all()
    swapped = model.predict(a[0][::-1], a[1][::-1], a[2][::-1])
    assert np.abs(flow_a - swapped).max() > 1e-3
    with torch.no_grad():
        out = model(batch_of([a, b]))
    assert out.flow_total.shape == (650, 3) and out.offsets.tolist() == [0, 400, 650]
    assert np.allclose(out.flow_total.numpy()[:400], flow_a, atol=1e-5)
    assert np.allclose(out.flow_total.numpy()[400:], model.predict(*b), atol=1e-5)
    ground = out.flow_residual.numpy()[:400][a[2][0]]
    assert np.all(ground == 0)


def test_preset_and_two_frame_validation():
    model = deltaflow.load("fastflow3d-local", device="cpu")
    assert isinstance(model, FastFlow3D) and model.config.grid_size == (512, 512, 1)
    with pytest.raises(ValueError, match="two-frame method"):
        FastFlow3DConfig(num_frames=3)
    frames, poses, _ = make_pair()
    with pytest.raises(ValueError, match="num_frames=2"):
        model.predict(frames[:1] + frames, poses[:1] + poses)
    assert frames_from_numpy(frames, poses, None, 2).num_frames == 2
