"""Temporal filtering of per-frame calibration estimates over a sequence (paper Sec. III-C, IV-D).

Over one sequence the true calibration and the decalibration are fixed, but the per-frame estimates
Ĥ_i scatter (missing structure, dynamic objects, a bad frame). Filters combine them on SE(3), always
relative to one common reference ``T_ref`` — the initial calibration H_init of the sequence:

1. each estimate becomes an estimated decalibration ``φ̂_i = inverse(Ĥ_i) · T_ref`` (LiDAR frame, small:
   within the decalibration range, far from the ±90° pitch where Euler angles break down; Ĥ_i itself,
   a camera-from-LiDAR rotation near 90°, would not do);
2. the φ̂_i are reduced to one φ̄ by

   * ``"median"`` — the per-parameter median of (roll, pitch, yaw, x, y, z) of the φ̂_i, the paper's best
     (offline) filter; robust: up to half the frames can be outliers;
   * ``"mean"`` — a rotation-aware mean: the chordal L2 mean rotation (the rotation nearest the sum of
     the rotation matrices, ``roma.special_procrustes``) with the arithmetic mean translation;

3. the filtered calibration is ``T_ref · φ̄⁻¹`` (a single estimate comes back unchanged).

Online (the paper's moving average / sliding window): :func:`sliding_filter` over a whole sequence, or
:class:`OnlineFilter` frame by frame, combine the last ``window`` finite estimates with either reduction. A
non-finite estimate (a broken network) is left out of the window, so that one bad frame does not turn the next
``window`` outputs into NaN; before any finite estimate the output is NaN.
"""

from __future__ import annotations

import numbers
from collections import deque

import roma
import torch
from torch import Tensor

from regnet_pl.geometry import params_to_se3, se3_from_Rt, se3_inverse, se3_to_params

__all__ = ["METHODS", "OnlineFilter", "estimated_decalibrations", "filter_estimates", "mean_se3",
           "median_se3", "sliding_filter"]

METHODS = ("median", "mean")


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"filter method must be one of {METHODS}, got {method!r}")
    return method


def median_se3(T: Tensor) -> Tensor:
    """Per-parameter median of ``...×F×4×4`` transforms (Euler angles + translation) → ``...×4×4``.

    Valid for transforms within ±90° of pitch and away from ±180° of roll or yaw, where an angle wraps (use
    it on decalibrations, not on raw T_cam_velo: yaws 178.5°, 179.5°, 180.5° give a median 1° off). For an even
    F the two middle values are averaged, which across the wrap is meaningless (178.5° and 180.5° give −0.5°).
    """
    params = se3_to_params(T.double())
    return params_to_se3(torch.quantile(params, 0.5, dim=-2))


def mean_se3(T: Tensor) -> Tensor:
    """Chordal mean rotation and mean translation of ``...×F×4×4`` transforms → ``...×4×4``."""
    T = T.double()
    R = roma.special_procrustes(T[..., :3, :3].sum(dim=-3))
    return se3_from_Rt(R, T[..., :3, 3].mean(dim=-2))


def estimated_decalibrations(T_hat: Tensor, T_ref: Tensor) -> Tensor:
    """``φ̂_i = inverse(Ĥ_i) · T_ref`` for estimates ``...×F×4×4`` and references ``...×4×4``."""
    return se3_inverse(T_hat.double()) @ T_ref.double().unsqueeze(-3)


def filter_estimates(T_hat: Tensor, T_ref: Tensor, method: str = "median") -> Tensor:
    """One calibration (``...×4×4``) from a sequence's estimates Ĥ_i (``...×F×4×4``).

    ``T_ref`` (``...×4×4``) is the sequence's common initial calibration (see the module docstring).
    """
    reduce = {"median": median_se3, "mean": mean_se3}[_check_method(method)]
    T_hat, T_ref = torch.as_tensor(T_hat, dtype=torch.float64), torch.as_tensor(T_ref, dtype=torch.float64)
    if T_hat.shape[-2:] != (4, 4) or T_hat.ndim < 3 or T_hat.shape[-3] == 0:
        raise ValueError(f"T_hat: expected ...×F×4×4 with F >= 1, got {tuple(T_hat.shape)}")
    if T_ref.shape != T_hat.shape[:-3] + (4, 4):
        raise ValueError(f"T_ref: expected {tuple(T_hat.shape[:-3]) + (4, 4)}, got {tuple(T_ref.shape)}")
    phi = reduce(estimated_decalibrations(T_hat, T_ref))
    return T_ref.double() @ se3_inverse(phi)


class OnlineFilter:
    """Sliding-window filter for a stream of estimates: the filtered calibration after every frame.

    ``window`` frames (a moving average with ``method="mean"``, a sliding median with ``"median"``);
    ``T_ref`` is the initial calibration the stream started from (4×4).
    """

    def __init__(self, T_ref: Tensor, window: int, method: str = "mean") -> None:
        if not isinstance(window, numbers.Integral) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window must be a positive number of frames, got {window!r}")
        self.method = _check_method(method)
        self.T_ref = torch.as_tensor(T_ref, dtype=torch.float64)
        window = int(window)
        self.window = window
        self._phis: deque[Tensor] = deque(maxlen=window)

    def reset(self) -> None:
        """Forget the frames seen so far (e.g. after the calibration was corrected)."""
        self._phis.clear()

    def __len__(self) -> int:
        """The number of estimates in the window now (finite ones only)."""
        return len(self._phis)

    def update(self, T_hat: Tensor) -> Tensor:
        """Add estimates (4×4 or B×4×4, in stream order) → filtered calibrations after each, same shape.

        A non-finite estimate is left out; its output is the filter of the window without it (NaN while the
        window is empty)."""
        single = T_hat.ndim == 2
        out = []
        reduce = {"median": median_se3, "mean": mean_se3}[self.method]
        current = torch.full((4, 4), float("nan"), dtype=torch.float64) if not self._phis else None
        for phi in estimated_decalibrations(T_hat.reshape(-1, 4, 4), self.T_ref):
            if bool(torch.isfinite(phi).all()):
                self._phis.append(phi)
                current = None
            if current is None:
                current = self.T_ref @ se3_inverse(reduce(torch.stack(tuple(self._phis))))
            out.append(current)
        result = torch.stack(out) if out else T_hat.new_empty((0, 4, 4), dtype=torch.float64)
        return result[0] if single else result


def sliding_filter(T_hat: Tensor, T_ref: Tensor, window: int, method: str = "mean") -> Tensor:
    """Causal sliding-window filter over a sequence: output i combines the last ``window`` finite estimates up
    to frame i (frames ``max(0, i-window+1) … i`` when all are finite; a non-finite one is skipped, not counted).

    T_hat: F×4×4 estimates in time order; T_ref: 4×4 initial calibration. Returns F×4×4.
    """
    return OnlineFilter(T_ref, window, method).update(T_hat.reshape(-1, 4, 4))
