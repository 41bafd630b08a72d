"""Calibration error metrics on decoded transforms, accumulated over batches (torchmetrics).

:class:`PoseErrorMetrics` averages :func:`regnet_pl.geometry.pose_error` over every item it has seen.
``compute()`` returns (units in the names; per-axis values are absolute errors, so their means are MAEs):

* ``roll_deg``, ``pitch_deg``, ``yaw_deg``: absolute Euler angles of the residual, degrees;
* ``x_m``, ``y_m``, ``z_m``: absolute translation of the residual, metres;
* ``angle_deg``: geodesic rotation angle of the residual, degrees;
* ``translation_m``: norm of the residual's translation, metres;
* ``rotation_mae_deg``: mean of roll/pitch/yaw MAE; ``translation_mae_m``: mean of x/y/z MAE.

The residual is ``inverse(T_gt) @ T_est`` in the LiDAR frame (see :mod:`regnet_pl.geometry`). States are
float64 sums and a count reduced with ``sum``, so DDP ranks combine exactly.

:class:`LiveChannels` is a health check of a ReLU feature map rather than an error: the fraction of its
channels that are positive somewhere in the data seen (0 = the layer is dead and passes no gradient).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.utils.hooks import RemovableHandle
from torchmetrics import Metric

from regnet_pl.geometry import pose_error

COMPONENTS = ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m", "angle_deg", "translation_m")
METRIC_NAMES = (*COMPONENTS, "rotation_mae_deg", "translation_mae_m")


class PoseErrorMetrics(Metric):
    """Mean pose errors of estimated vs ground-truth ``T_cam_velo`` (B×4×4) over all updates."""

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for name in COMPONENTS:
            self.add_state(f"sum_{name}", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, T_est: Tensor, T_gt: Tensor) -> None:
        """Add a batch: ``T_est`` and ``T_gt`` are B×4×4 rigid transforms (same shape)."""
        if T_est.shape != T_gt.shape or T_est.shape[-2:] != (4, 4):
            raise ValueError(
                f"T_est and T_gt must both be B×4×4, got {tuple(T_est.shape)} and {tuple(T_gt.shape)}"
            )
        errors = pose_error(T_est.double(), T_gt.double())
        for name in COMPONENTS:
            state = f"sum_{name}"
            setattr(self, state, getattr(self, state) + errors[name].sum())
        self.count = self.count + errors["angle_deg"].numel()

    def compute(self) -> dict[str, Tensor]:
        """Means per component plus ``rotation_mae_deg`` / ``translation_mae_m`` (NaN before any update)."""
        means = {name: getattr(self, f"sum_{name}") / self.count for name in COMPONENTS}
        means["rotation_mae_deg"] = (means["roll_deg"] + means["pitch_deg"] + means["yaw_deg"]) / 3.0
        means["translation_mae_m"] = (means["x_m"] + means["y_m"] + means["z_m"]) / 3.0
        return means


class LiveChannels(Metric):
    """Fraction of the C channels of B×C×H×W ReLU features that were > 0 at least once over all updates.

    A channel that is zero on every input gets no gradient through its ReLU and stays dead; when all are,
    nothing after the layer depends on that layer's input. The per-channel peaks reduce with ``max``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, channels: int, **kwargs) -> None:
        super().__init__(**kwargs)
        if channels < 1:
            raise ValueError(f"channels must be >= 1, got {channels}")
        self.add_state("peak", default=torch.zeros(channels), dist_reduce_fx="max")

    def update(self, features: Tensor) -> None:
        if features.ndim != 4 or features.shape[1] != self.peak.numel():
            raise ValueError(f"features: expected B×{self.peak.numel()}×H×W, got {tuple(features.shape)}")
        self.peak = torch.maximum(self.peak, features.detach().amax(dim=(0, 2, 3)).to(self.peak.dtype))

    def compute(self) -> Tensor:
        return (self.peak > 0).float().mean()

    def watch(self, layer: nn.Module) -> RemovableHandle:
        """Update with ``layer``'s output on each of its forward passes, until the returned handle's ``remove()``."""
        return layer.register_forward_hook(lambda _module, _inputs, output: self.update(output))
