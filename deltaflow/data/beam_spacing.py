"""The vertical angle between a spinning LiDAR's beams, measured from its points.

Settings that depend on how sparse a sensor's rings are (the self-supervision labels' voxel sizes) are
picked from this instead of from a sensor name: the elevation angles of the points, seen from the sensor,
pile up at one angle per beam, and the median gap between neighbouring peaks is the beam spacing (a
VLP-16 2°, an HDL-32E 1.33°, AV2's VLP-32C pair about 0.35°, an OS1-128 0.35°). Lost beams widen single
gaps, not the median. The ray origin must be the sensor's: seen from a point a metre away the rings of
near and far points blur into each other and nothing is measured (None).
"""
from __future__ import annotations

import numpy as np

BIN_DEG = 0.02            # histogram bin: finer than any beam spacing (OS1-128 0.35°) by far
MIN_PEAKS = 4             # fewer rings than this: not a spinning multi-beam sensor, or a wrong origin
MIN_CONTRAST = 3.0        # rings stand this many times above the troughs between them (noise: about 1)


def vertical_beam_spacing_deg(points: np.ndarray, origin: np.ndarray, min_range_m: float = 3.0,
                              max_range_m: float = 60.0) -> float | None:
    """Median angle (degrees) between neighbouring beams of one or more sweeps, None when no rings show.

    ``points`` (N, 3) in a frame where the sensor sits at ``origin`` with its spin axis along z."""
    from scipy.signal import find_peaks

    d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - np.asarray(origin, dtype=np.float64)
    r = np.hypot(d[:, 0], d[:, 1])
    keep = (r > min_range_m) & (r < max_range_m)
    if np.count_nonzero(keep) < 1000:
        return None
    elevation = np.degrees(np.arctan2(d[keep, 2], r[keep]))
    counts, edges = np.histogram(elevation, bins=np.arange(-45.0, 45.0 + BIN_DEG, BIN_DEG))
    smooth = np.convolve(counts, np.ones(5) / 5, mode="same")     # a ring's points spread over ~0.1°
    # peaks at least 0.2° apart (the densest sensors' spacing is 0.35°), standing out from the floor
    peaks, _ = find_peaks(smooth, prominence=0.05 * smooth.max(), distance=int(round(0.2 / BIN_DEG)))
    if len(peaks) < MIN_PEAKS:
        return None
    troughs = [smooth[a:b].min() for a, b in zip(peaks[:-1], peaks[1:])]
    if np.median(smooth[peaks]) < MIN_CONTRAST * (np.median(troughs) + 1.0):
        return None       # no rings: points spread over all angles (another kind of sensor, a wrong origin)
    return float(np.median(np.diff(edges[peaks])))
