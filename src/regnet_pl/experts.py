"""``regnet experts``: train the paper's five expert networks one after the other, then write cascade files.

Each expert is one LightningCLI ``fit`` of
``--config <data> --config <preset> --config conf/experts/<e>.yaml`` (plus overrides), so it is exactly
what ``regnet fit`` with those files trains; its checkpoints go to
``<out-dir>/<expert>/checkpoints/best.ckpt`` (lowest ``val/loss``; ``last.ckpt`` beside it). All runs
are children of one MLflow parent run. With ``--warm-start`` every expert after the first starts from the
weights of the one before it (:class:`InitFromCheckpoint`; its own range, data, optimizer and step count):
a training-schedule choice for short budgets, where small-range experts trained from scratch can collapse
to a constant output. Afterwards ``<cascade-dir>/offline.yaml`` (all five,
20°/1.5 m → 1°/0.1 m) and ``online.yaml`` (2°/0.2 m → 1°/0.1 m, paper Sec. IV-C) name the checkpoints,
ready for ``regnet evaluate --cascade``. ``<out-dir>/<expert>/fit.json`` records each fit, so that
``--resume`` goes on with an interrupted run of the same command (see :func:`train_expert`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import yaml
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_only

from regnet_pl.data.files import atomic_write_text, load_yaml, not_found, sha256_file
from regnet_pl.exits import program, say_error
from regnet_pl.runtime import add_threads_argument, set_threads
from regnet_pl.tracking import (
    DEFAULT_TRACKING_URI,
    check_tracking_uri,
    checkpoint_run_id,
    new_run,
    provenance_tags,
    redact,
)

__all__ = ["EXPERT_DIR", "ONLINE", "InitFromCheckpoint", "expert_configs", "main", "select_experts",
           "train_expert", "train_experts", "write_cascade_file"]

EXPERT_DIR = Path("conf") / "experts"
ONLINE = ("e4", "e5")  # the paper's online cascade: 2°/0.2 m, then 1°/0.1 m
DEFAULT_EXPERIMENT = "regnet-experts"


class InitFromCheckpoint(Callback):
    """Start a fit from the network weights of another checkpoint (not its optimizer, step or statistics).

    A resumed fit (``--ckpt_path``) keeps the weights of its checkpoint: the callback starts fits only. The
    mean-adjustment buffers are left to the model (it takes them from this fit's DataModule), so only
    the network weights carry over; the architecture (input size, width, representation) must match.
    """

    def __init__(self, path: str) -> None:
        self.path = path

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        from regnet_pl.models.regnet import describe_load_error

        if getattr(trainer, "ckpt_path", None):
            # a resume (--ckpt_path): Lightning restored the trained weights before this hook, and loading the
            # start checkpoint here would train on from it, with the resumed step and optimizer
            return
        if not Path(self.path).is_file():
            raise FileNotFoundError(f"InitFromCheckpoint: checkpoint not found: {self.path}")
        try:
            checkpoint = torch.load(self.path, map_location=pl_module.device, weights_only=True)
        except Exception as err:  # a file cut short in a copy, or not a checkpoint
            raise ValueError(f"InitFromCheckpoint: {self.path}: cannot read as a checkpoint ({type(err).__name__}: "
                             f"{describe_load_error(err)})") from None
        if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
            raise ValueError(f"InitFromCheckpoint: {self.path}: not a RegNet checkpoint (it has no state_dict)")
        theirs, ours = checkpoint.get("hyper_parameters", {}), pl_module.hparams
        self._check_outputs(theirs, ours)
        if ours.get("rgb_weights") and any(k.startswith("network.rgb") for k in checkpoint["state_dict"]):
            warnings.warn(f"InitFromCheckpoint: the RGB stream of {self.path} replaces model.rgb_weights "
                          f"({ours['rgb_weights']}), which this fit's hyperparameters still name", stacklevel=2)
        network = {k: v for k, v in checkpoint["state_dict"].items() if k.startswith("network.")}

        def plain(value: Any) -> Any:  # input_size: a list in the checkpoint, a tuple in the model
            return tuple(value) if isinstance(value, list | tuple) else value

        differ = [f"{k} {plain(theirs[k])} there, {plain(ours[k])} here"
                  for k in ("input_size", "width", "depth_width", "norm", "representation")
                  if k in theirs and k in ours and plain(theirs[k]) != plain(ours[k])]
        why = (f": {'; '.join(differ)} (input_size is data.crop × data.scale): start from experts trained at "
               "this crop, scale and width")
        if any(d.startswith("input_size") for d in differ):
            # two sizes of one feature grid (88×296 and 80×288: 1×3 after the strides) load without an error
            raise ValueError(f"InitFromCheckpoint: {self.path} does not fit this model{why}")
        try:
            result = pl_module.load_state_dict(network, strict=False)
        except RuntimeError as err:
            raise ValueError(f"InitFromCheckpoint: {self.path} does not fit this model"
                             f"{why if differ else f' ({err})'}") from None
        missing = [k for k in result.missing_keys if k.startswith("network.")]
        if missing:
            raise ValueError(f"InitFromCheckpoint: {self.path} lacks {len(missing)} network weights, e.g. "
                             f"{missing[0]}")
        # weights this network has no place for (a norm=batch expert's BatchNorm layers, into norm=none): the rest
        # loaded, and the fit started from convolutions trained to be followed by the layers left out
        unexpected = [k for k in result.unexpected_keys if k.startswith("network.")]
        if unexpected:
            raise ValueError(f"InitFromCheckpoint: {self.path} has {len(unexpected)} network weights this model lacks, "
                             f"e.g. {unexpected[0]}" + (f" ({'; '.join(differ)})" if differ else ""))

    def _check_outputs(self, theirs: dict, ours: Any) -> None:
        """Refuse a start whose head regresses another representation: with as many outputs it loads, and each
        output then means another thing; warn when only f (the rotational outputs' scale) differs."""
        have, want = theirs.get("representation"), ours.get("representation")
        if have is not None and have != want:
            raise ValueError(f"InitFromCheckpoint: {self.path} was trained for representation {have!r}, this fit is "
                             f"for {want!r}: its outputs mean other things; start from a checkpoint of {want!r}")
        # a warm start from the previous expert (another range) may change f on purpose (f by range, the accuracy
        # bench's recipe); a start of the same range with another f is a fine-tune of other settings
        same_range = theirs.get("max_rotation_deg") == ours.get("max_rotation_deg")
        if want != "euler_range" and same_range and theirs.get("f") is not None and \
                float(theirs["f"]) != float(ours.get("f")):
            warnings.warn(f"InitFromCheckpoint: {self.path} was trained with f = {float(theirs['f']):g}, this fit uses "
                          f"f = {float(ours.get('f')):g}: its rotational outputs start off by their ratio",
                          stacklevel=3)


def expert_configs(expert_dir: Path = EXPERT_DIR) -> dict[str, Path]:
    """Expert name (file stem, e.g. ``e1_20deg_1.5m``) → its config, in stage order (by name)."""
    files = sorted(Path(expert_dir).glob("e*.yaml"))
    if not files:
        raise FileNotFoundError(not_found(expert_dir, "expert configs (e*.yaml)"))
    return {f.stem: f for f in files}


def select_experts(configs: dict[str, Path], only: str | None) -> dict[str, Path]:
    """The experts named in ``only`` ("e1,e3" or full names); all of them when None."""
    if not only:
        return dict(configs)
    chosen = {}
    for token in (t.strip() for t in only.split(",") if t.strip()):
        matches = [n for n in configs if n == token or n.split("_")[0] == token]
        if not matches:
            raise ValueError(f"--only: no expert {token!r}; known: {', '.join(configs)}")
        chosen.update({n: configs[n] for n in matches})
    return {n: configs[n] for n in configs if n in chosen}


def _relative(path: Path, folder: Path) -> str:
    """``path`` as a cascade file in ``folder`` names it: relative to that folder when it lies below it (a
    bundle, copied as a whole) or when both lie below the working directory (a project tree), else absolute.
    Symlinks are resolved first: a ``..`` is followed from the folder's real place."""
    path, folder, cwd = (Path(os.path.realpath(p)) for p in (path, folder, Path.cwd()))
    if path.is_relative_to(folder) or (path.is_relative_to(cwd) and folder.is_relative_to(cwd)):
        return os.path.relpath(path, folder)
    return str(path)


FIT_RECORD = "fit.json"


def _fit_key(argv: Sequence[str], configs: Sequence[Path], threads: int) -> dict:
    """What a resumed fit must share with the interrupted one: its arguments, its config files' contents and the
    command's torch threads (another count trains other weights: the resumed experts matched no uninterrupted
    run)."""
    return {"argv": list(argv), "configs": {str(c): sha256_file(c) for c in configs},
            "threads": threads}


def _read_record(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
        if not (isinstance(record["key"], dict) and isinstance(record["finished"], bool)):
            raise TypeError("its key or finished entry has the wrong type")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--resume: {path} is not a fit record ({type(err).__name__}: {err}); delete it to train "
                         f"the expert again") from None
    return record


def _active_run(client: Any, run_id: str | None) -> bool:
    """Whether the MLflow store holds run ``run_id`` (a resume may use another store, or the run was deleted)."""
    from mlflow.exceptions import MlflowException

    try:
        return run_id is not None and client.get_run(run_id).info.lifecycle_stage == "active"
    except MlflowException:
        return False


def earlier_parent(client: Any, out_dir: Path, names: Sequence[str], kind: str) -> str | None:
    """The parent MLflow run (tagged ``regnet.kind`` ``kind``) of the experts' recorded fits under ``out_dir``, if
    the store holds it, it did not finish and it trains the same experts ``names`` (in stage order): a resumed
    command logs on in it, where a new one left the killed one RUNNING beside it."""
    for name in names:
        try:
            record = json.loads((Path(out_dir) / name / FIT_RECORD).read_text())
        except (OSError, ValueError):
            continue
        run_id = record.get("run_id") if isinstance(record, dict) else None
        if not _active_run(client, run_id):
            continue
        parent = client.get_run(run_id).data.tags.get("mlflow.parentRunId")
        if not _active_run(client, parent):
            continue
        run = client.get_run(parent)
        # a finished command's is its own (another --only, later): only an interrupted one is gone on with, and only
        # by the same experts (its immutable "experts" param; a demo's parent has none): a `--resume --only e2`
        # ended the interrupted run of all five FINISHED, those after e2 never trained
        same = run.data.params.get("experts", ", ".join(names)) == ", ".join(names)
        if run.data.tags.get("regnet.kind") == kind and run.info.status != "FINISHED" and same:
            return parent
    return None


def _expert_run(client: Any, experiment: str, name: str, tags: dict[str, str], resumed: str | None) -> str:
    """The MLflow run of an expert's fit: ``resumed`` (the interrupted fit's) if the store has it, else a new one."""
    if _active_run(client, resumed):
        for tag, value in {**provenance_tags(), **tags}.items():  # it may go on with another checkout
            client.set_tag(resumed, tag, value)
        client.update_run(resumed, status="RUNNING")
        return resumed
    return new_run(client, experiment, name, tags)


def _differences(old: dict, new: dict) -> str:
    """What a resume's fit record ``new`` changes of the interrupted one's ``old``, as the user would say it."""
    changed = [f"config {c} changed" for c in sorted(set(old["configs"]) | set(new["configs"]))
               if old["configs"].get(c) != new["configs"].get(c)]
    if "threads" in old and "threads" in new and old["threads"] != new["threads"]:  # older records have none
        changed.append(f"it was trained on {old['threads']} torch threads, this command has {new['threads']} "
                       "(--threads)")
    before = [a for a in old["argv"] if a not in new["argv"]]
    now = [a for a in new["argv"] if a not in old["argv"]]
    if before:
        changed.append(f"it was trained with {' '.join(before)}")
    if now:
        changed.append(f"this command gives {' '.join(now)}")
    return "; ".join(changed) or "the order of the arguments"


def train_expert(name: str, expert_config: Path, configs: Sequence[Path], out_dir: Path,
                 overrides: Sequence[str] = (), tracking_uri: str = DEFAULT_TRACKING_URI,
                 experiment: str = DEFAULT_EXPERIMENT, parent_run_id: str | None = None,
                 init_from: Path | None = None, resume: bool = False, label: str = "",
                 threads: int | None = None) -> Path:
    """One LightningCLI fit of expert ``name``; → its best checkpoint (``last.ckpt`` if none was ranked).

    ``init_from``: a checkpoint whose network weights the fit starts from (:class:`InitFromCheckpoint`).
    ``<out_dir>/<name>/fit.json`` records the fit's arguments, the SHA-256 of its configs, its MLflow run and
    whether it finished. ``resume``: a fit that finished with the same arguments and configs is not repeated, an
    interrupted one goes on from its ``last.ckpt`` in its own MLflow run (moved under ``parent_run_id``), and
    one started otherwise is refused (ValueError naming what differs). ``label``: e.g. "(2/5)", for messages.
    ``threads``: the command's torch threads, as it started (default: now; Lightning's DDP lowers them in the
    process during a fit, so the next expert's count would read otherwise).
    """
    from mlflow import MlflowClient

    from regnet_pl.training import keep_aside, run_lightning_cli

    ckpt_dir = out_dir / name / "checkpoints"
    record_path = out_dir / name / FIT_RECORD
    leader = rank_zero_only.rank == 0
    argv = ["fit"]
    for c in (*configs, expert_config):
        argv += ["--config", str(c)]
    argv += [f"--checkpoint.dirpath={ckpt_dir}", "--checkpoint.filename=best",
             # re-training replaces best.ckpt instead of writing best-v1.ckpt beside a stale one
             "--checkpoint.enable_version_counter=false", *overrides]
    init = []
    if init_from is not None:
        callback = {"class_path": "regnet_pl.experts.InitFromCheckpoint", "init_args": {"path": str(init_from)}}
        init = [f"--trainer.callbacks+={json.dumps(callback)}"]
    key = _fit_key(argv + init, (*configs, expert_config), torch.get_num_threads() if threads is None else threads)
    record = _read_record(record_path) if resume and record_path.is_file() else None
    if record is not None and ("threads" not in record["key"] or not leader):
        # older records have none; and DDP's other ranks start on the threads Lightning gave them (OMP_NUM_THREADS),
        # not the command's: the leader alone checks them
        key["threads"] = record["key"].get("threads")
        if key["threads"] is None:
            key.pop("threads")
    if record is not None and record["key"] != key:
        raise ValueError(f"--resume: expert {name} in {out_dir} was trained with other settings "
                         f"({_differences(record['key'], key)}); train it again without --resume")
    client = MlflowClient(tracking_uri)
    if record is not None and record["finished"]:
        best = Path(record["best"])
        if not best.is_file():
            raise FileNotFoundError(f"--resume: expert {name} finished, but its checkpoint {best} is missing")
        written_by = _checkpoint_run(best)
        if written_by is not None and written_by not in (record.get("run_id"), *record.get("earlier_runs", [])):
            # a fit by hand into the folder: fit.json, left behind when its checkpoints were moved aside, vouched
            # for weights of another training
            raise ValueError(f"--resume: {best} was written by MLflow run {written_by}, not by the fit {record_path} "
                             f"records ({record.get('run_id')}); train {name} again without --resume")
        if leader and parent_run_id and _active_run(client, record.get("run_id")):
            client.set_tag(record["run_id"], "mlflow.parentRunId", parent_run_id)
        if leader:
            print(f"{program()} experts: {name} {label} finished before with these settings: {best}", flush=True)
        return best
    last = ckpt_dir / "last.ckpt"
    resume_from = last if record is not None and last.is_file() else None
    # the MLflow runs of this training (a resume into a store without its run opens another)
    runs = [*(record or {}).get("earlier_runs", []), (record or {}).get("run_id")]
    if resume_from is not None and _checkpoint_run(last) not in (None, *runs):
        # the last.ckpt of an earlier training: this fit was stopped before it wrote its first checkpoint
        resume_from = None
    if resume_from is None and leader and any(ckpt_dir.glob("*.ckpt")):
        # a new fit must not leave an earlier training's best.ckpt / last.ckpt beside its own: a resume went on
        # from (and a cascade file named) those of the earlier one
        kept = keep_aside(ckpt_dir)
        why = (f"has no fit record in {record_path.parent} (trained before regnet-pl kept one?)" if resume and
               record is None else "is trained again")
        print(f"{program()} experts: {name} {label} {why}: the checkpoints of its earlier training are now in {kept}",
              flush=True)
    run_id, earlier = None, []
    if leader:
        tags = {"regnet.expert": name, **({"mlflow.parentRunId": parent_run_id} if parent_run_id else {}),
                **({"regnet.init_from": str(init_from)} if init_from is not None else {})}
        run_id = _expert_run(client, experiment, name, tags, record.get("run_id") if resume_from else None)
        earlier = [r for r in runs if r and r != run_id] if resume_from else []
        atomic_write_text(record_path, json.dumps({"key": key, "run_id": run_id, "finished": False,
                                                   **({"earlier_runs": earlier} if earlier else {})}, indent=1))
    logger = {"class_path": "lightning.pytorch.loggers.MLFlowLogger",
              "init_args": {"experiment_name": experiment, "tracking_uri": tracking_uri, "run_name": name,
                            "run_id": run_id, "log_model": False}}
    argv.append(f"--trainer.logger={json.dumps(logger)}")
    if resume_from is not None:
        # the checkpoint holds the weights; InitFromCheckpoint (at fit start, after the restore) would undo them
        if leader:
            print(f"{program()} experts: {name} {label} goes on from {resume_from}", flush=True)
        argv.append(f"--ckpt_path={resume_from}")
    else:
        if leader:
            print(f"{program()} experts: training {name} {label}" + (f", starting from {init_from}" if init else ""),
                  flush=True)
        argv += init
    try:
        cli = run_lightning_cli(argv)
    except BaseException:
        # e.g. a bad argument: the run was made before the fit, and no logger will end it
        if run_id is not None and client.get_run(run_id).info.status == "RUNNING":
            client.set_terminated(run_id, "FAILED")
        raise
    callback = cli.trainer.checkpoint_callback
    best = Path(callback.best_model_path) if callback and callback.best_model_path else ckpt_dir / "last.ckpt"
    if not best.is_file():
        raise FileNotFoundError(f"expert {name}: training wrote no checkpoint in {ckpt_dir}")
    if leader:  # with the earlier runs, which may have written its checkpoints
        atomic_write_text(record_path, json.dumps({"key": key, "run_id": run_id, "finished": True, "best": str(best),
                                                   **({"earlier_runs": earlier} if earlier else {})}, indent=1))
    return best


# fit options regnet experts sets per expert, and what to give instead
OWN_OPTIONS = {"--checkpoint.dirpath": "give --out-dir", "--checkpoint.filename": "it is best.ckpt",
               "--ckpt_path": "--resume goes on with an interrupted run"}


def _checkpoint_run(path: Path) -> str | None:
    """The MLflow run id a checkpoint was written in (``RecordMLflowRun``), None if it names none."""
    try:
        return checkpoint_run_id(torch.load(path, map_location="cpu", weights_only=True, mmap=True))
    except Exception:  # unreadable: Lightning's restore says what is wrong with it
        return None


def expert_checkpoint(folder: Path, name: str) -> Path:
    """The checkpoint of expert ``name`` that a `regnet experts` run with ``--out-dir folder`` ended with: the one
    its ``fit.json`` records (``last.ckpt`` when no validation ranked one), by name, so a copied or moved folder
    still works; else ``best.ckpt``."""
    ckpt_dir = Path(folder) / name / "checkpoints"
    try:
        record = json.loads((Path(folder) / name / FIT_RECORD).read_text())
        recorded = ckpt_dir / Path(record["best"]).name if record.get("finished") else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        recorded = None
    return recorded if recorded is not None and recorded.is_file() else ckpt_dir / "best.ckpt"


def write_cascade_file(path: Path, name: str, checkpoints: Sequence[Path], representation: str | None,
                       comment: str) -> Path:
    """A cascade file (see :mod:`regnet_pl.cascade`) naming ``checkpoints`` in stage order, atomically."""
    body = {"name": name, "experts": [_relative(c, path.parent) for c in checkpoints]}
    if representation:
        body["representation"] = representation
    text = "".join(f"# {line}\n" for line in comment.splitlines()) + yaml.safe_dump(body, sort_keys=False)
    return atomic_write_text(path, text)


def _representation(checkpoints: Sequence[Path], configs: Sequence[Path], overrides: Sequence[str]) -> str | None:
    """The model.representation of the cascade: the trained checkpoints' (None if they differ), else what the
    configs and then the command line's overrides set (the last one wins, as in LightningCLI)."""
    trained = set()
    for path in checkpoints:
        try:
            hparams = torch.load(path, map_location="cpu", weights_only=True, mmap=True).get("hyper_parameters", {})
        except Exception:  # missing or unreadable: the cascade file names it, and loading it says what is wrong
            continue
        if isinstance(hparams, dict) and hparams.get("representation") is not None:
            trained.add(hparams["representation"])
    if trained:
        return trained.pop() if len(trained) == 1 else None
    value = None
    for c in configs:
        data = load_yaml(c) or {}
        model = data.get("model") if isinstance(data, dict) else None
        value = model.get("representation", value) if isinstance(model, dict) else value
    for i, arg in enumerate(overrides):  # --model.representation=X or --model.representation X
        key, eq, given = arg.partition("=")
        if key == "--model.representation":
            value = given if eq else (overrides[i + 1] if i + 1 < len(overrides) else value)
    return value


def _say_resume(name: str, leader: bool) -> None:
    if leader:
        print(f"{program()} experts: {name} did not finish; the same command with --resume goes on with it (from its "
              "last.ckpt, if it wrote one)", file=sys.stderr, flush=True)


def train_experts(configs: Sequence[Path], out_dir: Path, only: str | None = None,
                  overrides: Sequence[str] = (), cascade_dir: Path | None = None,
                  tracking_uri: str = DEFAULT_TRACKING_URI, experiment: str = DEFAULT_EXPERIMENT,
                  expert_dir: Path = EXPERT_DIR, parent_run_id: str | None = None,
                  per_expert_overrides: dict[str, Sequence[str]] | None = None,
                  warm_start: bool = False, fine_tune_from: Path | None = None,
                  resume: bool = False) -> dict[str, Path]:
    """Train the selected experts in stage order and write ``offline.yaml`` / ``online.yaml``.

    ``warm_start``: every expert after the first starts from the previous expert's best checkpoint
    (trained now, or before under ``out_dir``). ``fine_tune_from``: the ``out_dir`` of an earlier run; every
    expert starts from its own best checkpoint there (all are checked before any training). Returns expert
    name → best checkpoint. The cascade files name all experts' checkpoint paths under ``out_dir`` (trained
    now or before), so training a subset (``only``) keeps the others. ``resume``: see :func:`train_expert`;
    every expert's MLflow run ends up under this invocation's parent run.
    """
    from mlflow import MlflowClient

    for c in configs:
        if not Path(c).is_file():
            raise FileNotFoundError(not_found(c))
    for arg in [*overrides, *(a for extra in (per_expert_overrides or {}).values() for a in extra)]:
        option = arg.split("=", 1)[0]
        if option in OWN_OPTIONS:
            # every expert would write (or resume from) the same file, and the cascade would name it five times
            raise ValueError(f"{option} is set for each expert by regnet experts (<out-dir>/<expert>/checkpoints); "
                             f"{OWN_OPTIONS[option]}")
    all_experts = expert_configs(expert_dir)
    chosen = select_experts(all_experts, only)
    if fine_tune_from is not None:
        if warm_start:
            raise ValueError("warm start and fine-tuning both choose each expert's start: give one of them")
        if os.path.realpath(fine_tune_from) == os.path.realpath(out_dir):
            # each expert would move the checkpoints it starts from aside (and replace them): keep both cascades
            raise ValueError(f"--fine-tune-from {fine_tune_from} is the --out-dir: give the fine-tuned experts a "
                             "folder of their own (e.g. --out-dir runs/my_rig)")
        missing = [str(p) for p in (expert_checkpoint(fine_tune_from, n) for n in chosen) if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"fine-tuning needs every chosen expert's checkpoint; missing: "
                                    f"{', '.join(missing)}")
    names = list(all_experts)
    for name in chosen if warm_start else ():
        # every expert whose previous one is not trained now (--only e1,e3: e3's e2), not the first alone: found at
        # the fit's start, it failed after the experts before it had trained, and left an MLflow run behind
        i = names.index(name)
        before = names[i - 1] if i > 0 else None
        if before is not None and before not in chosen and not expert_checkpoint(out_dir, before).is_file():
            raise FileNotFoundError(f"warm start: {name} starts from {before}, which has no checkpoint in {out_dir} "
                                    f"({expert_checkpoint(out_dir, before)}): train it first, or add it to --only")
    # Under DDP (-- --trainer.strategy=ddp) Lightning runs this whole command again in every other rank's
    # process: only rank 0 keeps the MLflow parent run, the cascade files and the messages.
    leader = rank_zero_only.rank == 0
    check_tracking_uri(tracking_uri)
    threads = torch.get_num_threads()  # before any fit: under DDP, Lightning lowers them during one
    client = MlflowClient(tracking_uri)
    own_parent = parent_run_id is None and leader
    earlier = earlier_parent(client, out_dir, list(chosen), "experts") if own_parent and resume else None
    if earlier is not None:
        parent_run_id = earlier
        client.update_run(parent_run_id, status="RUNNING")
    elif own_parent:
        parent_run_id = new_run(client, experiment, "experts", {"regnet.kind": "experts"})
        client.log_param(parent_run_id, "configs", ", ".join(map(str, configs)))
        client.log_param(parent_run_id, "experts", ", ".join(chosen))
        # what tells two parent runs apart in the UI (an own rig's data.root, --max-steps, a fine-tune)
        client.log_param(parent_run_id, "out_dir", str(out_dir))
        client.log_param(parent_run_id, "start", f"fine-tune from {fine_tune_from}" if fine_tune_from else
                         "warm start" if warm_start else "scratch")
        if overrides:
            client.log_param(parent_run_id, "overrides", redact(" ".join(overrides))[:6000])
    trained: dict[str, Path] = {}
    status = "FAILED"
    try:
        for name, cfg in chosen.items():
            extra = [*overrides, *((per_expert_overrides or {}).get(name, ()))]
            before = names[names.index(name) - 1] if names.index(name) > 0 else None
            init = expert_checkpoint(fine_tune_from, name) if fine_tune_from else None
            if warm_start and before is not None:
                init = trained.get(before, expert_checkpoint(out_dir, before))
            try:
                trained[name] = train_expert(name, cfg, configs, out_dir, extra, tracking_uri, experiment,
                                             parent_run_id, init, resume=resume,
                                             label=f"({len(trained) + 1}/{len(chosen)})", threads=threads)
            except (ValueError, FileNotFoundError):  # settings, data or files: the error says what to mend
                raise
            except SystemExit as err:
                if err.code != 2:  # jsonargparse's 2: a bad setting, which a resume would meet again
                    _say_resume(name, leader)
                raise
            except BaseException:  # Lightning ends a fit stopped by Ctrl-C with SystemExit(1)
                _say_resume(name, leader)
                raise
        status = "FINISHED"
    finally:
        if own_parent:
            client.set_terminated(parent_run_id, status)
    if not leader:
        return trained
    checkpoints = {n: trained.get(n, expert_checkpoint(out_dir, n)) for n in all_experts}
    # the checkpoints' own: `-- --model.representation=quaternion` or an expert's config may set another
    representation = _representation(list(checkpoints.values()), configs, overrides)
    cascade_dir = cascade_dir or out_dir
    origin = f"written by `regnet experts` from {', '.join(map(str, configs))}"
    if overrides:  # what the configs alone do not say (data.root, data.crop, ...)
        origin += f" with {redact(' '.join(overrides))}"
    write_cascade_file(cascade_dir / "offline.yaml", "offline", list(checkpoints.values()), representation,
                       f"Offline cascade (paper Sec. IV-C): all experts, largest range first.\n{origin}")
    online = [p for n, p in checkpoints.items() if n.split("_")[0] in ONLINE]
    if online:
        write_cascade_file(cascade_dir / "online.yaml", "online", online, representation,
                           f"Online cascade (paper Sec. IV-C, Fig. 8): the 2°/0.2 m and 1°/0.1 m experts."
                           f"\n{origin}")
    else:  # a file of no experts cannot be loaded
        print(f"{program()} experts: note: no online.yaml: {expert_dir} has no {' or '.join(sorted(ONLINE))} expert",
              file=sys.stderr)
    missing = [n for n, p in checkpoints.items() if not p.is_file()]
    if missing:
        print(f"{program()} experts: note: no checkpoint yet for {', '.join(missing)}; the cascade files name "
              f"where they will be", file=sys.stderr)
    return trained


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} experts",
        description="Train the five RegNet experts (conf/experts/e*.yaml) one after the other with "
        "LightningCLI, then write the offline (all five) and online (e4, e5) cascade files. Arguments "
        "after -- go to every `fit` (e.g. -- --trainer.accelerator=gpu).")
    p.add_argument("--data-config", type=Path, default=Path("conf/synthetic.yaml"),
                   help="data (and model) config (default conf/synthetic.yaml)")
    p.add_argument("--preset", type=Path, action="append",
                   help="further config(s) composed after the data config (default conf/cpu_small.yaml; "
                   "repeatable; --preset none for none)")
    p.add_argument("--max-steps", type=int, help="trainer.max_steps for every expert; the steps alone then bound "
                   "each fit (trainer.max_epochs -1), unless --max-epochs is given too")
    p.add_argument("--max-epochs", type=int, help="trainer.max_epochs for every expert")
    p.add_argument("--only", help="comma-separated experts to train, e.g. e1,e2 (default all)")
    p.add_argument("--out-dir", type=Path, default=Path("runs/experts"), help="default runs/experts")
    p.add_argument("--warm-start", action="store_true",
                   help="start every expert after the first from the previous expert's weights")
    p.add_argument("--fine-tune-from", type=Path, metavar="DIR",
                   help="start every expert from its own best checkpoint under DIR, the --out-dir of an earlier "
                   "run (e.g. fine-tune a synthetic-trained cascade on your rig's drives)")
    p.add_argument("--resume", action="store_true",
                   help="go on with an interrupted run of the same command: experts that finished are not trained "
                   "again, the interrupted one goes on from its last.ckpt (refused if the configs or arguments "
                   "changed)")
    p.add_argument("--cascade-dir", type=Path, help="where offline.yaml / online.yaml go (default --out-dir)")
    p.add_argument("--expert-dir", type=Path, default=EXPERT_DIR,
                   help=f"expert configs (default {EXPERT_DIR})")
    add_threads_argument(p, "of the training process (e.g. 1 when data.num_workers=1 on 2 cores: small ops "
                            "stall on oversubscribed threads)")
    p.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI,
                   help=f"MLflow tracking URI (default {DEFAULT_TRACKING_URI})")
    p.add_argument("--experiment", default=DEFAULT_EXPERIMENT,
                   help=f"MLflow experiment (default {DEFAULT_EXPERIMENT})")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough = argv[argv.index("--") + 1:] if "--" in argv else []
    args = _parser().parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    set_threads(args.threads)
    presets = args.preset or [Path("conf/cpu_small.yaml")]
    configs = [args.data_config, *(p for p in presets if str(p) != "none")]
    overrides = list(passthrough)
    if args.max_steps is not None:
        overrides.append(f"--trainer.max_steps={args.max_steps}")
    if args.max_epochs is not None:
        overrides.append(f"--trainer.max_epochs={args.max_epochs}")
    elif args.max_steps is not None:
        # conf/synthetic.yaml's max_epochs: 10 stopped `--max-steps 30` at 20 on its 16 training frames
        overrides.append("--trainer.max_epochs=-1")
    try:
        trained = train_experts(configs, args.out_dir, args.only, overrides, args.cascade_dir,
                                args.tracking_uri, args.experiment, args.expert_dir,
                                warm_start=args.warm_start, fine_tune_from=args.fine_tune_from,
                                resume=args.resume)
    except (FileNotFoundError, ValueError) as err:
        say_error("experts", err)
        return 2
    except KeyboardInterrupt:
        return 130
    if rank_zero_only.rank != 0:
        return 0
    cascade_dir = args.cascade_dir or args.out_dir
    for name, path in trained.items():
        print(f"  {name}: {path}")
    written = [cascade_dir / f for f in ("offline.yaml", "online.yaml") if (cascade_dir / f).is_file()]
    print(f"cascades: {', '.join(map(str, written))}")
    return 0
