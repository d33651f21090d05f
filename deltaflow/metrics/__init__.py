"""Evaluation identical to the official AV2 tools: three-way EPE (av2) and bucket-normalized EPE
(BucketedSceneFlowEval), reports, leaderboard submission writers, and runs over preprocessed logs
(``evaluate_logs``, ``write_submission``, ``check_submission``: see evaluate.py)."""
from __future__ import annotations

from deltaflow.metrics.evaluator import SceneFlowEvaluator

# The runs over logs import h5py and pyarrow: loaded on first use (PEP 562), like deltaflow's subpackages.
_RUNS = ("evaluate_logs", "write_submission", "check_submission", "open_logs")

__all__ = ["SceneFlowEvaluator", *_RUNS]


def __getattr__(name: str):
    if name in _RUNS:
        from deltaflow.metrics import evaluate

        return getattr(evaluate, name)
    raise AttributeError(f"module 'deltaflow.metrics' has no attribute {name!r}")
