"""20 → 10 Hz: every keyframe kept, 0.1 s between kept sweeps elsewhere (on a simulated 20 Hz log and
on the irregular keyframe spacing and dropped sweeps of real logs)."""
import json

import numpy as np

from deltaflow.data.h5io import open_log
from deltaflow.data.nuscenes.convert import resample_10hz
from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes
from deltaflow.sim.nuscenes_writer import simulate_nuscenes


def test_simulated_20hz_log_keeps_every_keyframe_and_0_1_s_elsewhere(tmp_path):
    root, logs = simulate_nuscenes(tmp_path / "root", 1, 41, seed=5, progress=False)
    summary = preprocess_nuscenes(root, tmp_path / "h5", "v1.0-mini", split="train", progress=False)
    assert summary.ok and summary.frames == 21
    sample_times = sorted(int(s["timestamp"]) for s in json.loads((root / "v1.0-mini" / "sample.json").read_text()))
    with open_log(tmp_path / "h5" / "train" / f"{logs[0].log_id}.h5") as r:
        stamps = r.timestamps
        labelled = [t for t in stamps if r.has(t, "flow")]
        assert r.frame_interval_s == 0.1
    assert set(sample_times) <= set(stamps)                            # every keyframe kept
    assert (np.diff(stamps) == 100_000).all()                          # uniform 0.1 s (µs keys)
    assert labelled == sample_times[:-1]                               # keyframes with a next frame carry labels


def _stamps(n, dropped=(), jitter_us=0, seed=0):
    rng = np.random.default_rng(seed)
    t = [i * 50_000 + int(rng.integers(-jitter_us, jitter_us + 1)) for i in range(n)]
    return [x for i, x in enumerate(t) if i not in dropped], [i for i in range(n) if i not in dropped]


def test_uniform_keyframes():
    stamps, ids = _stamps(21)
    keys = [i % 10 == 0 for i in ids]
    assert resample_10hz(stamps, keys) == list(range(0, 21, 2))


def test_odd_keyframe_spacing_and_sweeps_before_the_first_keyframe():
    stamps, ids = _stamps(27, jitter_us=2000, seed=1)
    keys = [i in (3, 14, 25) for i in ids]        # 11 sweeps apart; sweeps 0-2 precede the first keyframe
    kept = resample_10hz(stamps, keys)
    assert kept == [3, 5, 7, 9, 11, 14, 16, 18, 20, 22, 25]
    assert min(np.diff(np.array(stamps)[kept])) >= 75_000           # never a 50 ms pair next to a keyframe


def test_dropped_sweeps():
    stamps, ids = _stamps(21, dropped=(4,))
    keys = [i % 10 == 0 for i in ids]
    kept = [ids[j] for j in resample_10hz(stamps, keys)]
    assert kept == [0, 2, 5, 7, 10, 12, 14, 16, 18, 20]
    assert resample_10hz([0, 50_000], [False, False]) == []          # no keyframe: nothing to anchor on
