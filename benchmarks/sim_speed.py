"""Speed of the LiDAR simulator: seconds and points per sweep, and the time for a whole log.

Run on one core:  OMP_NUM_THREADS=1 python benchmarks/sim_speed.py [--preset av2] [--frames 150]
Simulates one log (ray casting + writing the AV2 files to a temporary folder) and prints the figures.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="av2")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from deltaflow.sim import simulate_dataset
    from deltaflow.sim.presets import get_preset
    from deltaflow.sim.simulate import log_rng, simulate_log

    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    cfg = get_preset(args.preset)
    t0 = time.perf_counter()
    log = simulate_log(cfg, args.frames, log_rng(args.seed, 0))
    cast_s = time.perf_counter() - t0
    counts = np.array([len(s.points_ego) for s in log.sweeps])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        simulate_dataset(tmp, 1, args.frames, seed=args.seed, preset=args.preset, progress=False)
        total_s = time.perf_counter() - t0
    rays = sum(len(u.elevations) * u.num_azimuths for u in log.units)
    print(f"preset {args.preset}: {len(log.units)} unit(s), {rays} rays per sweep, "
          f"{len(log.scene.agents)} agents, {len(log.scene.static_surface)} static primitives "
          f"(OMP_NUM_THREADS={threads}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())})")
    print(f"ray casting   : {cast_s / args.frames:.3f} s per sweep")
    print(f"points/sweep  : mean {counts.mean():.0f} (min {counts.min()}, max {counts.max()})")
    print(f"full log      : {total_s:.1f} s for {args.frames} sweeps incl. writing AV2 files "
          f"({total_s / args.frames:.3f} s per sweep)")


if __name__ == "__main__":
    main()
