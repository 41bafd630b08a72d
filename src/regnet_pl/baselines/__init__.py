"""Classical targetless calibration baselines, in the same harness as the learned cascade.

* ``"edge"`` — :mod:`.edge`: Levinson & Thrun's edge alignment (RSS 2013).
* ``"mi"`` — :mod:`.mi`: Pandey et al.'s mutual information of reflectance and intensity (JFR 2015).

Both take frames of one rig and an initial ``T_init`` (4×4, LiDAR → camera, metres), never the frames'
own ``T_cam_velo``, and search six degrees of freedom around it (:mod:`.optimize`). Typical use::

    prepared = baselines.prepare("edge", frames)          # per-frame work, once
    result = baselines.estimate("edge", prepared, T_init)  # all frames jointly → one calibration
    T_hat = baselines.estimate_per_frame("edge", prepared, T_init_per_frame)  # B×4×4, one per frame

Over whole test sequences in windows of frames, as ``regnet evaluate --method edge|mi`` and
``--refine edge`` run them: :mod:`.protocol` (not imported here).
"""

from __future__ import annotations

from collections.abc import Sequence
from types import ModuleType

import numpy as np
import torch
from torch import Tensor

from regnet_pl.baselines import edge, mi
from regnet_pl.baselines.optimize import DEFAULT_SEARCH, REFINE_SEARCH, BaselineResult, SearchConfig
from regnet_pl.data.frame import Frame

__all__ = ["DEFAULT_SEARCH", "METHODS", "REFINE_SEARCH", "BaselineResult", "SearchConfig", "estimate",
           "estimate_per_frame", "prepare"]

METHODS: dict[str, ModuleType] = {"edge": edge, "mi": mi}


def _method(name: str) -> ModuleType:
    if name not in METHODS:
        raise ValueError(f"unknown baseline method {name!r}; expected one of {sorted(METHODS)}")
    return METHODS[name]


def prepare(method: str, frames: Sequence[Frame], **options: object) -> list:
    """The method's per-frame precomputation (``edge.prepare`` / ``mi.prepare``), one entry per frame."""
    return _method(method).prepare(frames, **options)


def estimate(method: str, frames: Sequence, T_init: Tensor | np.ndarray, search: SearchConfig | None = None,
             **options: object) -> BaselineResult:
    """One calibration of all ``frames`` jointly (Frames or their :func:`prepare` entries) from ``T_init``.

    search: None for the method's own default (``edge.SEARCH``, ``mi.SEARCH``).
    """
    module = _method(method)
    return module.estimate(frames, T_init, module.SEARCH if search is None else search, **options)


def estimate_per_frame(method: str, frames: Sequence, T_init: Tensor | np.ndarray,
                       search: SearchConfig | None = None,
                       **options: object) -> tuple[Tensor, list[BaselineResult]]:
    """Each frame calibrated on its own from its own initial transform.

    frames: B Frames or :func:`prepare` entries; T_init: B×4×4 (LiDAR → camera, metres).
    Returns (B×4×4 float64 estimates, the B results).
    """
    T = torch.as_tensor(T_init, dtype=torch.float64)
    if T.shape != (len(frames), 4, 4):
        raise ValueError(f"T_init: expected shape ({len(frames)}, 4, 4) for {len(frames)} frames, "
                         f"got {tuple(T.shape)}")
    results = [estimate(method, [f], T[i], search, **options) for i, f in enumerate(frames)]
    return torch.from_numpy(np.stack([r.T_hat for r in results])), results
