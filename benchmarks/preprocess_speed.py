"""Preprocessing speed: frames per second per worker and peak memory.

Default: the real AV2 sample (2 sweeps, ~99k points each), repeated as N symlinked logs so the pool has
work, at each ``--workers`` setting.

``--all``: every source in one run, one worker each, at its dataset's native point count, on
simulated logs of ``--frames`` frames (AV2: two VLP-32C ≈ 100k points; nuScenes: HDL-32E LIDAR_TOP at
20 Hz, resampled to 10 Hz; Waymo: TOP ≈ 150k; KITTI, folder and ROS 2 bag: a 64-beam unit; TruckScenes: the
simulator's two side LiDARs; ZOD: the VLS-128 at 0.2°). Each
conversion runs the CLI in a fresh process; the per-log poses check (a fixed cost per log) is timed
apart and also amortised over the dataset's native log length. ``--old TREE`` times a second checkout
(e.g. a git worktree of an earlier commit) interleaved with this one, source by source, and prints the
ratios; ``--keep DIR`` leaves each tree's files there for ``benchmarks/same_outputs.py``. Beside them,
where one exists, the official tool's read of the same input (av2's scene-flow loader, the nuScenes
devkit, Waymo's range-image conversion: ``benchmarks/official_read_speed.py`` in .venv-nuscenes /
.venv-waymo).

    python benchmarks/preprocess_speed.py [--repeats 16] [--workers 1 2] [--raw ../shared/data/av2_sample/sensor/val]
    python benchmarks/preprocess_speed.py --all [--frames 150] [--inputs DIR] [--old TREE] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
SOURCES = ("av2", "nuscenes", "waymo", "kitti", "folder", "bag", "truckscenes", "zod")
# Frames of a dataset's log, for the amortised poses check: AV2 logs ≈ 15 s at 10 Hz, a nuScenes scene
# 20 s (400 sweeps at 20 Hz → 200 frames at 10 Hz), a Waymo segment ≈ 198 frames, a KITTI sequence ≥ 271, a
# TruckScenes scene 20 s at 10 Hz, a ZOD sequence ≈ 20 s (every 4th 40 Hz camera frame: 10 Hz).
NATIVE_FRAMES = {"av2": 150, "nuscenes": 200, "waymo": 198, "kitti": 271, "folder": 150, "bag": 150,
                 "truckscenes": 200, "zod": 200}
OFFICIAL = {"av2": "this python (av2)", "nuscenes": ".venv-nuscenes", "waymo": ".venv-waymo"}


def _mirror(src: Path, dst: Path) -> None:
    for root, _, files in os.walk(src):
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            os.symlink(Path(root) / f, dst / rel / f)


def run_one(raw: Path, workers: int) -> None:
    """Child process: one preprocessing run, prints its figures (peak memory of it and its workers)."""
    from deltaflow.data.preprocess import preprocess_av2

    with tempfile.TemporaryDirectory() as out:
        s = preprocess_av2(raw, out, workers=workers, progress=False, write_index=False)
    assert s.ok, str(s)
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    fps = s.frames / s.seconds
    mem = f"peak RSS {self_mb:.0f} MiB (inline, no pool)" if workers == 1 else \
        f"peak RSS main {self_mb:.0f} MiB, largest worker {child_mb:.0f} MiB"
    print(f"workers {workers}: {s.frames} frames ({s.points:,} points) in {s.seconds:.2f} s = {fps:.2f} frames/s, "
          f"{fps / workers:.2f} frames/s per worker (pool start-up included); {mem}")


# --- --all: every source ------------------------------------------------------------------------

def amortised_rate(frames: int, seconds: float, check_seconds: float, native_frames: int) -> float:
    """Frames per second of a log of ``native_frames`` frames: the per-frame time measured without the
    poses check, plus the check's fixed cost spread over the native log."""
    per_frame = (seconds - check_seconds) / frames
    return 1.0 / (per_frame + check_seconds / native_frames)


def cli_args(source: str, inp: Path, out: Path) -> list[str]:
    """The ``deltaflow preprocess`` command line of one source's input (as ``make_inputs`` lays it out)."""
    return {
        "av2": ["av2", str(inp / "av2"), str(out)],
        "nuscenes": ["nuscenes", str(inp / "nuscenes"), str(out), "--version", "v1.0-mini"],
        "waymo": ["waymo", str(inp / "waymo"), str(out)],
        "kitti": ["kitti", str(inp / "kitti" / "00"), str(out / "kitti.h5")],
        "folder": ["folder", str(inp / "folder"), str(out / "folder.h5")],
        "bag": ["rosbag", str(inp / "bag"), str(out / "bag.h5"), "--lidar-topic", "/points", "--pose-topic", "/odom"],
        "truckscenes": ["truckscenes", str(inp / "truckscenes"), str(out), "--version", "v1.0-mini"],
        "zod": ["zod", str(inp / "zod"), str(out), "--version", "mini"],
    }[source] + ["--no-progress"]


def make_inputs(inp: Path, frames: int, seed: int = 0) -> None:
    """Simulated raw inputs of every source (skipped where ``inp`` has them already)."""
    import numpy as np

    from deltaflow.cli.main import main as cli
    from deltaflow.sim.presets import get_preset
    from deltaflow.sim.rosbag_writer import write_log_as_bag
    from deltaflow.sim.simulate import log_rng, simulate_log

    def sim(name: str, *args: str) -> None:
        if not (inp / name).is_dir():
            assert cli(["simulate", str(inp / name), "--logs", "1", "--seed", str(seed), "--no-progress", *args]) == 0
    sim("av2", "--frames", str(frames))
    sim("nuscenes", "--frames", str(2 * frames), "--format", "nuscenes")   # 20 Hz sweeps, 10 Hz frames
    sim("waymo", "--frames", str(frames), "--format", "waymo")
    sim("kitti", "--frames", str(frames), "--format", "kitti")
    sim("truckscenes", "--frames", str(frames), "--format", "truckscenes")
    if not (inp / "zod").is_dir():         # the VLS-128 at its native 0.2° (10 Hz): the CLI's default is 0.4°
        from deltaflow.sim.zod_writer import simulate_zod
        simulate_zod(inp / ".zod", 1, frames, seed=seed, preset="av2", azimuth_step_deg=0.2, progress=False)
        (inp / ".zod").rename(inp / "zod")
    if not (inp / "folder").is_dir():      # a 64-beam unit's scans as .npy files + poses.npy
        log = simulate_log(get_preset("hdl64"), frames, log_rng(seed, 0))
        tmp = inp / ".folder"
        tmp.mkdir(parents=True, exist_ok=True)
        for i, s in enumerate(log.sweeps):
            np.save(tmp / f"{i:06d}.npy", s.points_ego.astype(np.float32))
        np.save(tmp / "poses.npy", np.asarray(log.city_SE3_ego))
        tmp.rename(inp / "folder")
    if not (inp / "bag").exists():         # the same scans as a ROS 2 bag (PointCloud2 + Odometry)
        with tempfile.TemporaryDirectory() as t:
            assert cli(["preprocess", *cli_args("folder", inp, Path(t))]) == 0
            write_log_as_bag(Path(t) / "folder.h5", inp / "bag")


def child_all(source: str, inp: Path, out: Path) -> None:
    """Child process (PYTHONPATH = the tree timed): one CLI conversion; prints one JSON line."""
    t = time.perf_counter()
    import deltaflow.data.ingest.writer as writer
    from deltaflow.cli.main import build_parser, main as cli

    build_parser()      # the CLI's imports (torch among them) once, before the clock: a start-up cost per run
    startup = time.perf_counter() - t

    checked = []
    verify = writer.verify_poses

    def timed_verify(*a, **k):
        t = time.perf_counter()
        try:
            return verify(*a, **k)
        finally:
            checked.append(time.perf_counter() - t)
    writer.verify_poses = timed_verify
    t, c = time.perf_counter(), time.process_time()
    rc = cli(["preprocess", *cli_args(source, inp, out)])
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    assert rc == 0, f"{source}: preprocess exited {rc}"
    import h5py

    frames = points = 0
    for f in sorted(out.rglob("*.h5")):
        with h5py.File(f, "r") as h5:
            for g in h5.values():
                if isinstance(g, h5py.Group) and "lidar" in g:
                    frames += 1
                    points += len(g["lidar"])
    import deltaflow

    print(json.dumps({"tree": str(Path(deltaflow.__file__).parents[1]), "frames": frames, "points": points,
                      "wall_s": wall, "cpu_s": cpu, "check_s": sum(checked), "startup_s": startup,
                      "peak_mb": _own_peak_mb()}))


def _own_peak_mb() -> float:
    """This process's peak RSS (VmHWM): ru_maxrss would carry over the parent's peak across fork + exec, and
    the parent holds the simulated inputs (every run then reported the same 2 GiB)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def time_tree(tree: Path, source: str, inp: Path, keep: Path | None) -> dict:
    with tempfile.TemporaryDirectory() as t:
        out = Path(t) if keep is None else keep / tree.name / source
        out.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONPATH=str(tree))
        r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_all_child", source, str(inp), str(out)],
                           check=True, capture_output=True, text=True, env=env, cwd=tree)
        return json.loads(r.stdout.strip().splitlines()[-1])


def official(source: str, inp: Path) -> str:
    python = Path(sys.executable) if source == "av2" else REPO / OFFICIAL[source] / "bin" / "python"
    if not python.is_file():
        return f"skipped ({OFFICIAL[source]} missing)"
    r = subprocess.run([str(python), str(REPO / "benchmarks" / "official_read_speed.py"), source, str(inp / {
        "av2": "av2", "nuscenes": "nuscenes", "waymo": "waymo"}[source])], capture_output=True, text=True)
    if r.returncode:
        return f"failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}"
    d = json.loads(r.stdout.strip().splitlines()[-1])
    return f"{d['frames'] / d['wall_s']:.2f} frames/s ({d['what']})"


def row(name: str, d: dict, native: int) -> str:
    fps = d["frames"] / d["wall_s"]
    return (f"  {name:>4}: {d['frames']} frames × {d['points'] / d['frames'] / 1e3:.0f}k points: {fps:6.2f} frames/s "
            f"({d['frames'] / d['cpu_s']:.2f} per CPU-second), poses check {d['check_s']:.2f} s, at {native} frames "
            f"{amortised_rate(d['frames'], d['wall_s'], d['check_s'], native):6.2f} frames/s; peak RSS {d['peak_mb']:.0f} MiB; "
            f"CLI start-up {d.get('startup_s', 0):.1f} s (not counted)")


def run_all(args) -> None:
    inp = args.inputs or Path(tempfile.mkdtemp(prefix="deltaflow-preprocess-inputs-"))
    make_inputs(inp, args.frames)
    trees = [REPO] + ([args.old.resolve()] if args.old else [])
    print(f"cpu cores: {os.cpu_count()}; inputs {inp} ({args.frames} frames per log); one worker per source")
    for source in args.sources:
        native = NATIVE_FRAMES[source]
        print(f"{source} — load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
        res = {}
        for tree in (trees[::-1] if len(trees) > 1 else trees):     # old first, then new, back to back
            try:
                res[tree] = time_tree(tree, source, inp, args.keep)
            except subprocess.CalledProcessError as err:
                if tree == REPO:
                    raise
                last = (err.stderr or "").strip().splitlines()[-1:] or ["?"]
                print(f"   old: failed ({last[0][:120]}): a source the old tree lacks?", flush=True)
                continue
            print(row("new" if tree == REPO else "old", res[tree], native), flush=True)
        if args.old and len(res) == 2:
            new, old = res[REPO], res[trees[1]]
            print(f"  new/old: {old['wall_s'] / new['wall_s']:.2f}× wall, {old['cpu_s'] / new['cpu_s']:.2f}× CPU time")
        if source in OFFICIAL:
            print(f"  official: {official(source, inp)}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--raw", type=Path, default=REPO.parent / "shared" / "data" / "av2_sample" / "sensor" / "val")
    ap.add_argument("--repeats", type=int, default=16)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--all", action="store_true", help="every source, one worker, simulated native-size logs")
    ap.add_argument("--sources", nargs="+", choices=SOURCES, default=list(SOURCES))
    ap.add_argument("--frames", type=int, default=150, help="--all: frames per simulated log (default 150)")
    ap.add_argument("--inputs", type=Path, default=None, help="--all: folder of (cached) simulated inputs")
    ap.add_argument("--old", type=Path, default=None, help="--all: a second tree to time beside this one")
    ap.add_argument("--keep", type=Path, default=None, help="--all: keep each tree's outputs in KEEP/<tree>/<source>")
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_raw_copy", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_all_child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child is not None:
        run_one(args._raw_copy, args._child)
        return
    if args._all_child is not None:
        source, inp, out = args._all_child
        child_all(source, Path(inp), Path(out))
        return
    if args.all:
        run_all(args)
        return
    print(f"cpu cores: {os.cpu_count()}, log {LOG} repeated {args.repeats}×")
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw"
        for i in range(args.repeats):
            _mirror(args.raw / LOG, raw / f"{LOG[:-4]}{i:04d}")
        for w in args.workers:  # a fresh process per setting so peak memory is per run
            subprocess.run([sys.executable, __file__, "--_child", str(w), "--_raw_copy", str(raw)], check=True,
                           env=dict(os.environ, PYTHONPATH=str(REPO)))


if __name__ == "__main__":
    main()
