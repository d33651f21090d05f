"""``deltaflow train --preset P --data DIR [section.key=value ...]``: train a model with Lightning."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a scene-flow model on preprocessed HDF5 logs",
        description="Train on preprocessed logs (DIR/<data.train>, validation on DIR/<data.val>). "
        "Dotted overrides change any preset key, e.g. train.lr=1e-3 data.batch_size=4 train.devices=2. "
        "Several devices or nodes run DDP (gloo on CPU, NCCL on GPU); under SLURM Lightning reads the "
        "allocation and requeues on pre-emption. The run folder <train.output_dir>/<train.run_name> holds "
        "checkpoints/last.ckpt (refreshed every train.checkpoint_every_minutes and at every epoch end: "
        "continue with --resume last), the top-k checkpoints by validation metric and the TensorBoard log.",
    )
    p.add_argument("--preset", required=True, help="preset name (see `deltaflow info`) or a YAML file")
    p.add_argument("--data", help="folder holding the train/val split folders")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--resume", metavar="CKPT",
                       help="continue a training: 'last' (this run's checkpoints/last.ckpt; a fresh start when there "
                            "is none yet) or a training checkpoint written by `deltaflow train`")
    start.add_argument("--init", metavar="WEIGHTS",
                       help="start a new training from these model weights: bundled ones (deltaflow-sim), a "
                            ".safetensors weights file, a deltaflow model file, a `deltaflow train` checkpoint or a "
                            "reference OpenSceneFlow checkpoint: fine-tuning")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration as JSON and exit")
    p.add_argument("overrides", nargs="*", metavar="section.key=value",
                   help="preset keys to change, e.g. train.max_steps=2000 model.num_frames=2 data.augment=null")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from deltaflow.train.config import load_run_config

    config = load_run_config(args.preset, args.overrides)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    if args.data is None:
        raise ValueError("--data DIR is required to train (the folder with the train/val split folders)")
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    from deltaflow.train.run import NothingToTrain, check_run_folder, resolve_resume, train

    check_run_folder(config, resolve_resume(config, args.resume))
    echo = print if rank_zero_only.rank == 0 else None   # DDP ranks run this command too: one voice
    try:
        trainer, _ = train(config, args.data, resume=args.resume, init=args.init, echo=echo)
    except NothingToTrain as done:
        if not done.own_run:
            raise
        if echo:   # this run is complete: as after its last step, nothing to do
            echo(str(done))
            _report(config, None, done.progress)
        return 0
    if trainer.is_global_zero:
        _report(config, trainer)
    return 0


def _report(config, trainer, progress=None) -> None:
    from deltaflow.train.run import find_last_checkpoint_callback, last_checkpoint, run_dir, tensorboard_dir

    print(f"run folder: {run_dir(config)}")
    print(f"tensorboard: {tensorboard_dir(config)}")
    last = None if trainer is None else find_last_checkpoint_callback(trainer)
    if last is not None and last.saved is not None:
        print(f"last checkpoint: {last.path} ({last.saved}; continue with --resume last)")
    elif progress is not None:
        print(f"last checkpoint: {last_checkpoint(config)} ({progress})")
    best = None if trainer is None else trainer.checkpoint_callback
    if best is not None and getattr(best, "best_model_score", None) is not None and best.best_model_path:
        print(f"best checkpoint: {best.best_model_path} ({best.monitor} = {float(best.best_model_score):.4f})")
