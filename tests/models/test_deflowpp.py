"""DeFlow++ (SeFlow++'s network): the reference's parameter count and layout, three frames exactly, the frame
that is predicted (P_t−1), the oldest frame's part, the preset. Parity with the reference's own checkpoint is in
test_reference_parity.py (fixture deflowpp_3f)."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.blocks.unet2d import FastFlow3DUNet
from deltaflow.models.networks.deflowpp import DeFlowPP, DeFlowPPConfig

from tests.models.test_deflow import SMALL_RANGE, make_pair, n_params, one_thread, yaw_pose  # noqa: F401 - fixture

pytestmark = pytest.mark.usefixtures("one_thread")


def test_parameter_count_and_widths_of_the_reference():
    # OpenSceneFlow DeFlowPP: 10,264,771 parameters (fixture deflowpp_3f/meta.json), 156 state-dict entries
    model = DeFlowPP()
    assert n_params(model) == 10_264_771 and len(model.state_dict()) == 156
    unet = FastFlow3DUNet(3)
    assert unet.decoder_step1.u1_u2[0].in_channels == 768 and unet.decoder_step4.out_channels == 96
    assert model.head.offset_encoder.out_features == 96 and model.head.decoder[0].in_features == 288
    # two frames: the FastFlow3D/DeFlow U-Net, unchanged
    assert FastFlow3DUNet(2).decoder_step4.out_channels == 64


def test_exactly_three_frames():
    assert DeFlowPPConfig().num_frames == 3
    with pytest.raises(ValueError, match=r"three-frame method \(P_t−2, P_t−1, P_t\): num_frames must be 3"):
        DeFlowPPConfig(num_frames=2)
    model = DeFlowPP(DeFlowPPConfig(point_cloud_range=SMALL_RANGE)).eval()
    frames, poses, _ = make_pair()
    with pytest.raises(ValueError, match="takes num_frames=3 frames.*pad a short history"):
        model.predict(frames, poses)
    with pytest.raises(ValueError, match="deflowpp is a three-frame method"):
        model(frames_from_numpy(frames, poses, None, 2))


def test_predicts_p_t_minus_1_and_uses_the_oldest_frame():
    torch.manual_seed(0)
    model = DeFlowPP(DeFlowPPConfig(point_cloud_range=SMALL_RANGE)).eval()
    (pc0, pc1), (pose0, pose1), _ = make_pair()
    rng = np.random.default_rng(5)
    older = rng.uniform([-8, -8, -2], [8, 8, 2], size=(500, 3)).astype(np.float32)
    pose_old = yaw_pose(1.0, [9.4, 4.9, 0.1])
    flow = model.predict([older, pc0, pc1], [pose_old, pose0, pose1])
    assert flow.shape == pc0.shape and np.isfinite(flow).all()
    moved_old = model.predict([older + np.float32([0.0, 0.0, 0.5]), pc0, pc1], [pose_old, pose0, pose1])
    assert np.abs(moved_old - flow).max() > 1e-4       # the oldest frame's pillars feed the prediction
    again = model.predict([older, pc0, pc1], [pose_old, pose0, pose1])
    np.testing.assert_array_equal(again, flow)


def test_preset_loads():
    model = deltaflow.load("deflowpp-local", device="cpu")
    assert isinstance(model, DeFlowPP) and model.num_frames == 3 and model.config.num_iters == 2
    assert model.config.grid_size == (512, 512, 1)
