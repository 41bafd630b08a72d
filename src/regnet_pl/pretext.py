"""``regnet pretrain-rgb``: start the RGB stream without ImageNet weights, from the rig's own data.

The paper starts the RGB stream from NiN ImageNet weights (``model.rgb_weights``, docs/pretrained.md), which
cannot be downloaded here. A calibrated rig gives another start for free. Under the true ``T_cam_velo`` the
LiDAR's inverse-depth image is a per-pixel target for the camera image. Predicting it teaches the stream what
a matching network needs from the image: depth edges, the ground, objects. Trained from scratch with the
rest of the paper's network (no normalisation) under a CPU budget, the stream dies or is ignored
(docs/accuracy.md).

The pretext network is the RGB stream (:func:`regnet_pl.models.nin.nin_stream`) with one 1×1 convolution per
NiN block, each upsampled (bilinear) to the input size; their sum is the prediction. The loss is the mean
absolute error in 1/m over the pixels that hold a LiDAR point. Inputs are mean-adjusted with the training
images' mean RGB, as in :class:`regnet_pl.models.RegNet`.

The output file holds the stream's weights under the Caffe NiN layer names, with ``input_convention: rgb_01``,
so ``model.rgb_weights: FILE`` loads it like the ImageNet file; ``width`` must match the experts'. Its
``pretext`` entry records the settings, the configs' SHA-256, the final errors and the code's provenance.
"""

from __future__ import annotations

import argparse
import inspect
import io
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException
from torch import Tensor, nn
from torch.nn import functional as F
from torch.utils.data import DataLoader, RandomSampler

from regnet_pl.data.datamodule import CalibratedSamples, CalibrationDataModule, resolve_drives
from regnet_pl.data.files import (
    atomic_write_bytes,
    check_not_input,
    check_output_path,
    did_you_mean,
    load_yaml,
    not_found,
    sha256_file,
)
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import check_not_source, input_calibration_files, open_source
from regnet_pl.exits import program
from regnet_pl.models.nin import INITS, NiNBlock, check_input_size, init_weight, nin_stream, rgb_convs
from regnet_pl.models.regnet import RegNet
from regnet_pl.tracking import provenance
from regnet_pl.training import ProgressBar, quiet_lightning

__all__ = ["DATA_KEYS", "DepthPretext", "main", "masked_l1"]

# the data settings of a training config that the pretext reads (the rest describe decalibrations)
# the perturbation CSVs and the range that fills their placeholders: read only to keep --out off them
DATA_KEYS = ("root", "train", "val", "split", "crop", "scale", "densify_kernel", "min_depth", "cache_frames",
             "val_perturbations", "test_perturbations", "max_rotation_deg", "max_translation_m")


def masked_l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean |pred − target| over the pixels where ``target`` (B×1×H×W inverse depth, 0 = no point) is > 0."""
    mask = target > 0
    if not bool(mask.any()):
        return pred.sum() * 0.0
    return (pred - target).abs()[mask].mean()


class DepthPretext(L.LightningModule):
    """The RGB stream predicting the inverse-depth image (module docstring).

    input_size: (height, width) of the network input, pixels; width, init: as for :class:`RegNet`.
    lr: Adam learning rate. rgb_mean: per-channel mean of the training images in [0, 1] units.
    """

    def __init__(self, input_size: tuple[int, int], width: float = 1.0, init: str = "kaiming", lr: float = 1e-3,
                 rgb_mean: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__()
        if init not in INITS:
            raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
        if not (math.isfinite(width) and width > 0):
            raise ValueError(f"width must be a finite number > 0, got {width!r}")
        if not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
        check_input_size(*input_size)
        self.save_hyperparameters()
        self.rgb = nin_stream(3, width)
        self.heads = nn.ModuleList(nn.Conv2d(m.convs[-1].out_channels, 1, 1) for m in self.rgb
                                   if isinstance(m, NiNBlock))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                init_weight(m.weight, init, relu_follows=not any(m is h for h in self.heads))
                nn.init.zeros_(m.bias)
        self.register_buffer("rgb_mean", torch.as_tensor(rgb_mean, dtype=torch.float32).reshape(1, 3, 1, 1))

    def forward(self, image: Tensor) -> Tensor:
        """image B×3×H×W RGB [0, 1] → B×1×H×W predicted inverse depth (1/m)."""
        x, out, heads = image - self.rgb_mean, 0.0, iter(self.heads)
        for layer in self.rgb:
            x = layer(x)
            if isinstance(layer, NiNBlock):
                out = out + F.interpolate(next(heads)(x), size=image.shape[-2:], mode="bilinear",
                                          align_corners=False)
        return out

    def _step(self, batch: Mapping[str, Any], stage: str) -> Tensor:
        loss = masked_l1(self(batch["image"]), batch["depth"])
        self.log(f"pretext/{stage}_l1", loss, prog_bar=True, on_step=stage == "train", on_epoch=stage == "val",
                 batch_size=len(batch["image"]))
        return loss

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        return self._step(batch, "val")

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)

    def rgb_weights(self) -> dict[str, Any]:
        """The stream as a ``model.rgb_weights`` file's content (Caffe NiN names, ``input_convention``)."""
        state = {f"{name}.{p}": getattr(conv, p).detach().cpu().clone()
                 for name, conv in rgb_convs(self.rgb).items() for p in ("weight", "bias")}
        return {"state_dict": state, "input_convention": "rgb_01", "source": "regnet_pl.pretext",
                "width": self.hparams.width, "input_size": [int(s) for s in self.hparams.input_size],
                "rgb_mean": self.rgb_mean.flatten().tolist()}


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), dict) else value
    return out


# what a `regnet fit` config may hold besides model: and data:, which this command does not read
_FIT_SECTIONS = ("trainer", "checkpoint", "progress_bar", "seed_everything", "ckpt_path", "optimizer", "lr_scheduler")


def _check_keys(path: Path, content: Mapping[str, Any]) -> None:
    """A key no `regnet fit` takes (a typo: data.scal) is refused here too: pretrain-rgb would train at the
    default scale and only the experts' fit would find it."""
    takes = {"model": inspect.signature(RegNet).parameters, "data": inspect.signature(CalibrationDataModule).parameters}
    for section, values in content.items():
        known = [*takes, *_FIT_SECTIONS]
        if section not in known:
            raise ValueError(f"{path}: {section}: not a section of a fit config{did_you_mean(section, known)}")
        if section in takes and isinstance(values, Mapping):
            for key in values:
                if key not in takes[section]:
                    raise ValueError(f"{path}: {section}.{key}: RegNet's fit takes no such setting"
                                     + did_you_mean(key, list(takes[section]), f"{section}."))


def _test_inputs(root: str | os.PathLike, entries: Sequence[str]) -> tuple[list[Path], list[Path]]:
    """The folders of the data.test drives ``entries`` (relative to ``root``) and their calibration files, as far as
    they exist and open: the pretext does not read them, so a missing or broken one is the fit's to report."""
    folders: list[Path] = []
    calib: list[Path] = []
    for entry in entries:
        try:
            found = resolve_drives(root, [entry], "data.test")
        except DataError:
            continue
        for folder in found:
            folders.append(folder)
            try:
                calib += input_calibration_files(open_source(folder))
            except DataError:
                pass
    return folders, calib


def read_configs(paths: Sequence[Path]) -> dict[str, Any]:
    """The training configs merged in order, as ``regnet fit --config A --config B`` reads them."""
    merged: dict[str, Any] = {}
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(not_found(path))
        content = load_yaml(path) or {}
        if not isinstance(content, Mapping):
            raise ValueError(f"{path}: expected a mapping of sections (model:, data:, …)")
        _check_keys(path, content)
        merged = _merge(merged, content)
    return merged


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} pretrain-rgb",
        description="Pretrain the RGB stream to predict the LiDAR's inverse depth from the image, on the "
        "training drives of the same configs the experts train with; writes a model.rgb_weights file.")
    p.add_argument("--config", type=Path, action="append", required=True,
                   help="training config(s), merged in order: their data.root, splits, crop, scale, densify_kernel, "
                   "min_depth and cache_frames and model.width / model.init are used; --batch-size, --lr, --seed "
                   "and --workers stand for the rest")
    p.add_argument("--out", type=Path, required=True, help="the rgb_weights file to write (atomically)")
    p.add_argument("--steps", type=int, default=3000, help="training steps (default 3000)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--batch-size", type=int, default=16, help="frames per step (default 16)")
    p.add_argument("--workers", type=int, default=1, help="data loader worker processes (default 1)")
    p.add_argument("--val-every", type=int, default=500, help="validate every this many steps (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--accelerator", default="auto", help="Lightning accelerator (default auto)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    check_output_path(args.out, "--out", folder=False)  # before the training, not after it
    for name in ("steps", "batch_size", "val_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.workers < 0:
        raise ValueError(f"--workers must be >= 0, got {args.workers}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ValueError(f"--lr must be a finite number > 0, got {args.lr}")
    if not 0 <= args.seed < 2**32:
        raise ValueError(f"--seed must be in [0, 2**32), got {args.seed}")
    check_not_input(args.out, "--out", files=args.config)  # it would replace a config with the weights
    config = read_configs(args.config)
    data_cfg, model_cfg = config.get("data") or {}, config.get("model") or {}
    if data_cfg.get("photometric"):
        print(f"{program()} pretrain-rgb: data.photometric is ignored; the pretext trains on the images as recorded",
              file=sys.stderr)
    if model_cfg.get("norm", "none") != "none":
        print(f"{program()} pretrain-rgb: model.norm {model_cfg['norm']!r} is not used: the pretext stream trains "
              "without normalisation (in the fit, BatchNorm after each convolution re-centres the pretrained features)",
              file=sys.stderr)
    width = model_cfg.get("width", 1.0)
    if not (isinstance(width, int | float) and math.isfinite(width) and width > 0):
        raise ValueError(f"model.width must be a finite number > 0, got {width!r}")
    dm = CalibrationDataModule(**{k: data_cfg[k] for k in DATA_KEYS if k in data_cfg})
    check_input_size(*dm.input_size, key="the network input (data.crop × data.scale)")
    # the drives' calibration files and frames too, before the training: the weights written over
    # calib_velo_to_cam.txt (or a frame) broke the drive for every later fit
    drives = [*dm.sources("train"), *(dm.sources("val") if dm.entries["val"] else [])]
    # and data.split, read like the configs to find those drives: the weights replaced the split file
    check_not_source(args.out, "--out", drives, files=[*args.config, *filter(None, [dm.hparams.get("split")])])
    # and the test drives, which a fit of these configs evaluates on: the weights replaced a test frame with a zip
    test = data_cfg.get("test") or dm.entries["test"]
    folders, inputs = _test_inputs(dm.root, [test] if isinstance(test, str) else list(test))
    # and the perturbation CSVs its validation and test read: the weights replaced data.val_perturbations
    inputs += filter(None, [dm.perturbation_file(split) for split in ("val", "test")])
    check_not_input(args.out, "--out", files=inputs, folders=folders)
    L.seed_everything(args.seed, verbose=False)
    train = CalibratedSamples(dm.sources("train"), dm.inputs, cache=dm.cache_frames)
    rgb_mean = torch.stack([train[i]["image"].double().mean(dim=(1, 2))
                            for i in torch.randperm(len(train))[:64].tolist()]).mean(0)
    init = model_cfg.get("init", "kaiming")
    if init not in INITS:
        raise ValueError(f"model.init must be one of {', '.join(INITS)}, got {init!r}")
    model = DepthPretext(dm.input_size, width=float(width), init=init, lr=args.lr, rgb_mean=rgb_mean.tolist())
    loader_args = {"batch_size": args.batch_size, "num_workers": args.workers,
                   "persistent_workers": args.workers > 0}
    # data.cache_frames as in a fit: a cached validation set of full-size drives held gigabytes
    val = ([DataLoader(CalibratedSamples(dm.sources("val"), dm.inputs, cache=dm.cache_frames), **loader_args)]
           if dm.entries["val"] else None)
    # validation by steps, not epochs: a short-drive set has fewer frames per epoch than val_every steps
    schedule = ({"val_check_interval": args.val_every, "check_val_every_n_epoch": None} if val
                else {"limit_val_batches": 0})
    with quiet_lightning():
        try:
            trainer = L.Trainer(max_steps=args.steps, max_epochs=-1, accelerator=args.accelerator, devices=1,
                                logger=False, enable_checkpointing=False, enable_model_summary=False,
                                enable_progress_bar=not args.quiet, num_sanity_val_steps=0,
                                callbacks=[] if args.quiet else [ProgressBar()], **schedule)
        except MisconfigurationException as err:
            raise ValueError(f"--accelerator {args.accelerator}: {err}") from None
        # the order from a generator of its own: with shuffle=True it came from the global RNG, from which a
        # single-process loader draws a worker seed every epoch and persistent workers once, so --seed gave other
        # weights with --workers 0 than with --workers 1
        order = RandomSampler(train, generator=torch.Generator().manual_seed(args.seed))
        trainer.fit(model, DataLoader(train, sampler=order, **loader_args), val)
        if val and args.steps % args.val_every:  # the last validation was of earlier weights than those written
            trainer.validate(model, val, verbose=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    # what made these weights, in the file itself: a fit records only its path, which a later run may overwrite
    record = {"argv": list(sys.argv[1:] if argv is None else argv), "steps": args.steps,
              "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed, "val_every": args.val_every,
              "configs": {os.fspath(c): sha256_file(c) for c in args.config},
              "metrics": {k: v for k, v in metrics.items() if k.startswith("pretext/")}, "provenance": provenance()}
    buffer = io.BytesIO()
    torch.save({**model.rgb_weights(), "pretext": record}, buffer)
    atomic_write_bytes(args.out, buffer.getvalue())
    shown = ", ".join(f"{k} {v:.4f} 1/m" for k, v in metrics.items() if k.startswith("pretext/"))
    print(f"wrote {os.fspath(args.out)} (width {model.hparams.width:g}, {args.steps} steps; {shown}); "
          f"train the experts with --model.rgb_weights={os.fspath(args.out)}")
    return 0
