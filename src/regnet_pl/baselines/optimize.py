"""What the classical baselines share: candidate calibrations, image look-ups at projected points, the search.

Candidates. A candidate calibration is ``T = T_init · S(δ)`` with ``S = params_to_se3`` and
``δ = [roll, pitch, yaw (rad), x, y, z (m)]`` in the LiDAR frame, the frame of a decalibration φ
(``H_init = H_gt · φ``): the search's answer ``δ̂`` is ``φ̂⁻¹``, and ``T_hat = T_init · S(δ̂)`` is the
project's ``Ĥ = H_init · φ̂⁻¹``. Every objective is a batched function of ``C×4×4`` candidates.

Search (:func:`maximize`): Levinson & Thrun's grid search (RSS 2013), then a local polish:

1. Grid search: score the 3^6 = 729 combinations of ``{-s, 0, +s}`` on each of the six parameters around
   the current δ, move to the best one if it beats the current score, else halve the steps ``s``; stop once
   the steps are below ``min_*_step``. All 728 neighbours are scored as one batch.
2. Fine: Nelder–Mead (or Powell) from there (scipy.optimize), in units of the grid's final (halved) steps,
   which polishes the estimate below the grid's resolution; stops at 2 % of a unit and a relative score
   change of 1e-6, or after ``fine_max_evals`` evaluations.

Deterministic: no random numbers; ties keep the current δ (the grid) or the first best candidate.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import torch
import torch.nn.functional as F
from torch import Tensor

from regnet_pl.geometry import check_rigid, params_to_se3
from regnet_pl.projection import project_points

__all__ = ["CHUNK", "DEFAULT_SEARCH", "FINE_METHODS", "REFINE_SEARCH", "BaselineResult", "FrameStack",
           "SearchConfig", "as_transform", "candidates", "in_view", "maximize", "pad"]

FINE_METHODS = ("nelder-mead", "powell")
# Candidates × points scored per batch: small enough for the temporaries to stay in cache (~1 MB each),
# which makes a batch ~1.5× faster than 16× larger ones
CHUNK = 1 << 18


@dataclass(frozen=True)
class SearchConfig:
    """How far and how finely :func:`maximize` searches around ``T_init``.

    rotation_step_deg / translation_step_m: the grid's first step on each rotation (degrees) and translation
    (metres) parameter; the grid can walk any distance but takes one step per iteration, so these set its
    reach per iteration and should be about half the expected error.
    min_rotation_step_deg / min_translation_step_m: the grid stops when its steps fall below both.
    max_grid_iterations: bound on the grid's iterations (moves and halvings), 729 evaluations each.
    fine: "nelder-mead", "powell" or None (grid only); fine_max_evals bounds its evaluations.
    """

    rotation_step_deg: float = 1.0
    translation_step_m: float = 0.1
    min_rotation_step_deg: float = 0.125
    min_translation_step_m: float = 0.0125
    max_grid_iterations: int = 30
    fine: str | None = "nelder-mead"
    fine_max_evals: int = 400

    def __post_init__(self) -> None:
        for name in ("rotation_step_deg", "translation_step_m", "min_rotation_step_deg",
                     "min_translation_step_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.min_rotation_step_deg > self.rotation_step_deg or (
                self.min_translation_step_m > self.translation_step_m):
            raise ValueError("min_rotation_step_deg / min_translation_step_m must not exceed the first steps")
        if not (isinstance(self.max_grid_iterations, int) and self.max_grid_iterations >= 0):
            raise ValueError(f"max_grid_iterations must be an int >= 0, got {self.max_grid_iterations!r}")
        if self.fine is not None and self.fine not in FINE_METHODS:
            raise ValueError(f"fine must be one of {FINE_METHODS} or None, got {self.fine!r}")
        if not (isinstance(self.fine_max_evals, int) and self.fine_max_evals >= 1):
            raise ValueError(f"fine_max_evals must be an int >= 1, got {self.fine_max_evals!r}")

    def steps(self) -> np.ndarray:
        """The grid's first steps as a 6-vector [rad ×3, m ×3]."""
        return np.array([math.radians(self.rotation_step_deg)] * 3 + [self.translation_step_m] * 3)

    def min_steps(self) -> np.ndarray:
        return np.array([math.radians(self.min_rotation_step_deg)] * 3 + [self.min_translation_step_m] * 3)


# From an initial error of up to ±2° / ±0.2 m per axis (the range the methods are meant for).
DEFAULT_SEARCH = SearchConfig()
# Polishing an estimate that is already within about ±0.5° / ±5 cm (after the learned cascade).
REFINE_SEARCH = SearchConfig(rotation_step_deg=0.25, translation_step_m=0.025, min_rotation_step_deg=0.0625,
                             min_translation_step_m=0.00625)


@dataclass(frozen=True)
class BaselineResult:
    """The outcome of one baseline estimate.

    T_hat: 4×4 float64, the estimated LiDAR → camera transform (metres), ``T_init · S(delta)``.
    delta: the 6 parameters [roll, pitch, yaw (rad), x, y, z (m)] found, i.e. ``φ̂⁻¹`` in the LiDAR frame.
    score / score_init: the objective at T_hat and at T_init (higher is better; same units).
    n_evals: objective evaluations (one per candidate calibration). seconds: wall-clock time of the search.
    """

    T_hat: np.ndarray
    delta: np.ndarray
    score: float
    score_init: float
    n_evals: int
    seconds: float


def as_transform(T: Tensor | np.ndarray, name: str = "T_init") -> Tensor:
    """A 4×4 rigid transform as a float64 CPU tensor; ValueError naming ``name`` otherwise."""
    if isinstance(T, np.ndarray):
        T = torch.from_numpy(T)
    if not isinstance(T, Tensor) or T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4×4 transform, got {getattr(T, 'shape', type(T).__name__)}")
    return check_rigid(T.detach().cpu().double(), name)


def candidates(T_init: Tensor, delta: np.ndarray | Tensor) -> Tensor:
    """C×4×4 float64 candidate calibrations ``T_init · S(δ)`` for C×6 parameters δ."""
    delta = torch.as_tensor(delta, dtype=torch.float64)
    return T_init.to(torch.float64) @ params_to_se3(delta)


def in_view(points: np.ndarray, K: np.ndarray, T: Tensor, image_size: tuple[int, int], margin_px: float,
            min_depth: float) -> np.ndarray:
    """Boolean mask of the points (N×3+, LiDAR frame) that project within ``margin_px`` of the image under T.

    Used once per estimate to drop the points no candidate near T can bring into view.
    """
    uv, z = project_points(torch.from_numpy(np.ascontiguousarray(points[:, :3], np.float64)),
                           torch.from_numpy(K), T)
    H, W = image_size
    u, v = uv[:, 0].numpy(), uv[:, 1].numpy()
    return ((z.numpy() > min_depth) & (u >= -margin_px) & (u <= W - 1 + margin_px)
            & (v >= -margin_px) & (v <= H - 1 + margin_px))


@dataclass(frozen=True)
class FrameStack:
    """The frames of one estimate, stacked so that every candidate is scored in one batched pass.

    images: F×1×H×W float32 (one image per frame, all of one size); points_h: F×4×N float32 homogeneous
    LiDAR points (metres), zero-padded: a zero column never lands in the image; K: F×3×3 float64 (pixels).
    """

    images: Tensor
    points_h: Tensor
    K: Tensor

    @classmethod
    def build(cls, images: Sequence[np.ndarray], points: Sequence[np.ndarray], K: Sequence[np.ndarray],
              frame_ids: Sequence[str], device: torch.device | str = "cpu") -> FrameStack:
        """From per-frame H×W float images, M_f×3 points (LiDAR frame, metres) and 3×3 K, on ``device``."""
        sizes = {im.shape for im in images}
        if len(sizes) != 1:
            raise ValueError(f"frames {', '.join(frame_ids)}: images of different sizes {sorted(sizes)}; "
                             f"estimate one rig (one image size) at a time")
        N = max(len(p) for p in points)
        points_h = np.zeros((len(points), 4, N), np.float32)
        for f, p in enumerate(points):
            points_h[f, :3, :len(p)] = p[:, :3].T
            points_h[f, 3, :len(p)] = 1
        return cls(torch.from_numpy(np.stack(images).astype(np.float32, copy=False))[:, None].to(device),
                   torch.from_numpy(points_h).to(device),
                   torch.from_numpy(np.stack(K).astype(np.float64)).to(device))

    @property
    def n_points(self) -> int:
        """Point slots per candidate (padding included): the cost of one evaluation."""
        return self.points_h.shape[0] * self.points_h.shape[2]

    def grid(self, T: Tensor, min_depth: float) -> Tensor:
        """F×C×2×N positions of the points under C×4×4 candidates (LiDAR → camera, any device), in
        ``grid_sample``'s coordinates.

        ``(-1, -1)`` and ``(1, 1)`` are the centres of the top-left and bottom-right pixels (pixel centres at
        integer coordinates, as in :mod:`regnet_pl.projection`): a point is in the image where both
        coordinates are within [-1, 1]. Points closer than ``min_depth`` (metres), behind the camera or
        padding are put at 4, outside. One F×3C×4 by F×4×N product and a division, contiguous in N.
        """
        H, W = self.images.shape[-2:]
        S = self.K.new_tensor([[2 / (W - 1), 0, -1], [0, 2 / (H - 1), -1], [0, 0, 1]])
        A = (S @ self.K[:, None] @ T[None, :, :3].to(self.K)).to(self.points_h.dtype)  # F×C×3×4
        F_, C = A.shape[:2]
        rows = torch.bmm(A.reshape(F_, 3 * C, 4), self.points_h).view(F_, C, 3, -1)
        grid = rows[:, :, :2] / rows[:, :, 2:]
        return grid.masked_fill_((rows[:, :, 2] <= min_depth)[:, :, None], 4.0)

    def sample(self, grid: Tensor) -> Tensor:
        """F×C×N bilinear samples of each frame's image at :meth:`grid` positions; 0 outside the image.

        Bilinear, so every objective built on it is continuous in the pose, which the fine optimiser needs.
        """
        return F.grid_sample(self.images, grid.transpose(2, 3), mode="bilinear", padding_mode="zeros",
                             align_corners=True)[:, 0]


def pad(values: Sequence[np.ndarray], dtype: np.dtype, device: torch.device | str = "cpu") -> Tensor:
    """F×N tensor of per-point values (one 1-D array per frame), zero-padded like FrameStack.points_h."""
    out = np.zeros((len(values), max(len(v) for v in values)), dtype)
    for f, v in enumerate(values):
        out[f, :len(v)] = v
    return torch.from_numpy(out).to(device)


_GRID = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=6)))
_NEIGHBOURS = _GRID[np.any(_GRID != 0, axis=1)]  # the 728 neighbours, centre left out


def maximize(objective: Callable[[Tensor], Tensor], T_init: Tensor | np.ndarray,
             search: SearchConfig = DEFAULT_SEARCH) -> BaselineResult:
    """Maximise a batched objective of candidate calibrations around ``T_init`` (see the module docstring).

    objective: C×4×4 float64 CPU candidates → C scores (higher is better, any device); it must be
    deterministic.
    """
    t0 = time.perf_counter()
    T0 = as_transform(T_init)
    n_evals = 0

    def score(delta: np.ndarray) -> np.ndarray:
        nonlocal n_evals
        n_evals += len(delta)
        return objective(candidates(T0, delta)).detach().cpu().double().numpy()

    x = np.zeros(6)
    f_init = f = float(score(x[None])[0])
    steps, min_steps = search.steps(), search.min_steps()
    for _ in range(search.max_grid_iterations):
        if np.all(steps < min_steps):
            break
        values = score(x + _NEIGHBOURS * steps)
        best = int(np.argmax(values))
        if values[best] > f:
            x, f = x + _NEIGHBOURS[best] * steps, float(values[best])
        else:
            steps = steps / 2
    if search.fine is not None:
        # In units of the grid's final steps, so the simplex / line searches start at its resolution
        def negative(z: np.ndarray) -> float:
            return -float(score((x + z * steps)[None])[0])

        options = {"maxfev": search.fine_max_evals, "xatol": 0.02, "fatol": 1e-6 * abs(f)}
        if search.fine == "powell":
            options = {"maxfev": search.fine_max_evals, "xtol": 0.02, "ftol": 1e-6}
        else:
            options["initial_simplex"] = np.vstack([np.zeros(6), np.eye(6)])
        res = scipy.optimize.minimize(negative, np.zeros(6), method=search.fine, options=options)
        if -res.fun > f:
            x, f = x + res.x * steps, float(-res.fun)
    T_hat = candidates(T0, x[None])[0].numpy()
    return BaselineResult(T_hat=T_hat, delta=x, score=f, score_init=f_init, n_evals=n_evals,
                          seconds=time.perf_counter() - t0)
