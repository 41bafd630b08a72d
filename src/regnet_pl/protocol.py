"""The paper's evaluation protocol (Sec. IV-D) on a cascade: every decalibration for one pass over the frames.

Decalibration φ_p (row p of a perturbation CSV) is fixed for one pass over the test sequence(s)
(``H_init = H_gt · φ_p`` for every frame), then the next row; N passes (100 in the paper). Frames are
loaded once, in batches, and every pass runs on the batch already in memory (:func:`run_protocol`).
:func:`summarize` turns a :class:`ProtocolRun` into per-stage errors on the residual
``inverse(H_gt) · Ĥ``: single-shot, and filtered over each sequence (:func:`filtered_estimates`).
:mod:`regnet_pl.evaluation` runs it for ``regnet evaluate``; :mod:`regnet_pl.report` prints and logs it.
"""

from __future__ import annotations

import inspect
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from regnet_pl.cascade import Cascade
from regnet_pl.data.datamodule import CalibrationDataModule, resolve_drives
from regnet_pl.data.files import did_you_mean, load_yaml, not_found
from regnet_pl.data.frame import DataError, FrameSource
from regnet_pl.data.rig import ground_truth_warnings, open_source
from regnet_pl.data.splits import load_split_folders
from regnet_pl.exits import program
from regnet_pl.filtering import filter_estimates
from regnet_pl.geometry import pose_error, se3_inverse, se3_to_params
from regnet_pl.metrics import COMPONENTS

__all__ = ["AXES", "SUCCESS", "ProtocolRun", "data_config_files", "error_stats", "falls_stage_by_stage",
           "filtered_estimates", "open_sequences", "run_protocol", "signed_errors", "summarize"]

# (name, max geodesic angle in degrees, max translation error norm in metres): both must hold
SUCCESS = (("success_1deg_2.5cm", 1.0, 0.025), ("success_2deg_5cm", 2.0, 0.05))
# the per-axis error components, in the order of signed_errors' columns
AXES = COMPONENTS[:6]


# ------------------------------------------------------------------------------------------ the data


def _data_list(data: Sequence[str | os.PathLike] | str | os.PathLike) -> list[str]:
    # a str is a sequence too: one folder was read as its characters ("25 of the 26 folders are missing: w, o, …")
    return [os.fspath(d) for d in ([data] if isinstance(data, str | os.PathLike) else data)]


def data_config_files(data: Sequence[str | os.PathLike] | str | os.PathLike) -> list[Path]:
    """The files :func:`open_sequences` reads to find the drives: a data config ``data`` and its ``data.split``
    file ([] for folders), inputs that no result may replace. Call it after :func:`open_sequences` checked them."""
    data = _data_list(data)
    if len(data) != 1 or not data[0].endswith((".yaml", ".yml")):
        return []
    split = (load_yaml(Path(data[0]))["data"] or {}).get("split")
    return [Path(data[0]), *([Path(split)] if isinstance(split, str) else [])]


def open_sequences(data: Sequence[str | os.PathLike] | str | os.PathLike,
                   crop: tuple[int, int] | None) -> list[FrameSource]:
    """Test sequences from drive / sequence / own-rig folders (glob patterns allowed) or one data config.

    A data config is a LightningCLI YAML file (e.g. ``conf/synthetic.yaml``) whose ``data.root`` with
    ``data.test`` (or the test part of ``data.split``) names the test drives. Frames are cropped to ``crop``.
    ``data``: one folder or config, or a list of them (str or Path).
    """
    data = _data_list(data)
    if len(data) == 1 and data[0].endswith((".yaml", ".yml")):
        path = Path(data[0])
        if not path.is_file():
            raise DataError(not_found(path, "data config"))
        config = load_yaml(path) or {}
        section = config.get("data") if isinstance(config, dict) else None
        if not isinstance(section, dict):
            raise DataError(f"{path}: a data config needs a 'data' mapping (root, test or split)")
        # LightningCLI type-checks these when it trains; read here as plain YAML, they are checked by hand
        known = list(inspect.signature(CalibrationDataModule).parameters)
        unknown = sorted(set(section) - set(known))
        if unknown:
            hints = ", ".join(f"{k!r}" + did_you_mean(k, known) for k in unknown)
            raise DataError(f"{path}: data takes no {hints}")
        root, entries, split = section.get("root", "."), section.get("test") or [], section.get("split")
        if not isinstance(root, str):
            raise DataError(f"{path}: data.root must be one folder, got {root!r}")
        if not isinstance(entries, list) or not all(isinstance(e, str) for e in entries):
            raise DataError(f"{path}: data.test must be a list of folders, got {entries!r}")
        if split is not None and not isinstance(split, str):
            raise DataError(f"{path}: data.split must be a split file, got {split!r}")
        if not entries and split:
            entries = load_split_folders(split).get("test", [])
        if not entries:
            raise DataError(f"{path}: data.test (or data.split's test part) names no drives")
        folders = resolve_drives(root, entries, f"{path} data.test")
    else:
        folders = resolve_drives(".", data, "--data")
    sources = [open_source(folder, crop=crop) for folder in folders]
    said: set[Path] = set()  # the drives of a KITTI date share a calibration file: its warning once
    for folder, source in zip(folders, sources, strict=True):
        # the ground truth of every error measured: one in cm or mm (a problem for `regnet check`) was evaluated
        # against without a word
        for warning in ground_truth_warnings(source, folder, said):
            warnings.warn(warning, stacklevel=2)
    return sources


# -------------------------------------------------------------------------------------- the protocol


@dataclass
class ProtocolRun:
    """Raw results of :func:`run_protocol` (CPU, float64).

    T: P×F×(S+1)×4×4 estimates (pass, frame, stage; stage 0 = H_init). T_gt: F×4×4.
    sequence: F indices of each frame's source.
    seconds: S summed wall-clock seconds per stage over all P·F frames. phis: P×4×4 decalibrations.
    stages: (name, max rotation in degrees, max translation in metres; None where there is no range) of
    stages 1…S.
    single_expert: expert name → P'·B' estimates of that expert alone on H_init (for Fig. 5), with
    ``single_expert_init``, the matching H_init, and ``single_expert_gt``.
    overlay_frames: a few (frame index, Frame) pairs kept for the overlay plots.
    """

    T: Tensor
    T_gt: Tensor
    sequence: Tensor
    seconds: np.ndarray
    phis: Tensor
    stages: list[tuple[str, float | None, float | None]]
    single_expert: dict[str, Tensor]
    single_expert_init: Tensor
    single_expert_gt: Tensor
    overlay_frames: list
    wall_seconds: float


def run_protocol(cascade: Cascade, sources: Sequence[FrameSource], phis: Tensor, batch_size: int = 16,
                 progress: bool = True, fig5_items: int = 256, overlay_frames: int = 3) -> ProtocolRun:
    """Every decalibration in ``phis`` (P×4×4) for one pass over all frames of ``sources``, batched.

    Each batch of frames is loaded and prepared once and then serves all P passes.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
    if isinstance(sources, FrameSource):
        sources = [sources]
    phis = torch.as_tensor(phis, dtype=torch.float64)
    if phis.ndim != 3 or phis.shape[1:] != (4, 4):
        raise ValueError(f"phis: expected P×4×4 decalibrations (geometry.params_to_se3 of a perturbation CSV's "
                         f"rows), got {tuple(phis.shape)}")
    P, S = len(phis), len(cascade)
    F = sum(len(s) for s in sources)
    if F == 0:
        raise DataError("the test sequences hold no frames")
    T_all = torch.empty(P, F, S + 1, 4, 4, dtype=torch.float64)
    T_gt_all = torch.empty(F, 4, 4, dtype=torch.float64)
    sequence = torch.empty(F, dtype=torch.long)
    seconds = np.zeros(S)
    single: dict[str, list[Tensor]] = {e.name: [] for e in cascade.experts}
    single_init: list[Tensor] = []
    single_gt: list[Tensor] = []
    kept = []
    t_start = time.perf_counter()
    offset = 0
    with tqdm(total=P * F, desc=f"{program()} evaluate", unit="frame", disable=not progress) as bar:
        for s_index, source in enumerate(sources):
            for start in range(0, len(source), batch_size):
                frames = [source[i] for i in range(start, min(start + batch_size, len(source)))]
                idx = slice(offset, offset + len(frames))
                if len(kept) < overlay_frames:
                    kept += [(offset + i, f) for i, f in enumerate(frames[: overlay_frames - len(kept)])]
                prepared = cascade.prepare_frames(frames)
                T_gt = torch.from_numpy(np.stack([f.T_cam_velo for f in frames])).double()
                T_gt_all[idx] = T_gt
                sequence[idx] = s_index
                for p in range(P):
                    result = cascade.run_prepared(prepared, T_gt @ phis[p])
                    T_all[p, idx] = result.T.transpose(0, 1)
                    seconds += result.seconds
                    bar.update(len(frames))
                # Fig. 5: each expert alone on H_init, on the first batches, for as many passes as fit
                room = fig5_items - sum(len(t) for t in single_init)
                for p in range(min(P, max(0, room) // len(frames))):
                    T_init = T_gt @ phis[p]
                    for k, e in enumerate(cascade.experts):
                        single[e.name].append(cascade.subset([k]).run_prepared(prepared, T_init).final)
                    single_init.append(T_init)
                    single_gt.append(T_gt)
                offset += len(frames)
    def cat(items: list[Tensor]) -> Tensor:  # fig5_items=0 keeps none
        return torch.cat(items) if items else torch.empty(0, 4, 4, dtype=torch.float64)

    return ProtocolRun(T_all, T_gt_all, sequence, seconds, phis,
                       [(e.name, e.max_rotation_deg, e.max_translation_m) for e in cascade.experts],
                       {k: cat(v) for k, v in single.items()}, cat(single_init), cat(single_gt),
                       kept, time.perf_counter() - t_start)


def filtered_estimates(run: ProtocolRun, method: str) -> tuple[Tensor, Tensor]:
    """(P×Q×(S+1)×4×4 filtered estimates, Q×4×4 ground truth) for Q sequences, per pass and stage."""
    out, gts = [], []
    for q in run.sequence.unique(sorted=True).tolist():
        idx = (run.sequence == q).nonzero().squeeze(1)
        T_hat = run.T[:, idx].transpose(1, 2)  # P×(S+1)×F_q×4×4
        T_ref = run.T[:, idx[0], 0].unsqueeze(1).expand(-1, T_hat.shape[1], 4, 4)  # this pass's H_init
        out.append(filter_estimates(T_hat, T_ref, method))
        gts.append(run.T_gt[idx[0]])
    return torch.stack(out, dim=1), torch.stack(gts)


def error_stats(T_est: Tensor, T_gt: Tensor) -> dict[str, float]:
    """Mean and median of every pose-error component, the paper's measure (``rotation_axis_mean_deg``,
    ``translation_axis_mean_m``: the means of the roll/pitch/yaw and of the x/y/z mean errors, as its 0.28° /
    6 cm), the per-axis bias (``roll_deg_bias`` … ``z_m_bias``: the mean signed residual) and the success
    rates over N estimates (N×4×4)."""
    errors = pose_error(T_est.double(), T_gt.double())
    stats: dict[str, float] = {}
    for name in COMPONENTS:
        stats[f"{name}_mean"] = float(errors[name].mean())
        stats[f"{name}_median"] = float(torch.quantile(errors[name].double(), 0.5))
    stats["rotation_axis_mean_deg"] = sum(stats[f"{a}_mean"] for a in AXES[:3]) / 3
    stats["translation_axis_mean_m"] = sum(stats[f"{a}_mean"] for a in AXES[3:]) / 3
    # a mean error that equals the bias is one the temporal filter cannot remove: the cascade itself is off
    for name, bias in zip(AXES, signed_errors(T_est, T_gt).mean(axis=0), strict=True):
        stats[f"{name}_bias"] = float(bias)
    for name, angle, translation in SUCCESS:
        ok = (errors["angle_deg"] < angle) & (errors["translation_m"] < translation)
        stats[name] = float(ok.double().mean())
    stats["count"] = int(errors["angle_deg"].numel())
    return stats


def signed_errors(T_est: Tensor, T_gt: Tensor) -> np.ndarray:
    """N×6 signed residual parameters (roll, pitch, yaw in degrees; x, y, z in metres)."""
    p = se3_to_params(se3_inverse(T_gt.double()) @ T_est.double())
    return torch.cat([torch.rad2deg(p[..., :3]), p[..., 3:]], dim=-1).numpy()


def summarize(run: ProtocolRun, filtered: tuple[Tensor, Tensor] | None) -> list[dict[str, Any]]:
    """Per-stage results (single-shot, filtered, timing); ``filtered``: (P×Q×(S+1)×4×4 estimates, Q×4×4
    ground truth) as :func:`filtered_estimates` returns them, or None without a filter."""
    P, F, S1 = run.T.shape[:3]
    gt = run.T_gt.unsqueeze(0).expand(P, F, 4, 4).reshape(-1, 4, 4)
    stages = []
    for k in range(S1):
        name, max_rotation, max_translation = run.stages[k - 1] if k else ("initial", None, None)
        stage: dict[str, Any] = {
            "index": k,
            "name": name,
            "max_rotation_deg": max_rotation,
            "max_translation_m": max_translation,
            "time_ms_per_frame": float(run.seconds[k - 1] * 1e3 / (P * F)) if k else 0.0,
            "single": error_stats(run.T[:, :, k].reshape(-1, 4, 4), gt),
            "filtered": None,
        }
        if filtered is not None:
            T_f, gt_f = filtered
            Q = T_f.shape[1]
            stage["filtered"] = error_stats(T_f[:, :, k].reshape(-1, 4, 4),
                                            gt_f.unsqueeze(0).expand(P, Q, 4, 4).reshape(-1, 4, 4))
        stages.append(stage)
    return stages


def falls_stage_by_stage(stages: Sequence[dict[str, Any]], mode: str = "single",
                         keys: Sequence[str] = ("angle_deg_mean", "translation_m_mean")) -> list[str]:
    """The stages at which an error in ``keys`` did not fall (empty: it fell at every stage)."""
    bad = []
    for prev, cur in zip(stages[:-1], stages[1:], strict=True):
        if prev[mode] is None:
            return []
        for key in keys:
            if not cur[mode][key] < prev[mode][key]:
                bad.append(f"stage {cur['index']} ({cur['name']}): {key} {prev[mode][key]:.4g} -> "
                           f"{cur[mode][key]:.4g}")
    return bad


