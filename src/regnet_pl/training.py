"""LightningCLI entry behind ``regnet fit|validate|test|predict`` and ``lightning fit --config …``.

The expert's representation, f and range are given once, on the model, and linked into the data module;
the network input size flows the other way, from the data (crop × scale) into the model.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import functools
import io
import logging
import os
import re
import secrets
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import torch
from jsonargparse._common import debug_mode_active
from lightning.fabric.plugins.environments import SLURMEnvironment
from lightning.fabric.utilities.logger import _convert_params, _flatten_dict
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import BasePredictionWriter, Callback, RichProgressBar
from lightning.pytorch.callbacks import ModelCheckpoint as _LightningModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_only
from torch import Tensor

from regnet_pl.data.datamodule import CalibrationDataModule
from regnet_pl.data.files import (
    atomic_write_bytes,
    atomic_write_text,
    check_output_path,
    did_you_mean,
    load_yaml,
    sha256_file,
)
from regnet_pl.data.rig import check_not_source
from regnet_pl.exits import program
from regnet_pl.geometry import pose_error, se3_to_params
from regnet_pl.models.regnet import RegNet, fit_metrics
from regnet_pl.runtime import LEAFSPEC_PYTHONWARNINGS, LEAFSPEC_WARNING
from regnet_pl.tracking import (
    DEFAULT_TRACKING_URI,
    MLFLOW_RUN_KEY,
    check_tracking_uri,
    check_uri_form,
    checkpoint_run_id,
    provenance_tags,
    redact,
)


class _DropLitLoggerTip(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in record.getMessage()


_LITLOGGER_TIP = _DropLitLoggerTip()


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Lightning 2.6 without two messages it prints for every trainer (five times in `make demo`) that a
    regnet user can do nothing about: the advert for its cloud logger (regnet logs to MLflow), printed when
    a Trainer is built, and a FutureWarning of its own pytree helper on torch 2.13, during fit."""
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    log.addFilter(_LITLOGGER_TIP)
    # ddp_spawn's processes start a fresh interpreter, which keeps no filter of this one but reads the environment
    before = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [before, LEAFSPEC_PYTHONWARNINGS]))
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=LEAFSPEC_WARNING, category=FutureWarning)
            yield
    finally:
        log.removeFilter(_LITLOGGER_TIP)
        if before is None:
            os.environ.pop("PYTHONWARNINGS", None)
        else:
            os.environ["PYTHONWARNINGS"] = before


class LogConfigToMLflow(SaveConfigCallback):
    """Saves the resolved config next to the checkpoints and as an artifact of the MLflow run, without the
    passwords of its URLs (``tracking_uri: http://user:***@host``): both are shared with everyone who sees the
    run. MLflow reads a server's credentials from MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD."""

    def save_config(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        text = redact(self.parser.dump(self._as_new_run(trainer), skip_none=False))
        ckpt = trainer.checkpoint_callback
        # the fit's only: a validate/test/predict with another config wrote over it, and it no longer started a fit
        if stage == "fit" and trainer.is_global_zero and ckpt is not None and ckpt.dirpath:
            # next to the checkpoints folder rather than in the working directory (MLflow has no log_dir);
            # not inside it, where ModelCheckpoint would warn that the folder is not empty
            path = Path(ckpt.dirpath).parent / "config.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, text)
        seed = self.config.get("seed_everything")
        for logger in trainer.loggers:
            if isinstance(logger, MLFlowLogger):
                from mlflow.entities import RunTag  # the logger has imported mlflow

                logger.experiment.log_text(logger.run_id, text, "config.yaml")
                # a tag, not a param (a resume on other cores continues the run): the float sums' order, and so
                # the trained weights, follow the thread count
                threads = str(torch.get_num_threads())
                before = logger.experiment.get_run(logger.run_id).data.tags.get("regnet.torch_threads")
                if before is not None and before.rsplit(" ", 1)[-1] != threads:
                    # the resumed weights then match neither count's uninterrupted run, and the tag named the last
                    warnings.warn(f"this fit goes on on {threads} torch threads, its run began on {before}: its "
                                  "weights will match no uninterrupted run (--threads / OMP_NUM_THREADS as before)",
                                  stacklevel=2)
                    threads = f"{before}, then {threads}"
                logger.experiment.set_tag(logger.run_id, "regnet.torch_threads", threads)
                rgb_weights = pl_module.hparams.get("rgb_weights")
                if (rgb_weights and stage == "fit" and os.path.isfile(rgb_weights)
                        and "regnet.rgb_weights_sha256" not in logger.experiment.get_run(logger.run_id).data.tags):
                    # the parameter names the file only, which a later pretrain-rgb may overwrite; a resume does not
                    # read it again, so the first fit's hash stands
                    logger.experiment.set_tag(logger.run_id, "regnet.rgb_weights_sha256", sha256_file(rgb_weights))
                # the run of a fit given by id (regnet experts, a sweep's trial) or resumed gets them too
                logger.experiment.log_batch(logger.run_id, tags=[RunTag(k, v) for k, v in provenance_tags().items()])
                if seed is not None:  # not a model or data hyperparameter, so Lightning logs none
                    logger.log_hyperparams({"seed_everything": seed})


    def _as_new_run(self, trainer: Trainer) -> Any:
        """The config with no MLflow ``run_id``: fitting it again is another run. A run given by id (a sweep's
        trial run) keeps its experiment by name, so the new run lands beside it, not in its config's default."""
        config = self.config.clone()
        entries = config.get("trainer.logger")
        for entry in entries if isinstance(entries, list) else [entries]:
            args = getattr(entry, "init_args", None)
            if not str(getattr(entry, "class_path", "")).endswith("MLFlowLogger") or not getattr(args, "run_id", None):
                continue
            logger = next((lg for lg in trainer.loggers if isinstance(lg, MLFlowLogger) and lg.run_id == args.run_id),
                          None)
            if logger is not None:
                args.experiment_name = logger.experiment.get_experiment(logger.experiment_id).name
            args.run_id = None
        return config


class ModelCheckpoint(_LightningModelCheckpoint):
    """Lightning's ModelCheckpoint whose ``last.ckpt`` is written at every validation and at the end of fit.

    Lightning 2.6 refreshes ``last.ckpt`` only when a top-k checkpoint is written at the same step, so after a
    validation that did not improve the monitored loss it kept an older step: a resume went back in training
    and ``last.ckpt`` was not the weights training ended with.
    """

    resuming = False  # set by RegNetCLI for a fit given --ckpt_path

    def _ModelCheckpoint__warn_if_dir_not_empty(self, dirpath: str) -> None:
        # Lightning's "exists and is not empty" for the folder a resume goes on in, whose checkpoints it is
        if not self.resuming:
            super()._ModelCheckpoint__warn_if_dir_not_empty(dirpath)

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        if self.resuming:
            # the checkpoint resumed from holds this step; resumed at an epoch's end, Lightning's epoch-end hook
            # saved it again at once and warned that val/loss was missing ("did you call log?")
            self._last_global_step_saved = trainer.global_step
            if self.save_last:
                # the fit's own last.ckpt, written over: resumed from best.ckpt (saved before last.ckpt was
                # named), Lightning wrote last-v1.ckpt and `--ckpt_path last` went back to the older step
                self.last_model_path = self.format_checkpoint_name(self._monitor_candidates(trainer),
                                                                   self.CHECKPOINT_NAME_LAST)

    def _refresh_last(self, trainer: Trainer) -> None:
        if (self.save_last and trainer.state.fn == "fit" and not trainer.sanity_checking
                and not trainer.fast_dev_run and self._last_global_step_saved != trainer.global_step):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._should_save_on_train_epoch_end(trainer):
            self._refresh_last(trainer)

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self._should_save_on_train_epoch_end(trainer):
            self._refresh_last(trainer)

    def on_train_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.fast_dev_run:  # "checkpointing is suppressed", says Lightning, whose on_train_end wrote last.ckpt
            return
        super().on_train_end(trainer, pl_module)
        self._refresh_last(trainer)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, whose local files are written beside their final name and renamed: fsspec's
    transaction staged them in the system's temp folder and moved them across file systems, which copies, so a
    full disk left a truncated best.ckpt (and would have cut a good last.ckpt)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None or "://" in str(path):  # object stores: Lightning's own
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        # a last.ckpt that links to best.ckpt (checkpoint.save_last: link) is replaced, not written through
        atomic_write_bytes(Path(path), buffer.getbuffer(), follow_symlinks=False)


# the run's tag of the step of its latest checkpoint
CHECKPOINT_STEP_TAG = "regnet.checkpoint_step"


class RecordMLflowRun(Callback):
    """Writes the fit's MLflow run id into its checkpoints, so that a ``--ckpt_path`` resume logs on in that run
    rather than opening a second one for the same training."""

    def on_save_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict[str, Any]) -> None:
        for logger in trainer.loggers:
            if isinstance(logger, MLFlowLogger) and logger._initialized:
                checkpoint[MLFLOW_RUN_KEY] = {"run_id": logger.run_id, "experiment": logger._experiment_name}
                if trainer.is_global_zero:
                    logger.experiment.set_tag(logger.run_id, CHECKPOINT_STEP_TAG, str(trainer.global_step))


def _checkpoint_state(path: Path) -> dict[str, Any]:
    """A Lightning checkpoint's top-level entries, read via mmap (the loop state, not the weights); {} for a file
    that is not one (Lightning's restore says what is wrong with it)."""
    try:
        state = torch.load(path, map_location="cpu", mmap=True, weights_only=False)
    except Exception:  # noqa: BLE001
        return {}
    return state if isinstance(state, dict) else {}


def keep_aside(ckpt_dir: Path) -> Path:
    """Move the checkpoints (``*.ckpt``) of ``ckpt_dir`` into a new ``<name>-before-<UTC time>`` folder beside it,
    with the ``config.yaml`` and ``predictions.csv`` beside ``ckpt_dir`` (the fit's, which the next one writes
    anew); other files stay (a checkpoint.dirpath of ``.`` or ``runs/`` holds more than one fit's). → the folder."""
    ckpt_dir = ckpt_dir.resolve()
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    target = ckpt_dir.with_name(f"{ckpt_dir.name}-before-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = ckpt_dir.with_name(f"{ckpt_dir.name}-before-{stamp}-{n}")
    target.mkdir()
    for path in [*ckpt_dir.glob("*.ckpt"), ckpt_dir.parent / "config.yaml", ckpt_dir.parent / "predictions.csv"]:
        if path.is_file():
            path.rename(target / path.name)
    return target


def checkpoint_file(ref: str | os.PathLike, dirpath: str | os.PathLike | None, filename: str | None,
                    purpose: str) -> Path:
    """The file a ``--ckpt_path`` names: ``last`` / ``best`` are ``last.ckpt`` / ``<checkpoint.filename>.ckpt`` in
    ``checkpoint.dirpath`` (Lightning's own choice among ``last*.ckpt`` could be an older training's); a
    ValueError names what is missing. ``purpose``: what the file is for, for the message."""
    if ref in ("last", "best"):
        name = "last" if ref == "last" else filename
        if name is None or "{" in name:
            raise ValueError(f"--ckpt_path {ref}: checkpoint.filename {filename!r} names no one file; give the "
                             "checkpoint's path")
        folder = Path(dirpath) if dirpath else None
        if folder is None or not (folder / f"{name}.ckpt").is_file():
            raise ValueError(f"--ckpt_path {ref}: no {name}.ckpt in {folder or 'the checkpoint folder'} "
                             f"(checkpoint.dirpath) {purpose}")
        return folder / f"{name}.ckpt"
    path = Path(ref)
    if not path.is_file():
        raise ValueError(f"--ckpt_path {path}: no such checkpoint file")
    return path


def _run_folder(checkpoint: Path) -> Path:
    """The folder of the fit a checkpoint is from: the one holding its ``checkpoints/`` folder, else its own."""
    checkpoint = checkpoint.resolve()
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent


def regnet_checkpoint(path: Path) -> dict[str, Any]:
    """The top-level entries of a checkpoint of a RegNet fit; a ValueError for any other file."""
    state = _checkpoint_state(path)
    hparams = state.get("hyper_parameters")
    if not isinstance(hparams, dict) or "representation" not in hparams:
        raise ValueError(f"--ckpt_path {path}: not a checkpoint of a RegNet fit (a Lightning .ckpt with the "
                         "model's hyper_parameters)")
    return state


def _degrees_metres(T: Tensor) -> Tensor:
    """B×4×4 → B×6 roll, pitch, yaw (degrees), x, y, z (metres)."""
    p = se3_to_params(T)
    return torch.cat((p[:, :3].rad2deg(), p[:, 3:]), dim=1)


class WritePredictions(BasePredictionWriter):
    """``regnet predict``'s output: ``path`` (CSV, written whole at the end), one row per frame of the test split
    with its fixed decalibration φ (data.test_perturbations): φ and the expert's φ̂ (roll, pitch, yaw in degrees,
    x, y, z in metres, LiDAR frame), the error of T̂ = T_init · φ̂⁻¹ against the recorded T_cam_velo (geodesic
    angle, translation norm) and T̂'s top three rows. Under DDP each rank writes ``<path>.rank<N>.csv``."""

    def __init__(self, path: str | os.PathLike = "predictions.csv") -> None:
        super().__init__("epoch")
        self.path = Path(path)

    def write_on_epoch_end(self, trainer: Trainer, pl_module: LightningModule, predictions: Sequence[Any],
                           batch_indices: Sequence[Any]) -> None:
        batches = [b for group in predictions for b in (group if isinstance(group, list) else [group])]
        axes = ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
        header = ["frame_id", *(f"phi_{a}" for a in axes), *(f"phi_hat_{a}" for a in axes), "angle_deg",
                  "translation_m", *(f"T_hat_{r}{c}" for r in range(3) for c in range(4))]
        rows = []
        for b in batches:
            error = pose_error(b["T_hat"], b["T_gt"])
            values = torch.cat((_degrees_metres(b["phi"]), _degrees_metres(b["phi_hat"]), error["angle_deg"][:, None],
                                error["translation_m"][:, None], b["T_hat"][:, :3].flatten(1)), dim=1)
            rows += [[frame, *(f"{v:.9g}" for v in row)] for frame, row in zip(b["frame_id"], values.tolist(),
                                                                                strict=True)]
        path = self.path if trainer.world_size == 1 else self.path.with_suffix(f".rank{trainer.global_rank}.csv")
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerows([header, *rows])
        atomic_write_text(path, out.getvalue())
        print(f"{program()} predict: wrote {path}: {len(rows)} frames", flush=True)
        for logger in trainer.loggers:
            if isinstance(logger, MLFlowLogger) and logger._initialized:
                logger.experiment.log_artifact(logger.run_id, str(path))


class ResumeAtEpochEnd(Callback):
    """Lightning 2.6 counts an epoch twice when a fit bounded by ``max_steps`` resumes from a checkpoint written at
    that epoch's end (``on_train_epoch_end``: processed, not completed): the rest trained on the next epoch's draws
    and, bounded by ``max_epochs`` too, stopped an epoch early. The loop state is rewritten to one Lightning resumes
    exactly: after an epoch-end validation, that validation's end (the checkpoint Lightning writes with
    ``save_on_train_epoch_end=False``); without one, the next epoch's start."""

    def on_load_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict[str, Any]) -> None:
        loop = checkpoint.get("loops", {}).get("fit_loop")
        if trainer.max_steps == -1 or not loop:  # bounded by epochs, Lightning resumes it exactly
            return
        epochs = loop["epoch_progress"]
        total = epochs["total"]
        if not (total["started"] == total["processed"] and total["completed"] == total["processed"] - 1):
            return
        validation = loop["epoch_loop.val_loop.batch_progress"]
        if validation["total"]["completed"] > 0:
            for part in ("total", "current"):
                epochs[part]["processed"] = epochs[part]["completed"]
            loop["epoch_loop.state_dict"]["_batches_that_stepped"] -= 1
            return
        for part in ("total", "current"):
            epochs[part]["completed"] = epochs[part]["processed"]
        optimizer = loop["epoch_loop.automatic_optimization.optim_progress"]["optimizer"]
        for progress in (loop["epoch_loop.batch_progress"], loop["epoch_loop.scheduler_progress"],
                         optimizer["step"], optimizer["zero_grad"], validation):
            progress["current"] = dict.fromkeys(progress["current"], 0)
        loop["epoch_loop.batch_progress"]["is_last_batch"] = validation["is_last_batch"] = False


class ProgressBar(RichProgressBar):
    """Lightning's rich bar without its "Epoch 199/-2" when training is bounded by steps (max_epochs: -1): then
    it counts the steps instead."""

    def _get_train_description(self, current_epoch: int) -> str:
        max_epochs = self.trainer.max_epochs
        if max_epochs is not None and max_epochs >= 1:
            return super()._get_train_description(current_epoch)
        max_steps = self.trainer.max_steps
        of = f" of {max_steps}" if max_steps is not None and max_steps > 0 else ""
        description = f"Epoch {current_epoch} (step {self.trainer.global_step}{of})"  # at the epoch's start
        return f"{description:{len(self.validation_description)}}"


# jsonargparse's messages for a key no class takes: on the command line, and in a config file
_UNKNOWN_OPTION = re.compile(r"unrecognized arguments: --(?P<arg>[^\s=]+)|does not accept option '(?P<key>[^']+)'")


def _closest_option(parser: LightningArgumentParser, message: str) -> str:
    """" (did you mean --model.lr?)" for a message about an unknown option close to one ``parser`` takes."""
    match = _UNKNOWN_OPTION.search(message)
    if match is None:
        return ""
    known = [a.dest for a in parser._actions if a.dest and a.dest != "help" and not a.dest.startswith("==")]
    return did_you_mean(match["arg"] or match["key"], known, "--" if match["arg"] else "")


class ArgumentParser(LightningArgumentParser):
    """LightningCLI's parser whose errors end like those of every other regnet tool: one line (with the closest
    option for a misspelt one) and exit code 2, not after a 111-line usage block. Options are not abbreviated."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # argparse took --trainer.max_step for --trainer.max_steps and --model.max_rot for --model.max_rotation_deg,
        # where a config file's key of the same spelling is refused
        super().__init__(*args, **{**kwargs, "allow_abbrev": False})

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        parser = getattr(ex, "subcommand_parser", None) or self
        message += _closest_option(parser, message)
        if not self.exit_on_error or debug_mode_active():
            super().error(message, ex)
        # argparse names the program after sys.argv[0]: pytest's, or __main__.py for `python -m regnet_pl`
        prog = f"{program()} {parser.prog.replace(' [options]', '').partition(' ')[2]}".strip()
        sys.stderr.write(f"{prog}: error: {message}\n({prog} --help lists the options)\n")
        parser.exit(2)


# model settings a resume may change: the optimizer's, which RegNet.on_train_start applies to the restored state,
# and a schedule read as training goes
RESUMABLE = ("lr", "rgb_lr_scale", "betas", "eps", "norm_eval_fraction")


def _differs(a: Any, b: Any) -> bool:
    # a checkpoint holds lists where the config gives tuples (input_size, betas)
    return (list(a) != list(b)) if isinstance(a, list | tuple) and isinstance(b, list | tuple) else a != b


def _notify_sigterm(trainer: Trainer, signum: Any, frame: Any) -> None:
    """Lightning's SIGTERM notifier without its broadcast: forward the signal to the other ranks, set the flag."""
    connector = trainer._signal_connector
    logging.getLogger("lightning.pytorch.trainer.connectors.signal_connector").info(
        f"[rank: {trainer.local_rank}] Received SIGTERM: {signum}")
    if not connector.received_sigterm and trainer.strategy.launcher is not None:
        trainer.strategy.launcher.kill(signum)
    connector.received_sigterm = True


def _sigterm_without_collective(trainer: Trainer) -> None:
    """Lightning 2.6's SIGTERM handler broadcasts the signal from inside the handler, in whatever collective the
    ranks were in: a DDP fit sent SIGTERM (Slurm's preemption, docker stop) hung in a futex on both ranks, past 10
    minutes. Its handler here forwards the signal and sets the flag only; the training loop's own broadcast of the flag
    at the start of every step stops all ranks together."""
    connector = getattr(trainer, "_signal_connector", None)
    if not hasattr(connector, "_sigterm_notifier_fn"):  # a Lightning without it (private): its own handling stands
        return
    # a partial of a module-level function, not a closure: ddp_spawn pickles the trainer with its connector
    connector._sigterm_notifier_fn = functools.partial(_notify_sigterm, trainer)


class RegNetCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        for key in ("representation", "f", "max_rotation_deg", "max_translation_m"):
            parser.link_arguments(f"model.{key}", f"data.{key}")
        parser.link_arguments("data.input_size", "model.input_size", apply_on="instantiate")
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({
            "checkpoint.dirpath": "runs/regnet/checkpoints",
            "checkpoint.filename": "best",
            "checkpoint.monitor": "val/loss",
            "checkpoint.mode": "min",
            "checkpoint.save_last": True,
        })
        parser.add_lightning_class_args(ProgressBar, "progress_bar")

    @property
    def _command_config(self) -> Any:
        """The parsed config of this command (a CLI built with ``run=False`` has no subcommand level)."""
        return self.config[self.subcommand] if self.subcommand else self.config

    def before_instantiate_classes(self) -> None:
        config = self._command_config
        # RegNet.configure_optimizers builds its Adam from model.lr, betas, eps and rgb_lr_scale: LightningCLI's own
        # options were taken and then overridden (an SGD trained at model.lr) or ignored (a scheduler alone). They
        # stay in the parser as null, which every saved config.yaml holds
        given = [f"--{k}" for k in ("optimizer", "lr_scheduler") if config.get(k) is not None]
        if given:
            raise ValueError(f"{' and '.join(given)}: RegNet trains with its own Adam (model.lr, model.betas, "
                             "model.eps, model.rgb_lr_scale) and no learning-rate schedule; leave them out")
        self._unloaded_rgb_weights = None
        model = config.get("model") if self.subcommand == "fit" else None
        weights = model.get("rgb_weights") if model is not None else None
        if config.get("ckpt_path") is not None and weights is not None:
            # a resume restores the trained RGB stream from its checkpoint: the file it started from is not read
            # (it may be gone, which RegNet would refuse); before_fit puts the name back
            model["rgb_weights"] = None
            self._unloaded_rgb_weights = weights
        # MLflow refuses a path (its old file store) inside jsonargparse's instantiation, whose error is a
        # dozen lines about Union subtypes
        logger = config.get("trainer", {}).get("logger") if self.subcommand else None
        for entry in logger if isinstance(logger, list) else [logger]:
            if str(getattr(entry, "class_path", "")).endswith("MLFlowLogger"):
                uri = entry.init_args.get("tracking_uri")
                if isinstance(uri, str):
                    check_uri_form(uri, "trainer.logger.init_args.tracking_uri")

    def before_fit(self) -> None:
        _sigterm_without_collective(self.trainer)
        for key in ("max_steps", "max_epochs"):
            if getattr(self.trainer, key) == 0:
                # Lightning stops at once, exit 0, after the earlier checkpoints were moved aside and none written
                raise ValueError(f"trainer.{key}: 0 trains nothing (-1 for no limit)")
        self._check_config_not_written_over()
        # ModelCheckpoint finds an unknown monitor only at the first validation, after an epoch of training
        logged = fit_metrics(getattr(self.datamodule, "val_swap_images", False))
        for cb in self.trainer.checkpoint_callbacks:
            if cb.monitor is not None and cb.monitor not in (*logged, "epoch", "step"):  # those two: Lightning's
                raise ValueError(f"checkpoint.monitor: RegNet logs no metric {cb.monitor!r}; one of "
                                 f"{', '.join(logged)} (or Lightning's epoch, step)")
        mlflow_loggers = [logger for logger in self.trainer.loggers if isinstance(logger, MLFlowLogger)]
        for logger in mlflow_loggers:  # MLflow's client would retry an absent server for minutes; a 401 was a traceback
            check_tracking_uri(logger._tracking_uri, "trainer.logger.init_args.tracking_uri")
        if self._unloaded_rgb_weights is not None:  # where the stream started, as the checkpoint records it
            for hparams in (self.model.hparams, self.model._hparams_initial):
                hparams["rgb_weights"] = self._unloaded_rgb_weights
        if type(self.trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # not one a user configured
            self.trainer.strategy.checkpoint_io = AtomicCheckpointIO()
        resumed = self._resumed_checkpoint()
        for cb in self.trainer.checkpoint_callbacks:
            if isinstance(cb, ModelCheckpoint):
                cb.resuming = resumed is not None
        self._setup_data("fit")  # before a resumed run is marked RUNNING again
        ref = self._command_config.get("ckpt_path")
        # Lightning resumes from hpc_ckpt_*.ckpt itself when given "hpc", and a requeued Slurm job with none
        hpc = ref in ("hpc", "registry") or str(ref).startswith("registry:") or (
            ref is None and SLURMEnvironment.detect() and self.trainer._checkpoint_connector._hpc_resume_path)
        if resumed is None and not hpc and not self.trainer.fast_dev_run:  # a dev run writes no checkpoint
            self._clear_checkpoint_folder()
        for logger in mlflow_loggers:
            if resumed is not None and logger._run_id is None and rank_zero_only.rank == 0:
                self._continue_run(logger, *resumed)
        self._name_runs("fit")

    def _check_config_not_written_over(self) -> None:
        """Refuse a checkpoint.dirpath beside a ``--config`` named config.yaml that no fit wrote: LogConfigToMLflow
        writes the resolved config there (or moves it aside with earlier checkpoints), so `--config config.yaml
        --checkpoint.dirpath checkpoints` replaced the user's file, its comments and layout gone. A fit's own saved
        config (a resume with `--config runs/x/config.yaml --ckpt_path last`) is written anew, as before."""
        ckpt = self.trainer.checkpoint_callback
        if ckpt is None or not ckpt.dirpath or "://" in str(ckpt.dirpath):
            return
        written = Path(ckpt.dirpath).parent / "config.yaml"
        for given in self._command_config.get("config") or []:
            if os.path.realpath(written) != os.path.realpath(str(given)):
                continue
            if Path(str(given)).read_text(errors="replace").startswith("# lightning.pytorch=="):
                continue  # a fit's own (LightningCLI's header): the same config, written anew
            raise ValueError(f"checkpoint.dirpath {ckpt.dirpath}: the fit writes its resolved config to {written}, "
                             f"which is the --config file {given}; give the checkpoints a folder of their own "
                             "(e.g. runs/<name>/checkpoints)")

    def _clear_checkpoint_folder(self) -> None:
        """A fit from scratch moves an earlier training's checkpoints out of its checkpoint.dirpath: Lightning wrote
        best-v1.ckpt / last-v1.ckpt beside them, `--ckpt_path last` then went on from the other training's, and
        best.ckpt stayed the earlier one's."""
        ckpt = self.trainer.checkpoint_callback
        folder = Path(ckpt.dirpath) if ckpt is not None and ckpt.dirpath else None
        if folder is None or rank_zero_only.rank != 0 or not any(folder.glob("*.ckpt")):
            return
        for cb in self.trainer.callbacks:  # a start checkpoint (InitFromCheckpoint) would be moved away
            start = getattr(cb, "path", None)
            if isinstance(start, str | os.PathLike) and Path(start).resolve().parent == folder.resolve():
                raise ValueError(f"{type(cb).__name__}: its checkpoint {start} lies in checkpoint.dirpath {folder}, "
                                 "whose checkpoints a new fit moves aside; give the new fit another "
                                 "checkpoint.dirpath")
        kept = keep_aside(folder)
        print(f"{program()} fit: the checkpoints of an earlier training in {folder} are now in {kept}", flush=True)

    def _name_runs(self, subcommand: str, checkpoint: Path | None = None, state: dict[str, Any] | None = None) -> None:
        """Names (and tags) the MLflow runs about to open: MLflow draws its names from `random`, which
        seed_everything seeded, so every run was called the same. ``state``: the checkpoint's entries."""
        hp = self.model.hparams
        what = "" if checkpoint is None else f"{subcommand} {_run_folder(checkpoint).name}/{checkpoint.name} "
        fit_run_id = checkpoint_run_id(state or {})
        for logger in self.trainer.loggers:
            if not isinstance(logger, MLFlowLogger) or logger._run_id is not None:
                continue
            if logger._run_name is None:
                logger._run_name = (f"{what}{hp.representation} {hp.max_rotation_deg:g}deg "
                                    f"{hp.max_translation_m:g}m {dt.datetime.now():%Y-%m-%d %H:%M:%S} "
                                    f"{secrets.token_hex(2)}")
            tags = {"regnet.subcommand": subcommand}
            if checkpoint is not None:
                tags["regnet.ckpt_path"] = str(checkpoint)
                if fit_run_id:
                    tags["regnet.fit_run_id"] = str(fit_run_id)
            logger.tags = {**(logger.tags or {}), **tags}

    def before_validate(self) -> None:
        self._before_evaluation("validate")

    def before_test(self) -> None:
        self._before_evaluation("test")

    def before_predict(self) -> None:
        writers = [cb for cb in self.trainer.callbacks if isinstance(cb, WritePredictions)]
        for cb in writers:  # before the predictions, not after them
            check_output_path(cb.path, "predictions", folder=False)
        self._before_evaluation("predict")
        if self.datamodule is not None:
            # a path into the test drives (their calibration file) was written over with the CSV
            inputs = [Path(self.config["predict"]["ckpt_path"]),
                      *(f for f in [self.datamodule.perturbation_file("test")] if f is not None)]
            for cb in writers:
                check_not_source(cb.path, "predictions", self.datamodule.sources("test"), inputs)

    def _before_evaluation(self, subcommand: str) -> None:
        """validate / test / predict: the checkpoint fits the data, the data opens, the MLflow run says what ran."""
        checkpoint = Path(self.config[subcommand]["ckpt_path"])
        state = self._checkpoint
        data = state.get("datamodule_hyper_parameters") or {}
        trained = state["hyper_parameters"].get("input_size")
        now = self.model.hparams.input_size
        if trained is not None and _differs(trained, now):
            data = state.get("datamodule_hyper_parameters") or {}
            was = ", ".join(f"data.{k}={data[k]!r}" for k in ("crop", "scale") if k in data)
            raise ValueError(f"--ckpt_path {checkpoint}: the network takes {tuple(trained)} (height, width)"
                             f"{f' ({was})' if was else ''}, these data give {tuple(now)}: set data.crop and "
                             "data.scale as the fit did")
        for key in ("densify_kernel", "min_depth"):
            if key in data and key in self.datamodule.hparams and _differs(data[key], self.datamodule.hparams[key]):
                warnings.warn(f"--ckpt_path {checkpoint}: trained with data.{key}={data[key]!r}, {subcommand} with "
                              f"{self.datamodule.hparams[key]!r}: the depth images differ from the trained ones",
                              stacklevel=2)
        for logger in self.trainer.loggers:
            if isinstance(logger, MLFlowLogger):
                check_tracking_uri(logger._tracking_uri, "trainer.logger.init_args.tracking_uri")
        self._setup_data(subcommand)
        self._name_runs(subcommand, checkpoint, state)

    def _setup_data(self, stage: str) -> None:
        # Lightning opens the MLflow run before it sets the data up: a bad drive or perturbation file left an
        # empty FAILED run behind. Setting up twice costs nothing (the datasets are kept).
        if self.datamodule is None:
            return
        self.datamodule.setup(stage)
        launcher = self.trainer.strategy.launcher
        if getattr(launcher, "_start_method", None) in ("spawn", "forkserver"):
            # ddp_spawn pickles the data module into its processes, and the open sources' tensors failed it
            # ("bad value(s) in fds_to_keep"): each process sets the data up again
            self.datamodule.datasets.clear()
            self.datamodule._sources.clear()

    def _logged_params(self) -> dict[str, str]:
        """The hyperparameters Lightning's fit will log, as MLflow will hold them (flattened, strings of at most
        250 characters)."""
        params: dict[str, Any] = {}
        for part in (self.model, self.datamodule):
            if part is not None and part._log_hyperparams:
                params.update(part.hparams_initial)
        seed = self.config[self.subcommand].get("seed_everything") if self.subcommand else None
        if seed is not None:
            params["seed_everything"] = seed  # LogConfigToMLflow's
        return {k: str(v)[:250] for k, v in _flatten_dict(_convert_params(params)).items()}

    def _continue_run(self, logger: MLFlowLogger, checkpoint: Path, state: dict[str, Any]) -> None:
        """Log a resumed fit in the MLflow run of the fit that wrote ``checkpoint`` when this store holds it and
        its hyperparameters are the same (MLflow refuses to change a run's parameters); else in a new run tagged
        ``regnet.resumed_from``."""
        recorded = state.get(MLFLOW_RUN_KEY)
        if not isinstance(recorded, dict):
            return
        from mlflow import MlflowClient
        from mlflow.exceptions import MlflowException

        client = MlflowClient(logger._tracking_uri)
        run_id = recorded["run_id"]
        try:
            run = client.get_run(run_id)
        except MlflowException:
            run = None  # another store, or the run was deleted for good
        if run is None or run.info.lifecycle_stage != "active":
            why = "this store does not hold it"
        elif client.get_experiment(run.info.experiment_id).name != logger._experiment_name:
            why = f"it is in experiment {client.get_experiment(run.info.experiment_id).name!r}"
        elif changed := sorted(k for k, v in self._logged_params().items()
                               if k in run.data.params and run.data.params[k] != v):
            why = f"it has other hyperparameters ({', '.join(changed[:5])}{', ...' if len(changed) > 5 else ''})"
        elif int(run.data.tags.get(CHECKPOINT_STEP_TAG, -1)) > int(state.get("global_step", 0)):
            # an older checkpoint than the run's last: its steps would be logged a second time, out of order
            why = f"it went on to step {run.data.tags[CHECKPOINT_STEP_TAG]}"
        else:
            why = None
        if why is not None:
            logger.tags = {**(logger.tags or {}), "regnet.resumed_from": run_id}
            print(f"{program()} fit: {checkpoint} resumes in a new MLflow run, tagged regnet.resumed_from {run_id} "
                  f"(the run that wrote it): {why}", flush=True)
            return
        logger._run_id = run_id
        client.update_run(run_id, status="RUNNING")
        print(f"{program()} fit: logs on in MLflow run {run.info.run_name!r} ({run_id}), which wrote {checkpoint}",
              flush=True)

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        argv = list(sys.argv[1:] if args is None else args) if not isinstance(args, dict) else []
        if (argv[:1] != ["fit"] and any(a.startswith("--print_config") for a in argv)
                and any(a.startswith("--ckpt_path") for a in argv)):
            # jsonargparse prints while parsing, before the checkpoint's model settings replace the configs'
            print("note: --print_config shows the configs' model settings; the checkpoint's replace them when "
                  f"{argv[0] if argv else 'it'} runs", file=sys.stderr)
        super().parse_arguments(parser, args)

    def _parse_ckpt_path(self) -> None:
        # Lightning lets a checkpoint's hyperparameters replace the configs' and the command line's: a fit resumed
        # from an e1 checkpoint with the e3 config trained a 20° expert into e3's folder without a word. A fit keeps
        # its configs and refuses a checkpoint they contradict (before_fit); validate/test/predict take its settings.
        subcommand = self.config.get("subcommand")
        if subcommand in (None, "fit"):
            return
        config = self.config[subcommand]
        if config.get("ckpt_path") is None:
            # Lightning would score the untrained network, with the data's normalisation never computed
            raise ValueError("--ckpt_path is required: a fit's checkpoint (its best.ckpt or "
                             "last.ckpt), or best / last for those in checkpoint.dirpath")
        checkpoint = config.get("checkpoint") or {}
        path = checkpoint_file(config["ckpt_path"], checkpoint.get("dirpath"), checkpoint.get("filename"),
                               f"to {subcommand}")
        self._checkpoint = regnet_checkpoint(path)  # its entries, for _before_evaluation
        config["ckpt_path"] = str(path)
        given, saved = config.get("model") or {}, self._checkpoint["hyper_parameters"]
        kept = (*RESUMABLE, "rgb_weights", "input_size")  # training's own, where it started, checked later
        replaced = [f"model.{k}={given[k]!r} (the checkpoint's {saved[k]!r})" for k in saved
                    if k in given and k not in kept and _differs(saved[k], given[k])]
        if replaced:
            # taken on purpose (the network is what was trained), but a --model.max_rotation_deg given to test an
            # expert on another range changed nothing and said nothing
            warnings.warn(f"--ckpt_path {path}: {subcommand} runs the trained network with its own settings, not "
                          f"{', '.join(replaced)}", stacklevel=2)
        super()._parse_ckpt_path()
        # the checkpoint holds the trained RGB stream: the file it once started from (maybe gone) is not read
        model = self.config[subcommand].get("model")  # a new namespace: super() parsed the checkpoint's into it
        if model is not None:
            model["rgb_weights"] = None

    def _resumed_checkpoint(self) -> tuple[Path, dict[str, Any]] | None:
        """The file ``--ckpt_path`` resumes from (``last``: the checkpoint folder's last.ckpt) and its top-level
        entries; None without one, a ValueError for a file that is not there or not a checkpoint of this model."""
        ref = self.config[self.subcommand].get("ckpt_path") if self.subcommand else None
        if ref is None or ref in ("hpc", "registry") or str(ref).startswith("registry:"):
            return None  # Lightning's other references; it resolves them
        ckpt = self.trainer.checkpoint_callback
        path = checkpoint_file(ref, getattr(ckpt, "dirpath", None), getattr(ckpt, "filename", None),
                               "to resume from; leave the option out to train from scratch")
        state = regnet_checkpoint(path)
        self._check_resumable(path, state["hyper_parameters"])
        # the file checked is the file Lightning restores: for `last` it took the newest last*.ckpt
        self.config_init[self.subcommand]["ckpt_path"] = str(path)
        return path, state

    def _check_resumable(self, path: Path, saved: dict[str, Any]) -> None:
        """A resume may change how the network is trained on (RESUMABLE: the model applies them to the restored
        optimizer), never what it is: another representation, range, f, size or width is refused by name."""
        now = self.model.hparams
        # rgb_weights says where the RGB stream started; the checkpoint's trained stream replaces it either way
        changed = [k for k in saved if k in now and k not in (*RESUMABLE, "rgb_weights") and _differs(saved[k], now[k])]
        if ("rgb_lr_scale" in saved and now["rgb_lr_scale"] != saved["rgb_lr_scale"]
                and 1.0 in (now["rgb_lr_scale"], saved["rgb_lr_scale"])):
            changed.append("rgb_lr_scale")  # one optimizer group or two: the restored state would not fit
        if changed:
            was = ", ".join(f"model.{k}={saved[k]!r}" for k in changed)
            asked = ", ".join(f"{now[k]!r}" for k in changed)
            raise ValueError(f"--ckpt_path {path}: it was trained with {was}, this fit sets {asked}; a resume keeps "
                             f"the model's settings ({', '.join(RESUMABLE)} may change, rgb_lr_scale not to or from "
                             "1.0: one optimizer group or two): give the checkpoint's, or start a new fit from its "
                             "weights with --trainer.callbacks+=regnet_pl.experts.InitFromCheckpoint "
                             f"--trainer.callbacks.path={path} instead of --ckpt_path")

    def _instantiate_trainer(self, config: dict[str, Any], callbacks: list) -> Trainer:
        # the rich bar is always configured (so its options are settable); `trainer.enable_progress_bar:
        # false` must then drop it rather than make Lightning refuse the bar it was given
        if config.get("enable_progress_bar") is False:
            callbacks = [c for c in callbacks if not isinstance(c, RichProgressBar)]
        extra = [RecordMLflowRun(), ResumeAtEpochEnd()]
        configured = [*callbacks, *(config.get("callbacks") or [])]
        if self.subcommand == "predict" and not any(isinstance(c, WritePredictions) for c in configured):
            # beside a fit's checkpoints folder, as its config.yaml; else beside the checkpoint
            extra.append(WritePredictions(_run_folder(Path(self.config["predict"]["ckpt_path"])) / "predictions.csv"))
        return super()._instantiate_trainer(config, [*callbacks, *extra])


def trainer_defaults() -> dict[str, Any]:
    return {
        "logger": {
            "class_path": "lightning.pytorch.loggers.MLFlowLogger",
            "init_args": {
                "experiment_name": "regnet", "tracking_uri": DEFAULT_TRACKING_URI, "log_model": False,
            },
        },
        "accelerator": "auto",
        "devices": 1,
    }


def _config_files(argv: Sequence[str]) -> list[str]:
    """The existing files given to ``--config`` / ``-c`` in ``argv`` (jsonargparse reports the others)."""
    found = []
    for i, arg in enumerate(argv):
        value = arg.split("=", 1)[1] if arg.startswith("--config=") else None
        if arg in ("--config", "-c") and i + 1 < len(argv):
            value = argv[i + 1]
        if value is not None and os.path.isfile(value):
            found.append(value)
    return found


def run_lightning_cli(argv: list[str], **kwargs: Any) -> RegNetCLI:
    """Run LightningCLI on ``argv`` (e.g. ``["fit", "--config", "conf/synthetic.yaml"]``).

    ``kwargs`` go to LightningCLI (e.g. ``run=False`` to build model, data and trainer without running).
    A ``--config`` file that is not UTF-8 or repeats a key is a DataError naming it: jsonargparse would keep
    the last of two ``lr:`` lines without a word.
    """
    for path in _config_files(argv):
        load_yaml(path)
    with quiet_lightning():
        # LightningCLI warns when `args` differ from sys.argv; callers such as `regnet sweep` mean it
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
        return RegNetCLI(
            RegNet,
            CalibrationDataModule,
            args=argv,
            parser_class=ArgumentParser,
            save_config_callback=LogConfigToMLflow,
            save_config_kwargs={"overwrite": True, "save_to_log_dir": False},
            trainer_defaults=trainer_defaults(),
            seed_everything_default=0,
            **kwargs,
        )
