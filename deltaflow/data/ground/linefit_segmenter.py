"""linefit (Himmelsbach et al. 2010; ``linefit`` on PyPI) with its parameters stated: ``linefit_params/*.toml``.

``default``: the binding's own default constructor's values (what ``ground_seg()`` runs), for the frames
whose ground deltaflow places for it (``fit.ground_mask_linefit``). ``nuscenes``, ``truckscenes``, ``zod``:
the reference's per-dataset files, for the readers that follow its rule. Every set runs on one thread
(the binding's 8 race and cost more than they save; see default.toml). The binding returns a Python list
of bools; ``bytes`` of it is the cheap way to an array.
"""
from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager
from importlib import resources

import numpy as np

LINEFIT_PARAMS = ("default", "nuscenes", "truckscenes", "zod")

_local = threading.local()    # segmenters per thread: segmenting rewrites their bins


def _segmenter(params: str):
    cache = getattr(_local, "segmenters", None)
    if cache is None:
        cache = _local.segmenters = {}
    seg = cache.get(params)
    if seg is None:
        if params not in LINEFIT_PARAMS:
            raise ValueError(f"linefit parameters must be one of {', '.join(LINEFIT_PARAMS)}, got {params!r}")
        import linefit_bind

        toml = resources.files("deltaflow.data.ground") / "linefit_params" / f"{params}.toml"
        with resources.as_file(toml) as path, _stdout_muted():
            seg = cache[params] = linefit_bind.ground_seg(str(path))
    return seg


@contextmanager
def _stdout_muted():
    """The binding prints the parameters it read to the C++ stdout, whatever ``verbose`` says; a CLI's output
    (JSON lines among them) must not carry that. Once per thread and parameter set, < 1 ms."""
    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def linefit_ground(points: np.ndarray, params: str = "default") -> np.ndarray:
    """(N,) bool: linefit's ground points of (N, 3) ``points`` (the sensor at the origin, ``height`` above
    the ground). The coordinates are rounded to float32 first, as the ``linefit`` package's wrapper does."""
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3], dtype=np.float64)
    return np.frombuffer(bytes(_segmenter(params).run(p)), dtype=bool)
