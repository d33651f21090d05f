"""A run's checkpoints: where they live, how they are written, and which ones a run may resume.

``<train.output_dir>/<train.run_name>/checkpoints`` holds the top-k checkpoints by the validation metric
(:class:`TopKCheckpoint`) and exactly one resumable ``last.ckpt`` (:class:`LastCheckpoint`), refreshed
every ``train.checkpoint_every_minutes`` and ``checkpoint_every_n_steps``, at the last step and at the
end of every epoch; every file is written atomically (:class:`AtomicCheckpointIO`). :func:`check_resume`
refuses, before anything is built or written, a checkpoint a run cannot continue (weights only, another
model config or seed, nothing left to train) with a message naming the fix; :func:`load_init_weights`
starts a new training from any checkpoint's weights (``deltaflow train --init``).
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning as L
from lightning.fabric.plugins.environments import SLURMEnvironment
from lightning.pytorch.callbacks import Checkpoint, ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO

from deltaflow.atomic_write import atomic_path, stale_temporaries
from deltaflow.config import ConfigError
from deltaflow.train.config import RunConfig

if TYPE_CHECKING:
    from deltaflow.train.module import SceneFlowModule

LAST = "last.ckpt"
TENSORBOARD_VERSION = 0   # one fixed TensorBoard run per run folder (version_0, as a first run always had)


def run_dir(config: RunConfig) -> Path:
    t = config.train
    return Path(t.output_dir) / (t.run_name or config.preset or "run")


def last_checkpoint(config: RunConfig) -> Path:
    """The run's one resumable checkpoint (what ``--resume last`` reads)."""
    return run_dir(config) / "checkpoints" / LAST


def tensorboard_dir(config: RunConfig) -> Path:
    return run_dir(config) / "tensorboard" / f"version_{TENSORBOARD_VERSION}"


# --- progress of a checkpoint --------------------------------------------------------------------
@dataclass(frozen=True)
class Progress:
    """Optimiser steps and complete epochs a checkpoint holds (what a resume starts from)."""

    step: int
    epochs: int

    @classmethod
    def of_trainer(cls, trainer: L.Trainer) -> "Progress":
        # At the end of an epoch (its last batch done) the epoch counts, though Lightning has not
        # advanced current_epoch yet; a checkpoint stores that same current_epoch.
        done = bool(trainer.fit_loop.epoch_loop.batch_progress.is_last_batch)
        return cls(int(trainer.global_step), int(trainer.current_epoch) + done)

    @classmethod
    def of_checkpoint(cls, raw: dict[str, Any]) -> "Progress":
        batches = raw.get("loops", {}).get("fit_loop", {}).get("epoch_loop.batch_progress", {})
        return cls(int(raw.get("global_step", 0)), int(raw.get("epoch", 0)) + bool(batches.get("is_last_batch")))

    def __str__(self) -> str:
        return f"step {self.step}, {self.epochs} complete epoch{'' if self.epochs == 1 else 's'}"


# --- checkpoint writing --------------------------------------------------------------------------
class AtomicCheckpointIO(TorchCheckpointIO):
    """Every checkpoint goes to a hidden temporary renamed onto its name: a run killed while saving
    leaves the previous last.ckpt intact, never a truncated one."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        with atomic_path(path, writer_errors=(RuntimeError,)) as tmp:   # torch's zip writer: RuntimeError
            super().save_checkpoint(checkpoint, tmp, storage_options)


class LastCheckpoint(Checkpoint):
    """The run's one resumable ``last.ckpt``.

    Saved after a training batch when ``every_n_steps`` steps or ``every_minutes`` have passed, at the
    last step and when training is told to stop, and at the end of every complete epoch, after its
    validation. Lightning resumes exactly (same batches, same epoch shown) only from the loop state of
    a batch's end: an epoch-end save keeps the loop state of the epoch's last batch, with the model,
    optimiser and callbacks (the top-k ranking) as they are after validation, which leaves them as they
    were. Being a ``Checkpoint``, Lightning runs it after the other callbacks, so it sees a stop they ask
    for in the same batch.
    """

    def __init__(self, path: str | Path, every_n_steps: int | None = None, every_minutes: float | None = None):
        self.path = Path(path)
        self.every_n_steps = every_n_steps
        self.every_s = None if every_minutes is None else 60.0 * every_minutes
        self.saved: Progress | None = None
        self._last_save = time.monotonic()
        self._seen_step = 0
        self._epoch_end_loop: dict | None = None   # fit-loop state after the last batch of the epoch
        self._loop_to_save: dict | None = None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if trainer.is_global_zero:
            for tmp in stale_temporaries(self.path):   # left by a run killed while saving
                tmp.unlink(missing_ok=True)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._last_save = time.monotonic()
        self._seen_step = trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, *args) -> None:
        step, stepped = trainer.global_step, trainer.global_step != self._seen_step
        self._seen_step = step
        if not stepped:   # inside a gradient accumulation: its partial gradients are not saved
            return
        if trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            self._epoch_end_loop = copy.deepcopy(trainer.fit_loop.state_dict())
        due = (trainer.should_stop or 0 < trainer.max_steps <= step
               or bool(self.every_n_steps and step % self.every_n_steps == 0)
               or (self.every_s is not None and time.monotonic() - self._last_save >= self.every_s))
        # Every rank takes part in a save (it ends with a barrier): rank 0's decision (its clock) holds.
        if trainer.strategy.broadcast(due):
            self._save(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._epoch_end_loop is not None:   # the epoch ran to its last batch (not cut short)
            self._save(trainer, loop=self._epoch_end_loop)
            self._epoch_end_loop = None

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        if self._loop_to_save is not None:
            checkpoint["loops"]["fit_loop"] = self._loop_to_save

    def _save(self, trainer: L.Trainer, loop: dict | None = None) -> None:
        self._loop_to_save = loop
        try:
            trainer.save_checkpoint(self.path)
        finally:
            self._loop_to_save = None
        self.saved = Progress.of_trainer(trainer)
        self._last_save = time.monotonic()


class TopKCheckpoint(ModelCheckpoint):
    """Top-k checkpoints by the validation metric, ranked within their own run folder: resuming another
    run's checkpoint starts a fresh ranking here instead of pointing at that run's files."""

    @property
    def state_key(self) -> str:
        # ModelCheckpoint's key, so the ranking saved by earlier versions of deltaflow is restored too.
        return super().state_key.replace(type(self).__qualname__, ModelCheckpoint.__qualname__, 1)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("dirpath") == self.dirpath:
            super().load_state_dict(state_dict)


# --- resuming and starting -----------------------------------------------------------------------
class NothingToTrain(ValueError):
    """The checkpoint already reached max_steps / max_epochs. ``own_run``: it is this run's own
    checkpoint (the run is complete), not another run's started into a new folder."""

    def __init__(self, message: str, own_run: bool, progress: Progress):
        super().__init__(message)
        self.own_run, self.progress = own_run, progress


def resolve_resume(config: RunConfig, resume: str | Path | None) -> Path | None:
    """``last`` → the run's last.ckpt (None when there is none yet), a path → itself (must be a file)."""
    if resume is None:
        return None
    if str(resume) == "last":
        p = last_checkpoint(config)
        return p if p.is_file() else None
    p = Path(resume)
    if p.is_dir():
        raise FileNotFoundError(f"checkpoint {p} is a folder: give a .ckpt file, e.g. {p / 'checkpoints' / LAST}")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist: give a .ckpt file, or `--resume last` for this "
                                f"run's {last_checkpoint(config)}")
    return p


def _in_run_folder(path: Path, config: RunConfig) -> bool:
    return path.resolve().parent == last_checkpoint(config).parent.resolve()


def check_run_folder(config: RunConfig, resume: Path | None) -> None:
    """Refuse to start a training that would overwrite another one's last.ckpt (and mix their TensorBoard
    curves): a fresh start or a resume of another run's checkpoint in a folder that already holds one.
    A SLURM requeue (Lightning resumes from its ``hpc_ckpt_*.ckpt``) is let through."""
    last, folder = last_checkpoint(config), run_dir(config)
    if not last.is_file() or (resume is not None and _in_run_folder(resume, config)):
        return
    if SLURMEnvironment.detect() and any(folder.glob("hpc_ckpt_*.ckpt")):
        return
    if resume is None:
        raise ValueError(f"{folder} already holds a training ({last}): continue it with --resume last, or start a "
                         f"new one with train.run_name=NEW_NAME (or delete {folder})")
    raise ValueError(f"{folder} already holds a training ({last}) that resuming {resume} there would overwrite: "
                     f"resume into a new folder with train.run_name=NEW_NAME, or continue it with --resume last")


def model_differences(checkpoint_model: dict[str, Any], model) -> dict[str, tuple[Any, Any]]:
    """``{key: (checkpoint value, this run's value)}`` of two model configs, compared with defaults filled in."""
    from deltaflow.models.registry import build_config

    try:
        theirs = build_config(dict(checkpoint_model)).model_dump(mode="json")
    except ConfigError:   # a config this version no longer accepts: compare what it says
        theirs = dict(checkpoint_model)
    ours = model.model_dump(mode="json")
    return {k: (theirs.get(k), ours.get(k)) for k in sorted(set(theirs) | set(ours)) if theirs.get(k) != ours.get(k)}


def _describe_differences(diffs: dict[str, tuple[Any, Any]]) -> tuple[str, str]:
    """("key: checkpoint A, this run B; …", "model.key=A …") for a message and its fix."""
    said = "; ".join(f"model.{k}: checkpoint {a!r}, this run {b!r}" for k, (a, b) in diffs.items())
    fix = " ".join(f"model.{k}={json.dumps(a, separators=(',', ':'))}" for k, (a, _) in diffs.items() if a is not None)
    return said, fix


def _weights_only_hint(path: Path) -> str:
    return f"fine-tune from its weights with `deltaflow train ... --init {path}`"


def check_resume(config: RunConfig, path: Path) -> Progress:
    """Read ``path`` and refuse, before training, a checkpoint this run cannot continue. Returns its progress."""
    from deltaflow.models.checkpoint import FORMAT_KEY, LIGHTNING_CONFIG_KEY, read_checkpoint

    raw = read_checkpoint(path)
    if not isinstance(raw, dict) or "state_dict" not in raw:
        raise ValueError(f"{path} is not a training checkpoint (no state_dict): resume from a last.ckpt that "
                         f"`deltaflow train` wrote")
    if FORMAT_KEY in raw:
        raise ValueError(f"{path} is a deltaflow model file: it holds weights only (no optimiser or loop state), "
                         f"so there is no training to resume: {_weights_only_hint(path)}")
    hp = raw.get("hyper_parameters") or {}
    ours = hp.get(LIGHTNING_CONFIG_KEY)
    if not isinstance(ours, dict) or not isinstance(ours.get("model"), dict):
        what = "an OpenSceneFlow reference checkpoint" if "cfg" in hp else "not a deltaflow training checkpoint"
        raise ValueError(f"{path} is {what}: deltaflow can use its weights only, not resume its training state: "
                         f"{_weights_only_hint(path)}")
    if "loops" not in raw or "optimizer_states" not in raw:
        raise ValueError(f"{path} holds weights only (saved without the optimiser and loop state), so there is "
                         f"no training to resume: {_weights_only_hint(path)}")
    diffs = model_differences(ours["model"], config.model)
    if diffs:
        said, fix = _describe_differences(diffs)
        raise ValueError(f"{path} was trained with another model config than this run's ({said}): resume with the "
                         f"checkpoint's settings ({fix}), or {_weights_only_hint(path)}")
    trained = {"train.loss.name": ((ours.get("train") or {}).get("loss") or {}).get("name"),
               "data.train_index": (ours.get("data") or {}).get("train_index"),
               "data.train": (ours.get("data") or {}).get("train")}
    asked = {"train.loss.name": config.train.loss.name, "data.train_index": config.data.train_index,
             "data.train": config.data.train}
    other = [f"{k}={trained[k]} (this run: {asked[k]})" for k in trained if trained[k] is not None and trained[k] != asked[k]]
    if other:   # a resume continues one training; another recipe or other data is a new run from its weights
        raise ValueError(f"{path} was trained with {', '.join(other)}: resume with the checkpoint's settings, or "
                         f"{_weights_only_hint(path)} for a new run")
    seed = (ours.get("train") or {}).get("seed", config.train.seed)
    if seed != config.train.seed:
        raise ValueError(f"{path} was trained with train.seed={seed}, this run has train.seed={config.train.seed}: "
                         f"an exact resume replays the same batches, add train.seed={seed}")
    return _check_left_to_train(config, path, Progress.of_checkpoint(raw))


def _check_left_to_train(config: RunConfig, path: Path, done: Progress) -> Progress:
    t = config.train
    if t.max_steps > 0 and done.step >= t.max_steps:
        why = f"{path} is at step {done.step} and train.max_steps={t.max_steps}: raise train.max_steps above {done.step}"
    elif done.epochs >= t.max_epochs:
        why = (f"{path} has {done.epochs} complete epoch{'' if done.epochs == 1 else 's'} and "
               f"train.max_epochs={t.max_epochs}: raise train.max_epochs above {done.epochs}")
    else:
        return done
    raise NothingToTrain(f"nothing left to train: {why} to train longer", _in_run_folder(path, config), done)


def load_init_weights(module: "SceneFlowModule", path: str | Path) -> str:
    """Load the model weights of any checkpoint deltaflow reads (its own files, its training checkpoints,
    reference checkpoints) into ``module.model``, strictly. Returns a line saying what was loaded."""
    from deltaflow.models.checkpoint import (
        CheckpointContents,
        CheckpointError,
        load_state_strict,
        read_checkpoint,
        split_checkpoint,
    )

    from deltaflow.models.bundled import BUNDLED, PRETRAIN_HINT, bundled_path
    from deltaflow.models.weights_file import SUFFIX, read_weights

    if str(path) in BUNDLED:   # the weights that ship with deltaflow
        name, path = str(path), bundled_path(str(path))
        if not path.is_file():
            raise FileNotFoundError(f"--init {name}: its bundled weights are not in this build ({path} is missing); "
                                    f"they are made by {PRETRAIN_HINT}")
    path = Path(path)
    if path.suffix == SUFFIX:
        wf = read_weights(path)
        contents = CheckpointContents(wf.config, wf.state, "weights file")
    else:
        contents = split_checkpoint(read_checkpoint(path), path)
    model = module.run_config.model
    name = contents.config.get("name")
    if name != model.name:
        raise ValueError(f"--init {path}: it holds model {name!r} and this run trains {model.name!r}: start from a "
                         f"checkpoint of {model.name!r}, or train {name!r} (a preset with model.name={name})")
    diffs = model_differences(contents.config, model)
    said, fix = _describe_differences(diffs)
    try:
        load_state_strict(module.model, contents.state, path)
    except CheckpointError as err:
        if not diffs:
            raise
        keys = str(err).split("\n", 1)[-1]
        raise CheckpointError(f"--init {path}: its weights do not fit this run's model, whose config differs "
                              f"({said}): set {fix}\n{keys}") from None
    note = f"initialised {model.name} with the weights of {path} ({contents.format} checkpoint)"
    return note + (f"; this run's model config differs from the checkpoint's: {said}" if diffs else "")
