"""read_window: the sample window of model inference, each sweep read once while walking a log."""
import numpy as np

from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.index import build_index
from deltaflow.data.window import read_window


def test_windows_equal_direct_reads_and_each_sweep_is_read_once(simulated_training_data):
    lf = build_index(simulated_training_data / "train").logs[0]
    with open_log(lf.path) as r:
        reads = []
        real_read = r.read
        r.read = lambda t, name: (reads.append((t, name)), real_read(t, name))[1]
        cache: dict = {}
        for pos in range(len(lf.timestamps) - 1):
            frames, poses, ground = read_window(r, lf, pos, 3, cache)
            stamps = [lf.timestamps[p] for p in lf.history_positions(pos, 3)]
            assert all(np.array_equal(f, real_read(t, schema.LIDAR)) for f, t in zip(frames, stamps))
            assert all(np.array_equal(T, real_read(t, schema.POSE)) for T, t in zip(poses, stamps))
            assert ground is not None and len(ground) == 3
            assert set(cache) == set(stamps)           # only the last window is kept
        lidar_reads = [t for t, name in reads if name == schema.LIDAR]
        assert sorted(lidar_reads) == sorted(set(lidar_reads)) == sorted(lf.timestamps)
