"""Which files of a folder are logs: a predictions file kept beside them is not one."""
import h5py
import pytest

from deltaflow.data.index import build_index, list_log_files
from deltaflow.data.prediction_file import ATTR_KIND, KIND


def test_a_predictions_file_beside_the_logs_is_left_out(simulated_training_data):
    folder = simulated_training_data / "train"
    logs = list_log_files(folder)
    with h5py.File(folder / "flows.h5", "w") as h5:       # what `deltaflow predict DATA -o flows.h5` marks
        h5.attrs[ATTR_KIND] = KIND
    assert list_log_files(folder) == logs and len(logs) == 1
    assert [lf.path for lf in build_index(folder).logs] == logs
    for log in logs:
        log.unlink()
    with pytest.raises(FileNotFoundError, match=r"no \.h5 log files \(only the predictions file flows\.h5\)"):
        list_log_files(folder)
