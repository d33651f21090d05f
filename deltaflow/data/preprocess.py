"""The AV2 driver's old home: ``preprocess_av2`` lives in :mod:`deltaflow.data.av2.preprocess`, the shard
parsing in :mod:`deltaflow.data.ingest.driver` (kept importable from here for scripts and benchmarks)."""
from deltaflow.data.av2.preprocess import preprocess_av2
from deltaflow.data.ingest.driver import PreprocessSummary, parse_shard

__all__ = ["PreprocessSummary", "parse_shard", "preprocess_av2"]
