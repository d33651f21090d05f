"""``import deltaflow`` is light and reaches the whole API: data, metrics and models."""
import subprocess
import sys

from tests.conftest import REPO


def test_import_reaches_data_metrics_and_models_and_stays_light():
    code = ("import sys, deltaflow; assert 'torch' not in sys.modules, 'import deltaflow loaded torch'; "
            "from deltaflow.metrics import SceneFlowEvaluator; "
            "assert deltaflow.metrics.SceneFlowEvaluator is SceneFlowEvaluator; "
            "assert callable(deltaflow.metrics.evaluate_logs); "
            "assert callable(deltaflow.data.build_index) and deltaflow.data.SceneFlowDataset; "
            "assert deltaflow.models.load is not None and callable(deltaflow.load); "
            "assert 'metrics' in dir(deltaflow)")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_unknown_attribute_is_an_attribute_error():
    import pytest

    import deltaflow

    with pytest.raises(AttributeError, match="no attribute 'metric'"):
        deltaflow.metric  # noqa: B018
    with pytest.raises(AttributeError, match="deltaflow.data"):
        deltaflow.data.build_indx  # noqa: B018
