"""``deltaflow label LOGS…``: self-supervision labels (DUFOMap dynamic/static + HDBSCAN clusters) into
preprocessed HDF5 logs, for SeFlow / TeFlow training without ground truth."""
from __future__ import annotations

import argparse

DESCRIPTION = """\
Per-point dynamic/static labels of every sweep (DUFOMap over the whole log in the world frame, then a
vote of connected components) and HDBSCAN clusters of the dynamic points, written into each log file
as the datasets `dufo_label` and `label` (versioned by the file attributes ssl_label_version and
ssl_label_options). Logs already labelled with the same settings are skipped (resumable); each file
is rewritten atomically. A log of one sweep, an empty sweep or a sweep without dynamic points gets
valid empty labels. The DUFOMap voxel and the vote follow the sensor's beam spacing, measured from the
points ("auto": 0.2 m / 0.3 m / 35 % with beams under 1° apart, 0.3 m / 0.5 m / 20 % at 1° and more,
e.g. a VLP-16 or an HDL-32E); a number sets one for every log. Then train with e.g. `deltaflow train --preset deltaflow-teflow-cpu-small --data DIR`."""


def _auto_or_number(flag: str):
    def parse(text: str):
        if text == "auto":
            return text
        try:
            return float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} needs a number or 'auto', got {text!r}") from None
    return parse


def _origin(text: str) -> tuple[float, float, float]:
    parts = [p for p in text.replace(",", " ").split() if p]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"--sensor-origin needs X,Y,Z (three numbers), got {text!r}")
    try:
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sensor-origin needs three numbers, got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser("label", help="self-supervision labels (DUFOMap + HDBSCAN) into preprocessed logs",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", help="preprocessed .h5 log files or folders of them")
    p.add_argument("--resolution", type=_auto_or_number("--resolution"), default="auto",
                   help="DUFOMap voxel size in metres (default auto: 0.2, or 0.3 for beams ≥ 1° apart)")
    p.add_argument("--d-s", type=float, default=0.2, help="DUFOMap hit inflation d_s in metres (default 0.2)")
    p.add_argument("--d-p", type=int, default=1, help="DUFOMap free-space margin d_p in voxels (default 1)")
    p.add_argument("--sensor-origin", type=_origin, default=None, metavar="X,Y,Z",
                   help="LiDAR position in the points' frame, the rays' origin (default: AV2 logs the up "
                        "LiDAR's mounting 1.35,0,1.64; other sources 0,0,0)")
    p.add_argument("--vote-fraction", type=_auto_or_number("--vote-fraction"), default="auto",
                   help="dynamic share that makes a connected component dynamic (default auto: 0.35, or 0.2 for "
                        "beams ≥ 1° apart; 0 = no vote)")
    p.add_argument("--vote-voxel", type=_auto_or_number("--vote-voxel"), default="auto",
                   help="voxel of the vote's connected components in metres (default auto: 0.3, or 0.5 for beams "
                        "≥ 1° apart)")
    p.add_argument("--min-cluster-size", type=int, default=20, help="HDBSCAN min cluster size (default 20)")
    p.add_argument("--cluster-epsilon", type=float, default=0.7, help="HDBSCAN cluster selection ε in metres (0.7)")
    p.add_argument("--threads", type=int, default=0, help="DUFOMap threads (default 0 = all)")
    p.add_argument("--overwrite", action="store_true", help="label again logs that already have these labels")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    from deltaflow.data.selfsupervised import LabelConfig

    return LabelConfig(resolution_m=args.resolution, d_s=args.d_s, d_p=args.d_p, sensor_origin_m=args.sensor_origin,
                       vote_min_fraction=args.vote_fraction or None, vote_voxel_m=args.vote_voxel,
                       min_cluster_size=args.min_cluster_size,
                       cluster_epsilon_m=args.cluster_epsilon, num_threads=args.threads)


def print_summaries(summaries) -> int:
    """One line per log (failures on stderr); the exit status (1 when any log failed)."""
    import sys

    failed = 0
    for s in summaries:
        if s.error:
            failed += 1
            print(f"deltaflow label: error: {s.error if str(s.path) in s.error else f'{s.path}: {s.error}'}",
                  file=sys.stderr)
        elif s.skipped:
            print(f"{s.path}: already labelled ({s.sweeps} sweeps)")
        else:
            share = s.dynamic_points / max(1, s.points)
            notes = "".join(f"; {n}" for n in s.notes)
            print(f"{s.path}: {s.sweeps} sweeps, {s.dynamic_points:,} dynamic points ({share:.1%}), "
                  f"{s.clusters} clusters, {s.seconds_per_sweep:.2f} s/sweep{notes}")
    return 1 if failed else 0


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from deltaflow.data.selfsupervised import label_logs

    try:
        config = config_from_args(args)
    except ValidationError as err:
        raise ValueError(f"bad label setting: {err.errors()[0]['loc'][0]}: {err.errors()[0]['msg']}") from None
    return print_summaries(label_logs(args.logs, config, overwrite=args.overwrite, progress=not args.no_progress))
