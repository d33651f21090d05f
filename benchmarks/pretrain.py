"""The bundled weights' recipe: ``deltaflow.load("deltaflow-sim")``, trained on simulated logs only.

    python benchmarks/pretrain.py [--out DIR] [--steps 6000] [--logs-per-rig 24] [--frames 30] [--seed 0]
                                  [--export deltaflow/weights/deltaflow-sim.safetensors]

1. Data: ``--logs-per-rig`` logs of ``--frames`` sweeps for each rig of ``RIGS`` (AV2's two VLP-32C,
   HDL-64E, OS1-128, VLP-16, Waymo's TOP), every log with its own sensor and traffic drawn by
   ``DomainRandomisation`` (beam and return dropout, range noise, point density, mounting height,
   moving-object mix), preprocessed with the AV2 pipeline; one more log per rig is held out.
2. Training: the ``deltaflow-cpu-small`` preset, 5 frames, the cosine schedule over ``--steps`` steps
   (``RECIPE``), checkpointed every 10 minutes and resumed from its last checkpoint when the command is run
   again: a recipe of several sittings is the same command run until it reports the last step.
3. Held-out scores per rig (official three-way EPE and Mean Dynamic, beside ego-motion flow) and the
   export: the weights as a safetensors file whose header records this command, the steps, the wall
   time summed over the sittings, the host and the data (``model.weights.report()`` prints them).

Everything is cached under ``--out``; a finished stage is skipped. ``--steps`` and the data settings are
part of the run: changing them on a resume is refused (the trainer's resume check).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

RIGS = ("av2", "hdl64", "os128", "vlp16", "waymo")
PRESET = "deltaflow-cpu-small"
# The preset's recipe (an epoch is about 1,700 steps: 120 logs × 29 samples, batch 2; its 0.5-epoch warm-up is
# ~14 % of 6,000 steps); the cosine schedule spans --steps.
RECIPE = ["model.num_frames=5", "train.max_epochs=1000", "train.progress_bar=false",
          "train.checkpoint_every_minutes=10", "train.log_every_n_steps=50"]
STATE = "pretrain.json"


def _state(out: Path) -> dict:
    p = out / STATE
    return json.loads(p.read_text()) if p.is_file() else {"sittings": []}


def _save_state(out: Path, state: dict) -> None:
    from deltaflow.atomic_write import write_text

    write_text(out / STATE, json.dumps(state, indent=1))


def prepare_data(out: Path, logs_per_rig: int, frames: int, seed: int, workers: int) -> dict:
    """Simulate and preprocess every rig's logs (cached, resumable); returns the data description."""
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset
    from deltaflow.sim.randomise import DomainRandomisation

    dr = DomainRandomisation()
    for r, rig in enumerate(RIGS):
        for split, n, s in (("train", logs_per_rig, seed + 1000 * r), ("heldout", 1, seed + 1000 * r + 500)):
            raw = out / "raw" / split / rig
            t = time.time()
            simulate_dataset(raw, num_logs=n, num_frames=frames if split == "train" else 40, seed=s, preset=rig,
                             randomise=dr, progress=False)
            dest = out / "h5" / ("train" if split == "train" else f"heldout_{rig}")
            # The simulator's poses are exact by construction; the registration check's false alarms on
            # sparse randomised rigs (a 16-beam unit with beams lost) would only drop good logs.
            summary = preprocess_av2(raw, dest, workers=workers, progress=False, write_index=False, trust_poses=True)
            if not summary.ok:
                raise RuntimeError(f"preprocessing {raw} failed: {summary}")
            print(f"[data] {rig} {split}: {n} logs (seed {s}) ready in {time.time() - t:.0f} s", flush=True)
    return {"rigs": list(RIGS), "logs_per_rig": logs_per_rig, "frames_per_log": frames, "seed": seed,
            "heldout": "1 log × 40 sweeps per rig (seed + 1000·rig + 500)",
            "randomisation": dr.model_dump(mode="json")}


def run_config(out: Path, steps: int, seed: int, extra: tuple[str, ...] = ()):
    from deltaflow.train.config import load_run_config

    return load_run_config(PRESET, RECIPE + list(extra) + [f"train.max_steps={steps}", f"train.seed={seed}", "data.val=null",
                                             f"train.output_dir={out / 'runs'}", "train.run_name=pretrain"])


def train(out: Path, steps: int, seed: int, hours: float | None, extra: tuple[str, ...] = ()) -> tuple[int, float]:
    """Train (or resume) to ``steps``, this sitting for at most ``hours``; returns (the step reached, this
    sitting's wall seconds)."""
    from deltaflow.train.run import last_checkpoint, train as fit

    cfg = run_config(out, steps, seed, extra)
    resume = "last" if last_checkpoint(cfg).is_file() else None
    t = time.time()
    limit = {} if hours is None else {"max_time": {"seconds": int(hours * 3600)}}
    trainer, _ = fit(cfg, out / "h5", resume=resume, echo=lambda line: print(f"[train] {line}", flush=True),
                     enable_model_summary=False, **limit)
    return int(trainer.global_step), time.time() - t


def heldout_scores(model, out: Path) -> dict:
    import deltaflow
    from deltaflow.metrics import evaluate_logs

    ego, res = deltaflow.load("ego-motion", device="cpu"), {}
    for rig in RIGS:
        for name, m in (("model", model), ("ego_motion", ego)):
            r = evaluate_logs(out / "h5" / f"heldout_{rig}", model=m, index="eval")
            res.setdefault(rig, {})[name] = {"threeway": r["threeway"]["mean"],
                                             "dynamic_mean": r["bucketed"]["dynamic"]["mean"]}
        d = res[rig]
        print(f"[heldout] {rig:6s} three-way {d['model']['threeway']:.4f} m (ego {d['ego_motion']['threeway']:.4f})  "
              f"Mean Dynamic {d['model']['dynamic_mean']:.3f} (ego {d['ego_motion']['dynamic_mean']:.3f})", flush=True)
    return res


def export(out: Path, steps: int, seed: int, path: Path, data: dict, state: dict, scores: dict,
           extra: tuple[str, ...] = ()) -> Path:
    import torch

    import deltaflow
    from deltaflow.models.weights_file import save_weights
    from deltaflow.train.run import last_checkpoint

    ckpt = last_checkpoint(run_config(out, steps, seed, extra))
    model = deltaflow.load(ckpt, device="cpu")
    # our own checkpoint, written by this script: its optimiser step count
    done = int(torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"])
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    wall = sum(s["wall_s"] for s in state["sittings"])
    provenance = {
        "name": path.stem,
        "recipe": {"command": state["command"], "preset": PRESET, "overrides": RECIPE + list(extra), "steps": steps,
                   "steps_done": done, "finished": done >= steps,
                   "wall_h": round(wall / 3600, 2), "sittings": len(state["sittings"]), "commit": commit,
                   "host": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
                           f"{torch.__version__}"},
        "data": (f"simulated only: {data['logs_per_rig']} logs × {data['frames_per_log']} sweeps per rig "
                 f"({', '.join(data['rigs'])}), domain randomisation (beam/return dropout, range noise, density, "
                 f"mounting height, traffic mix), seed {data['seed']}"),
        "heldout": scores,
    }
    return save_weights(model, path, provenance)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("/tmp/deltaflow_pretrain"))
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--logs-per-rig", type=int, default=24)
    ap.add_argument("--frames", type=int, default=30, help="sweeps per training log")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="preprocessing workers")
    ap.add_argument("--export", type=Path, default=REPO / "deltaflow" / "weights" / "deltaflow-sim.safetensors")
    ap.add_argument("--data-only", action="store_true", help="stop after the data stage")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override beside the recipe's (repeatable; part of the run and of the file's header)")
    ap.add_argument("--hours", type=float, default=None,
                    help="end this sitting after this much training (checkpointed; the same command continues)")
    ap.add_argument("--export-unfinished", action="store_true",
                    help="export the last checkpoint now, before the last step (its header says how far it got)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    state = _state(args.out)
    command = ("python benchmarks/pretrain.py " + f"--steps {args.steps} --logs-per-rig {args.logs_per_rig} "
               f"--frames {args.frames} --seed {args.seed}"
               + "".join(f" --override {o}" for o in args.override))
    if state.get("command", command) != command:
        ap.error(f"{args.out} holds the run of `{state['command']}`; use the same arguments or another --out")
    state["command"] = command
    data = prepare_data(args.out, args.logs_per_rig, args.frames, args.seed, args.workers)
    if args.data_only:
        return 0
    if not args.export_unfinished:
        step, wall = train(args.out, args.steps, args.seed, args.hours, tuple(args.override))
        state["sittings"].append({"ended": time.strftime("%Y-%m-%d %H:%M"), "step": step, "wall_s": round(wall)})
        _save_state(args.out, state)
        print(f"[train] step {step} of {args.steps} ({wall / 60:.0f} min this sitting, "
              f"{sum(s['wall_s'] for s in state['sittings']) / 3600:.2f} h in all)", flush=True)
        if step < args.steps:
            print("[train] not finished: run the same command again to continue", flush=True)
            return 0
    import deltaflow
    from deltaflow.train.run import last_checkpoint

    ckpt = last_checkpoint(run_config(args.out, args.steps, args.seed, tuple(args.override)))
    if not ckpt.is_file():
        ap.error(f"no checkpoint under {args.out} to export yet")
    model = deltaflow.load(ckpt, device="cpu")
    scores = heldout_scores(model, args.out)
    path = export(args.out, args.steps, args.seed, args.export, data, state, scores, tuple(args.override))
    print(f"[export] {path} ({path.stat().st_size / 2**20:.1f} MiB)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
