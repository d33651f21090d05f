"""Segments of a log (schema 2, ``segment_starts``): index and dataset never cross one; files without
the attribute (schema 1, reference files) are one segment."""
from __future__ import annotations

import h5py
import pytest

from deltaflow.data import schema
from deltaflow.data.dataset import SceneFlowDataset
from deltaflow.data.h5io import H5FormatError, segment_starts_attr
from deltaflow.data.index import build_index
from tests.data.test_dataset import write_log


def _set_attrs(path, **attrs):
    with h5py.File(path, "r+") as h5:
        for k, v in attrs.items():
            if v is None:
                del h5.attrs[k]
            else:
                h5.attrs[k] = v


def test_history_and_pairs_stay_inside_a_segment(tmp_path):
    path = write_log(tmp_path / "a.h5", n_frames=8)        # every frame but the last has flow datasets
    _set_attrs(path, **{schema.ATTR_SEGMENT_STARTS: segment_starts_attr([100, 500])})
    ds = SceneFlowDataset(tmp_path, num_frames=4)
    # Frame 400 is the last of its segment: even with flow datasets it never pairs with 500.
    assert [ds.entries[i][1] for i in range(len(ds))] == [0, 1, 2, 4, 5, 6]
    assert [f.timestamp for f in ds[3].frames] == [500, 500, 500, 600]
    assert [f.timestamp for f in ds[5].frames] == [500, 600, 700, 800]
    assert ds.frame_positions(4) == [4, 4, 4, 5] and ds.frame_positions(5) == [4, 4, 5, 6]
    lf = build_index(tmp_path).logs[0]
    assert lf.segment_starts == [0, 4] and not lf.has_successor(3) and lf.has_successor(4)
    assert lf.history_positions(6, 5) == [4, 4, 5, 6, 7] and lf.history_positions(1, 4) == [0, 0, 1, 2]
    assert build_index(tmp_path).entries("eval") == [(0, 0), (0, 5)]


def test_files_without_segments_are_one_segment(tmp_path):
    path = write_log(tmp_path / "a.h5", n_frames=6)
    _set_attrs(path, **{schema.ATTR_SCHEMA_VERSION: 1})      # a file of schema 1 (no segment_starts)
    ds = SceneFlowDataset(tmp_path, num_frames=3)
    assert len(ds) == 5 and ds.frame_positions(0) == [0, 0, 1]
    assert build_index(tmp_path).logs[0].segment_starts == [0]


@pytest.mark.parametrize("starts", [["200", "400"], ["100", "999"], ["100", "400", "300"]])
def test_a_segment_attribute_that_does_not_fit_the_file_is_an_error(tmp_path, starts):
    path = write_log(tmp_path / "a.h5", n_frames=6)
    _set_attrs(path, **{schema.ATTR_SEGMENT_STARTS: segment_starts_attr(starts)})
    with pytest.raises(H5FormatError, match=r"a\.h5: attribute 'segment_starts' = .* does not list increasing "
                                            r"frames of this file starting with its first frame 100"):
        build_index(tmp_path)


def test_resume_rewrites_files_of_an_older_schema(tmp_path):
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    raw = simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=3, seed=2, preset="tiny", progress=False)[0]
    out = tmp_path / "out"
    assert preprocess_av2(raw.parent, out, progress=False).logs_written == [raw.name]
    _set_attrs(out / f"{raw.name}.h5", **{schema.ATTR_SCHEMA_VERSION: 1, schema.ATTR_SEGMENT_STARTS: None})
    assert preprocess_av2(raw.parent, out, progress=False).logs_written == [raw.name]
    assert preprocess_av2(raw.parent, out, progress=False).logs_skipped == [raw.name]



def test_sweep_timing_rules():
    from deltaflow.data.checks import sweep_timing

    def timing(stamps):
        return sweep_timing(stamps, lambda i: f"#{i}", lambda dt: f"{dt:g} ms", "log")

    t = timing([0, 100, 200, 350, 450, 800, 900])        # 150 = 1.5 × the median 100: not yet a gap
    assert t.nominal_interval == 100 and t.starts == (0, 5) and t.num_segments == 2
    assert [t.has_successor(i) for i in range(7)] == [True, True, True, True, False, True, False]
    assert timing([5]).starts == (0,) and not timing([5]).has_successor(0)
    for stamps, why in (([0, 100, 100, 200], "sweeps #1 and #2 have the same time"),
                        ([0, 100, 50, 150], "sweeps #1 and #2 have decreasing times"),
                        ([0, 100, 200, 230, 300, 400], "sweeps #2 and #3 are 30 ms apart, under half the nominal 100 ms")):
        with pytest.raises(ValueError, match=why):
            timing(stamps)
