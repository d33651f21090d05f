import numpy as np
import pytest

from deltaflow.viz.bev import flow_to_rgb, save_bev


def test_colour_wheel_directions_and_saturation():
    rgb = flow_to_rgb(np.array([[1.0, 0.0], [0.0, 0.0], [0.5, 0.0], [-2.0, 0.0]]), max_magnitude=1.0)
    assert np.allclose(rgb[0], [1, 0, 0])          # +x at full magnitude: hue 0 = red
    assert np.allclose(rgb[1], [1, 1, 1])          # static: white
    assert np.allclose(rgb[2], [1, 0.5, 0.5])      # half magnitude: half saturation
    assert np.allclose(rgb[3], [0, 1, 1])          # −x, clipped to full saturation: cyan


def test_save_bev_writes_png(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (500, 3))
    flow = np.zeros((500, 3))
    flow[:50, 0] = 1.0
    out = save_bev(tmp_path / "bev.png", pts, {"gt": flow, "pred": flow * 0.9})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp.png"))
    with pytest.raises(ValueError, match="panel 'bad'"):
        save_bev(tmp_path / "x.png", pts, {"bad": flow[:10]})


def test_save_bev_with_an_error_panel(tmp_path):
    import matplotlib.image as mpimg

    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (500, 3))
    flow = np.zeros((500, 3))
    one = save_bev(tmp_path / "two.png", pts, {"gt": flow, "pred": flow})
    three = save_bev(tmp_path / "three.png", pts, {"gt": flow, "pred": flow}, error=np.abs(rng.normal(0, 0.1, 500)))
    assert mpimg.imread(three).shape[1] > mpimg.imread(one).shape[1]   # one panel wider
    with pytest.raises(ValueError, match=r"error has shape \(10,\)"):
        save_bev(tmp_path / "x.png", pts, {"gt": flow}, error=np.zeros(10))


class _Sample:
    """The parts of a dataset sample that busiest_sample reads: frames t−1, t and the labels."""

    def __init__(self, moving: int, n: int = 20, x0: float = 0.0):
        from types import SimpleNamespace

        pts = np.zeros((n, 3), np.float32)
        pts[:, 0] = x0 + np.arange(n)
        flow = np.zeros((n, 3), np.float32)
        flow[:moving, 0] = 0.3            # moving: 3 m/s at 10 Hz
        flow[moving:moving + 2, 0] = 0.04  # below the 0.05 m threshold: static
        frame = SimpleNamespace(points=pts, pose=np.eye(4), ground_mask=np.zeros(n, bool))
        self.frames = [frame, frame]
        self.labels = SimpleNamespace(flow_total=flow)


def test_busiest_sample_counts_moving_points_of_the_residual_flow():
    from deltaflow.viz.bev import busiest_sample

    assert busiest_sample([_Sample(2), _Sample(7), _Sample(5), _Sample(7)]) == 1
    # movers beyond the picture's ±35 m are not drawn, so they do not count
    assert busiest_sample([_Sample(12, x0=30.0), _Sample(7)]) == 1      # 30..41 m: 6 of the 12 inside
    assert busiest_sample([_Sample(12, x0=30.0), _Sample(5)]) == 0
    with pytest.raises(ValueError, match="no labelled samples"):
        busiest_sample([])
