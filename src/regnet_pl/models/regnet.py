"""The RegNet LightningModule: one expert network trained on one decalibration range.

Batches are the DataModule's dicts (``image`` B×3×H×W RGB [0, 1], ``depth`` B×1×H×W inverse depth 1/m,
``target`` B×D = ``encode(φ)``, ``T_init`` / ``T_gt`` B×4×4 float64, ``frame_id``); mean adjustment with the
statistics stored in the model (buffers ``rgb_mean``, ``depth_mean``) happens inside :meth:`RegNet.forward`,
so inference always applies the training statistics.

Loss: Caffe's ``EuclideanLoss`` as in the paper, ``1/(2B) · Σ_b ‖ŷ_b − y_b‖²`` on the encoded targets.

Logged names (stable: sweeps, checkpoint monitors and MLflow compare views use them):

* ``train/loss`` (every step), ``val/loss``, ``test/loss`` (epoch means);
* with ``data.val_swap_images``, ``val_swapped/<metric>`` (the metrics below with every frame's camera image
  swapped for another frame's) and ``val/camera_ratio_rotation`` / ``val/camera_ratio_translation``
  (swapped / own rotation and translation MAE; 1.0 = the network does not use the camera);
* ``val/rgb_live_channels``, ``val/depth_live_channels``: the fraction of each stream's output channels that
  are positive on some validation image (:class:`~regnet_pl.metrics.LiveChannels`). At 0 the stream's ReLUs
  are dead: the estimate no longer depends on that input and no gradient can revive it, and a warning says so;
* for ``val/`` and ``test/``, on decoded transforms ``Ĥ = T_init · φ̂⁻¹`` against ``T_gt`` (see
  :mod:`regnet_pl.metrics`), epoch means over all items: ``roll_deg``, ``pitch_deg``, ``yaw_deg``,
  ``x_m``, ``y_m``, ``z_m`` (per-axis absolute errors, i.e. MAE), ``angle_deg`` (geodesic angle),
  ``translation_m`` (translation error norm), ``rotation_mae_deg`` (mean of the three angle MAEs) and
  ``translation_mae_m`` (mean of the three translation MAEs), e.g. ``val/rotation_mae_deg``.

Checkpoints carry every hyperparameter (representation, range, f, input size, width, …) and the
normalisation buffers; :meth:`RegNet.load_expert` rebuilds an eval-mode model from one.
"""

from __future__ import annotations

import inspect
import math
import os
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor, nn
from torchmetrics import MeanMetric

from regnet_pl.data.files import path_str
from regnet_pl.geometry import check_ranges, check_representation, decode, encode, output_dim, se3_inverse
from regnet_pl.metrics import METRIC_NAMES, LiveChannels, PoseErrorMetrics
from regnet_pl.models.nin import STREAMS, RegNetNetwork, check_input_size, stream_channels


def euclidean_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Caffe ``EuclideanLoss``: ``Σ (pred − target)² / (2·B)`` for B×D tensors."""
    return 0.5 * (pred - target).pow(2).sum(dim=-1).mean()


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def fit_metrics(swap_images: bool = False) -> tuple[str, ...]:
    """The metric names :class:`RegNet` logs in ``fit`` (``val_swapped/*`` and the camera ratios only with
    ``data.val_swap_images``)."""
    names = ["train/loss", "val/loss", *(f"val/{m}" for m in METRIC_NAMES),
             *(f"val/{s}_live_channels" for s in STREAMS)]
    if swap_images:
        names += [*(f"val_swapped/{m}" for m in METRIC_NAMES), "val/camera_ratio_rotation",
                  "val/camera_ratio_translation"]
    return tuple(names)


def describe_load_error(err: Exception) -> str:
    """torch.load's error in a line: its weights-only refusal runs to paragraphs of advice to load with
    weights_only=False, which a foreign file must not get; what it refused is the line after "error:"."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    if not lines:
        return type(err).__name__
    for before, line in zip(lines, lines[1:], strict=False):
        if before.endswith("error:"):
            return f"{lines[0].split('. ')[0]}: {line}"
    return lines[0]


def exported_program_kind(path: str | os.PathLike[str]) -> str | None:
    """``"TorchScript"``, ``"torch.export"`` or ``"ONNX"`` for a file ``regnet export`` writes, else None: such
    a file is not a checkpoint, and torch.load's errors for it say "corrupted" or advise weights_only=False."""
    if str(path).endswith(".onnx"):
        return "ONNX"
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (OSError, zipfile.BadZipFile):
        return None
    if any(n.endswith("/archive_format") for n in names):  # torch.export.save's archive (.pt2)
        return "torch.export"
    if any(n.endswith("/constants.pkl") for n in names) and any("/code/" in n for n in names):
        return "TorchScript"
    return None


class RegNet(L.LightningModule):
    """RegNet (Schneider et al. 2017) expert: NiN two-stream network regressing a decalibration φ.

    representation: ``"euler"`` | ``"euler_range"`` | ``"quaternion"`` | ``"dual_quaternion"`` (output size 6, 6, 7,
        8; see :mod:`regnet_pl.geometry`).
    f: rotational scale factor of the targets (paper: 100).
    max_rotation_deg, max_translation_m: the expert's decalibration range (degrees, metres).
    input_size: network input (height, width) in pixels.
    width, depth_width: channel multipliers (1.0 / 0.5 = the paper's network; smaller for CPU runs).
    init: weight initialisation, ``"kaiming"``, ``"xavier"`` or ``"caffe_xavier"`` (see :mod:`regnet_pl.models.nin`).
    lr, betas, eps: Adam settings (paper: 1e-5, (0.9, 0.999), 1e-8, fixed learning rate).
    rgb_lr_scale: the RGB stream trains at ``lr × rgb_lr_scale``, everything else at ``lr`` (1 = the paper, one
        optimizer group): a smaller step for a stream started from ``rgb_weights``. From scratch at the demo's
        lr 1e-3, 0.1 slows the death of the stream's ReLUs but does not stop it (conf/rgb_lr.yaml). Not with
        ``freeze_rgb``.
    rgb_weights: local NiN ImageNet state-dict file for the RGB stream (format in
        :meth:`RegNetNetwork.load_rgb_weights`), loaded at construction; ``None`` = ``init`` only.
        Trained checkpoints hold the weights: :meth:`load_expert` does not need this file.
    freeze_rgb: train everything but the RGB stream, which keeps the weights it starts with (``rgb_weights``,
        or a warm start's); needs ``rgb_weights``, since a frozen random stream would never learn.
    norm: ``"none"`` (the paper's NiN) or ``"batch"`` (BatchNorm after every convolution; see
        :mod:`regnet_pl.models.nin`). Not with ``freeze_rgb``: training would still move the frozen stream's
        BatchNorm statistics.
    norm_eval_fraction: with ``norm="batch"``, the last this fraction of ``trainer.max_steps`` runs every
        BatchNorm in eval mode: it normalises with the running statistics inference uses, and those stop
        moving. Batch statistics of 8 samples are not the running ones; an expert trained on them alone is
        off at inference by a bias the cascade cannot remove (x +14 cm at ±0.5 m, README).
    """

    def __init__(
        self,
        representation: str = "dual_quaternion",
        f: float = 100.0,
        max_rotation_deg: float = 20.0,
        max_translation_m: float = 1.5,
        input_size: tuple[int, int] = (375, 1242),
        width: float = 1.0,
        depth_width: float = 0.5,
        lr: float = 1e-5,
        rgb_lr_scale: float = 1.0,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        rgb_weights: str | os.PathLike[str] | None = None,
        init: str = "kaiming",
        freeze_rgb: bool = False,
        norm: str = "none",
        norm_eval_fraction: float = 0.0,
    ) -> None:
        super().__init__()
        check_representation(representation)
        check_ranges(max_rotation_deg, max_translation_m, f)
        if (
            not isinstance(input_size, Sequence)
            or len(input_size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in input_size)
        ):
            raise ValueError(f"input_size must be (height, width) in pixels, got {input_size!r}")
        input_size = (int(input_size[0]), int(input_size[1]))
        check_input_size(*input_size, key="input_size (data.crop × data.scale when trained by regnet fit)")
        _check_positive("width", width)
        _check_positive("depth_width", depth_width)
        _check_positive("lr", lr)
        _check_positive("rgb_lr_scale", rgb_lr_scale)
        _check_positive("eps", eps)
        if len(betas) != 2 or not all(isinstance(b, int | float) and 0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {betas!r}")
        betas = (float(betas[0]), float(betas[1]))
        if freeze_rgb and rgb_weights is None:
            raise ValueError("freeze_rgb needs rgb_weights: a frozen randomly initialised RGB stream never learns")
        if freeze_rgb and rgb_lr_scale != 1.0:
            raise ValueError(f"rgb_lr_scale={rgb_lr_scale:g} with freeze_rgb: a frozen RGB stream has no learning "
                             f"rate; set one of them")
        if freeze_rgb and norm != "none":
            raise ValueError(f"freeze_rgb needs norm='none': with norm={norm!r} training would still move the "
                             f"frozen RGB stream's BatchNorm statistics")
        if not (isinstance(norm_eval_fraction, int | float) and 0.0 <= norm_eval_fraction <= 1.0):
            raise ValueError(f"norm_eval_fraction must be a number in [0, 1], got {norm_eval_fraction!r}")
        if norm_eval_fraction and norm != "batch":
            raise ValueError(f"norm_eval_fraction={norm_eval_fraction!r} needs norm='batch' (it freezes BatchNorm "
                             f"statistics), got norm={norm!r}")
        rgb_weights = path_str(rgb_weights)  # before save_hyperparameters reads it
        self.save_hyperparameters()

        self.network = RegNetNetwork(
            output_dim(representation), input_size=input_size, width=width, depth_width=depth_width, init=init,
            norm=norm,
        )
        with torch.no_grad():
            # The targets are symmetric around "no decalibration", so start the regression there: with
            # f = 100 the real part's w is ~100, which a zero-bias output needs hundreds of steps to reach.
            identity = encode(torch.eye(4, dtype=torch.float64), representation, max_rotation_deg,
                              max_translation_m, f)
            self.network.fc2.bias.copy_(identity.to(self.network.fc2.bias.dtype))
        if rgb_weights is not None:
            try:
                self.network.load_rgb_weights(rgb_weights)
            except FileNotFoundError as err:
                raise FileNotFoundError(
                    f"rgb_weights: {err} (to load a trained checkpoint use RegNet.load_expert, "
                    f"which does not need this file)"
                ) from None
            except ValueError as err:
                raise ValueError(f"rgb_weights: {err}") from None
        self.network.rgb.requires_grad_(not freeze_rgb)
        self.register_buffer("rgb_mean", torch.zeros(3))
        self.register_buffer("depth_mean", torch.zeros(1))
        self.val_metrics = PoseErrorMetrics()
        self.val_swapped_metrics = PoseErrorMetrics()
        self.test_metrics = PoseErrorMetrics()
        # sample-weighted means over every rank's samples (self.log's sync_dist would average rank means)
        self.losses = nn.ModuleDict({stage: MeanMetric() for stage in ("val", "test")})
        self.val_live = nn.ModuleDict({name: LiveChannels(stream_channels(getattr(self.network, name)))
                                       for name in STREAMS})
        self._live_hooks: list[torch.utils.hooks.RemovableHandle] = []

    # ------------------------------------------------------------------------------------ inference

    def set_normalization(
        self, rgb_mean: Sequence[float] | Tensor, depth_mean: Sequence[float] | float | Tensor
    ) -> None:
        """Store the mean-adjustment statistics: per-channel RGB mean in [0, 1] units, depth mean in 1/m."""
        for name, value, size in (("rgb_mean", rgb_mean, 3), ("depth_mean", depth_mean, 1)):
            t = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
            if t.numel() != size or not torch.isfinite(t).all():
                raise ValueError(f"{name} must be {size} finite number(s), got {value!r}")
            getattr(self, name).copy_(t)

    def forward(self, image: Tensor, depth: Tensor) -> Tensor:
        """image B×3×H×W RGB [0, 1], depth B×1×H×W inverse depth (1/m), not mean-adjusted → B×D raw output."""
        image = image - self.rgb_mean.view(1, 3, 1, 1)
        depth = depth - self.depth_mean.view(1, 1, 1, 1)
        return self.network(image, depth)

    def decode(self, output: Tensor) -> Tensor:
        """Raw network output B×D → decalibration estimates φ̂ B×4×4 float64."""
        hp = self.hparams
        return decode(output.double(), hp.representation, hp.max_rotation_deg, hp.max_translation_m, hp.f)

    def predict_phi(self, image: Tensor, depth: Tensor) -> Tensor:
        """Estimated decalibration φ̂ (B×4×4 float64, LiDAR frame) for image/depth as in :meth:`forward`."""
        return self.decode(self(image, depth))

    def _corrected(self, output: Tensor, T_init: Tensor) -> Tensor:
        # paper Sec. III-C: Ĥ = H_init · φ̂⁻¹
        return T_init.double() @ se3_inverse(self.decode(output))

    # ------------------------------------------------------------------------------------- training

    def _shared_step(self, batch: Mapping[str, Any], stage: str, metrics: PoseErrorMetrics | None) -> Tensor:
        output = self(batch["image"], batch["depth"])
        loss = euclidean_loss(output, batch["target"].to(output.dtype))
        n = output.shape[0]
        if stage == "train":
            # sync_dist: the loss of the global batch under DDP, not rank 0's share
            self.log("train/loss", loss, on_step=True, on_epoch=False, prog_bar=True, sync_dist=True,
                     batch_size=n)
        else:
            self.losses[stage].update(loss.detach(), weight=n)
            self.log(f"{stage}/loss", self.losses[stage], on_epoch=True, prog_bar=True, batch_size=n)
        if metrics is not None:
            metrics.update(self._corrected(output.detach(), batch["T_init"]), batch["T_gt"])
        return loss

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "train", None)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        if "image_swapped" in batch:  # data.val_swap_images: the same depth image, another frame's camera image
            output = self(batch["image_swapped"], batch["depth"])
            self.val_swapped_metrics.update(self._corrected(output, batch["T_init"]), batch["T_gt"])
        return self._shared_step(batch, "val", self.val_metrics)

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        return self._shared_step(batch, "test", self.test_metrics)

    def _log_metrics(self, stage: str, metrics: PoseErrorMetrics) -> dict[str, Tensor]:
        # compute() already reduced the states over DDP ranks, so every rank holds the same values and
        # sync_dist only averages equal numbers (and keeps Lightning's epoch-level DDP warning quiet)
        values = metrics.compute()
        self.log_dict({f"{stage}/{k}": v.float() for k, v in values.items()}, sync_dist=True)
        metrics.reset()
        return values

    def on_validation_epoch_start(self) -> None:
        self._live_hooks = [live.watch(getattr(self.network, name)) for name, live in self.val_live.items()]

    def on_validation_epoch_end(self) -> None:
        for hook in self._live_hooks:
            hook.remove()
        self._live_hooks.clear()
        for name, live in self.val_live.items():
            fraction = live.compute()
            self.log(f"val/{name}_live_channels", fraction, sync_dist=True)
            if fraction == 0:
                rank_zero_warn(
                    f"RegNet ({self.hparams.max_rotation_deg:g}°/{self.hparams.max_translation_m:g} m): the "
                    f"{name} stream's last block is zero in all {live.peak.numel()} channels on every "
                    f"validation image, so the estimate no longer depends on its input and no gradient reaches "
                    f"the stream (dead ReLUs). The usual cause is a learning rate too high for a stream trained "
                    f"from scratch (the accuracy bench's e1 at lr 1e-3: all 96 RGB channels dead by step 2000; "
                    f"at 3e-4, 25-47 % alive at 4000); lower model.lr. An expert warm-started from one whose "
                    f"stream was dead inherits it: a dead ReLU gets no gradient to come back with"
                    + (" or start from model.rgb_weights" if name == "rgb" else "")
                )
            live.reset()
        own = self._log_metrics("val", self.val_metrics)
        if self.val_swapped_metrics.update_count:
            swapped = self._log_metrics("val_swapped", self.val_swapped_metrics)
            # 1.0: the estimate is as good with another frame's image, i.e. the camera is not used
            ratios = {f"val/camera_ratio_{part}": (swapped[key] / own[key]).float()
                      for part, key in (("rotation", "rotation_mae_deg"), ("translation", "translation_mae_m"))}
            self.log_dict(ratios, sync_dist=True)

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test", self.test_metrics)

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        """Dict on CPU: ``output`` B×D raw, ``phi_hat`` B×4×4 float64, and when the batch has them
        ``T_hat`` = T_init · φ̂⁻¹ (B×4×4 float64), the sample's true ``phi`` and ``T_gt`` and ``frame_id``."""
        output = self(batch["image"], batch["depth"])
        result: dict[str, Any] = {"output": output.cpu(), "phi_hat": self.decode(output).cpu()}
        if "T_init" in batch:
            result["T_hat"] = self._corrected(output, batch["T_init"]).cpu()
        for key in ("phi", "T_gt"):
            if key in batch:
                result[key] = batch[key].double().cpu()
        if "frame_id" in batch:
            result["frame_id"] = list(batch["frame_id"])
        return result

    def configure_optimizers(self) -> torch.optim.Optimizer:
        hp = self.hparams
        trained = [p for p in self.parameters() if p.requires_grad]  # freeze_rgb leaves the RGB stream out
        scale = hp.get("rgb_lr_scale", 1.0)
        if scale != 1.0:
            # one group otherwise: the optimizer state of a last.ckpt written before this option still loads
            rgb = {id(p) for p in self.network.rgb.parameters()}
            trained = [{"params": [p for p in trained if id(p) not in rgb]},
                       {"params": list(self.network.rgb.parameters()), "lr": hp.lr * scale}]
        return torch.optim.Adam(trained, lr=hp.lr, betas=tuple(hp.betas), eps=hp.eps)

    def on_train_start(self) -> None:
        # a resume restores the optimizer of the checkpoint, lr included: a resume given another lr (or betas,
        # eps, rgb_lr_scale) trained on at the old one while MLflow recorded the new
        hp = self.hparams
        optimizer = self.optimizers(use_pl_optimizer=False)
        lrs = [hp.lr, hp.lr * hp.get("rgb_lr_scale", 1.0)]
        for group, lr in zip(optimizer.param_groups, lrs, strict=False):
            group.update(lr=lr, betas=tuple(hp.betas), eps=hp.eps)
        fraction = self.hparams.get("norm_eval_fraction", 0.0)
        if fraction and self.trainer.max_steps < 1:
            raise ValueError("model.norm_eval_fraction is a fraction of trainer.max_steps; set trainer.max_steps")
        if self.hparams.norm == "batch" and not fraction:
            rank_zero_warn("model.norm='batch' with model.norm_eval_fraction=0: the expert only ever sees batch "
                           "statistics in training and the running ones at inference, which left the bench's "
                           "experts biased (x +14 cm at ±0.5 m); conf/norm_eval.yaml sets 0.2")

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # Lightning puts the whole module back in train mode after every validation, so this runs per batch
        fraction = self.hparams.get("norm_eval_fraction", 0.0)
        if fraction and self.global_step >= round(self.trainer.max_steps * (1.0 - fraction)):
            for m in self.network.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()

    def setup(self, stage: str) -> None:
        """Refuse a DataModule whose targets this network would read wrongly: LightningCLI links the two, a Trainer
        given both in Python did not (a 2°/0.2 m DataModule trained a 20°/1.5 m network, translations read 7.5× too
        large, and every metric was wrong without a word)."""
        datamodule = getattr(self.trainer, "datamodule", None)
        theirs = getattr(datamodule, "hparams", None)
        if theirs is None:
            return
        keys = ["representation", "max_rotation_deg", "max_translation_m"]
        if self.hparams.representation != "euler_range":  # which never uses f
            keys.append("f")
        differ = [f"{k}: model {self.hparams[k]!r}, data {theirs[k]!r}" for k in keys
                  if k in theirs and theirs[k] != self.hparams[k]]
        size = getattr(datamodule, "input_size", None)
        if size is not None and tuple(size) != tuple(self.hparams.input_size):
            differ.append(f"input_size: model {tuple(self.hparams.input_size)}, data {tuple(size)}")
        if differ:
            raise ValueError(f"RegNet and {type(datamodule).__name__} disagree on {'; '.join(differ)}: give both the "
                             "same (the regnet CLI links them)")

    def on_fit_start(self) -> None:
        """Adopt the DataModule's training statistics (``normalization``) when it provides them."""
        datamodule = getattr(self.trainer, "datamodule", None)
        norm = getattr(datamodule, "normalization", None)
        if norm is None:
            return
        if not isinstance(norm, Mapping) or not {"rgb_mean", "depth_mean"} <= set(norm):
            raise ValueError(
                f"datamodule.normalization must be a mapping with 'rgb_mean' and 'depth_mean', got {norm!r}"
            )
        self.set_normalization(norm["rgb_mean"], norm["depth_mean"])

    # ---------------------------------------------------------------------------------- checkpoints

    @classmethod
    def load_expert(cls, path: str | os.PathLike[str], map_location: Any = "cpu") -> RegNet:
        """Load a trained expert checkpoint (hyperparameters, weights, normalisation) in eval mode.

        Reads tensors and plain values only (``torch.load(weights_only=True)``), so loading a checkpoint
        runs no code from it. The NiN ImageNet file named by ``rgb_weights`` is not needed (the trained
        weights are in the checkpoint); its name stays in ``hparams`` for provenance.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"expert checkpoint not found: {path}")
        if kind := exported_program_kind(path):  # before torch.load, which hands a TorchScript file to jit.load
            raise ValueError(f"{path}: a {kind} program (regnet export), not a training checkpoint; give the .ckpt "
                             "it was exported from (its .json names it as 'source')")
        try:
            checkpoint = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # unpickling raises many types for a foreign or corrupt file
            raise ValueError(f"{path}: cannot read as a checkpoint ({type(err).__name__}: "
                             f"{describe_load_error(err)})") from err
        if not isinstance(checkpoint, Mapping) or not {"hyper_parameters", "state_dict"} <= set(checkpoint):
            raise ValueError(f"{path}: not a RegNet checkpoint (needs 'hyper_parameters' and 'state_dict')")
        saved = dict(checkpoint["hyper_parameters"])
        # keep only constructor arguments (LightningCLI adds e.g. '_instantiator')
        names = inspect.signature(cls.__init__).parameters
        # the weights come from the checkpoint: neither the rgb_weights file nor freezing applies to loading
        provenance = ("rgb_weights", "freeze_rgb")
        try:
            model = cls(**{k: v for k, v in saved.items() if k in names and k not in provenance})
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: bad hyperparameters in the checkpoint ({err})") from None
        try:
            model.load_state_dict(checkpoint["state_dict"])
        except RuntimeError as err:
            # torch lists every missing or mis-shaped tensor: the first lines say enough
            detail = " ".join(str(err).split("\n", 3)[1:3]).strip()
            raise ValueError(f"{path}: its weights do not fit the network its hyperparameters describe ({detail})"
                             ) from None
        for key in provenance:
            model.hparams[key] = saved.get(key, model.hparams[key])
        return model.eval()
