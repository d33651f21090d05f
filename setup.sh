#!/usr/bin/env bash
# Set up deltaflow from nothing: a virtual environment in .venv with the CPU build of PyTorch,
# the package in editable mode and its test dependencies. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip
# Install the CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build.
# On a CUDA machine, install your torch first and then: pip install -e '.[cuda]'
python -c "import torch" 2>/dev/null || python -m pip install -q torch==2.13.0
python -m pip install -q -e '.[test]'
# The ouster extra's SDK pins rosbags==0.9.23 (and flask, click) for tools of its own; its decoder runs
# with the newest rosbags the tests use, so it is installed without its pins.
python -c "import ouster.sdk" 2>/dev/null || python -m pip install -q --no-deps 'ouster-sdk==1.0.1'
# open3d (imported by the official bucketed evaluator used in tests) needs libusb.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || echo "warning: could not install libusb-1.0-0"
  else
    echo "note: install libusb-1.0-0 (Debian/Ubuntu) for the evaluation parity tests"
  fi
fi
# The official Waymo message classes (the judge of tests/data/waymo) need protobuf<4.22, which our
# venv's protobuf is not: a venv of their own, installed without their TensorFlow dependencies.
# (pyarrow: the judge of the v2 Parquet layout reads our files and the official v2 component schemas.)
if [ ! -x .venv-waymo/bin/python ] || ! .venv-waymo/bin/python -c "import waymo_open_dataset.dataset_pb2, pyarrow" 2>/dev/null; then
  "$PY" -m venv .venv-waymo
  .venv-waymo/bin/python -m pip install -q 'protobuf<4.22' numpy pyarrow
  .venv-waymo/bin/python -m pip install -q --no-deps waymo-open-dataset-tf-2-12-0==1.6.7
fi
# nuscenes-devkit (the judge of tests/data/nuscenes; our own reader does the work) pins numpy<2, which
# our venv's numpy is not: a venv of its own.
if [ ! -x .venv-nuscenes/bin/python ] || ! .venv-nuscenes/bin/python -c "import nuscenes.nuscenes" 2>/dev/null; then
  "$PY" -m venv .venv-nuscenes
  .venv-nuscenes/bin/python -m pip install -q 'numpy<2' nuscenes-devkit==1.2.0
fi
echo "deltaflow is set up in $(pwd)/.venv"
