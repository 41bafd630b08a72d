"""Headless figures of an evaluation (matplotlib Agg; OpenCV for overlays), each written atomically as PNG.

* :func:`plot_error_vs_magnitude` — error after each expert alone against the initial decalibration
  magnitude (paper Fig. 5);
* :func:`plot_filtered_boxplots` — per-axis boxplots of the filtered errors over the passes, and
  :func:`plot_sequence_distribution` — per-frame estimates of one pass around the true decalibration
  (paper Fig. 7);
* :func:`draw_overlays` — the LiDAR points projected on the image with each stage's calibration,
  coloured by depth (paper Figs. 1, 6).

Units: angles in degrees, translations plotted in centimetres; transforms are ``T_cam_velo`` (LiDAR →
camera, metres) and K is 3×3 in pixels.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")  # headless: no display on CI machines or servers
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from regnet_pl.projection import project_points  # noqa: E402

AXES = ("roll", "pitch", "yaw", "x", "y", "z")


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


def _save_figure(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    try:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def _save_image(image_rgb: np.ndarray, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    tmp = _temp_name(path)
    try:
        tmp.write_bytes(data.tobytes())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def plot_error_vs_magnitude(initial: Mapping[str, np.ndarray], errors: Mapping[str, Mapping[str, np.ndarray]],
                            path: Path, bins: int = 8) -> Path:
    """Paper Fig. 5: error after each expert alone against the initial decalibration.

    initial: ``angle_deg`` and ``translation_m`` of the initial decalibrations (N each).
    errors: expert name → ``angle_deg`` / ``translation_m`` errors after that expert alone (N each).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, scale, unit in ((axes[0], "angle_deg", 1.0, "°"), (axes[1], "translation_m", 100.0, " cm")):
        x = np.asarray(initial[key]) * scale
        edges = np.linspace(0.0, x.max() * 1.0001 if x.size else 1.0, bins + 1)
        centres = 0.5 * (edges[1:] + edges[:-1])
        ax.plot(edges[[0, -1]], edges[[0, -1]], color="0.6", ls="--", lw=1, label="no correction")
        for name, err in errors.items():
            y = np.asarray(err[key]) * scale
            which = np.clip(np.digitize(x, edges) - 1, 0, bins - 1)
            means = [np.mean(y[which == b]) if np.any(which == b) else np.nan for b in range(bins)]
            (line,) = ax.plot(centres, means, marker="o", ms=3, label=name)
            ax.scatter(x, y, s=4, alpha=0.25, color=line.get_color())
        ax.set_xlabel(f"initial decalibration{' angle' if scale == 1 else ''} ({unit.strip()})")
        ax.set_ylabel(f"error after the expert ({unit.strip()})")
        ax.set_title("rotation" if key == "angle_deg" else "translation")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Each expert alone vs the initial decalibration (paper Fig. 5)")
    return _save_figure(fig, path)


def _boxes(ax_rot: plt.Axes, ax_trans: plt.Axes, values: np.ndarray, marks: Mapping[str, np.ndarray]) -> None:
    """Boxplots of N×6 values (degrees, metres); ``marks`` = label → 6 values drawn as markers."""
    ax_rot.boxplot([values[:, i] for i in range(3)], tick_labels=AXES[:3])
    ax_trans.boxplot([values[:, i] * 100 for i in range(3, 6)], tick_labels=AXES[3:])
    for (label, m), style in zip(marks.items(), ("rD", "g^", "bs"), strict=False):
        ax_rot.plot(range(1, 4), m[:3], style, ms=6, label=label)
        ax_trans.plot(range(1, 4), m[3:] * 100, style, ms=6, label=label)
    ax_rot.set_ylabel("degrees")
    ax_trans.set_ylabel("cm")
    for ax in (ax_rot, ax_trans):
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(alpha=0.3, axis="y")


def plot_filtered_boxplots(errors: np.ndarray, path: Path, title: str) -> Path:
    """Per-axis boxplots of signed filtered errors over the passes: P×6 (roll, pitch, yaw deg; x, y, z m)."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.8))
    _boxes(a, b, errors, {})
    fig.suptitle(title)
    return _save_figure(fig, path)


def plot_sequence_distribution(estimates: np.ndarray, truth: np.ndarray, filtered: np.ndarray, path: Path,
                               title: str) -> Path:
    """Paper Fig. 7: one pass's per-frame estimated decalibrations (F×6: deg, m), the truth, the filter's."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.8))
    _boxes(a, b, estimates, {"true φ": truth, "filtered": filtered})
    a.legend(fontsize=8)
    fig.suptitle(title)
    return _save_figure(fig, path)


def _draw_points(image: np.ndarray, points: np.ndarray, K: np.ndarray, T: np.ndarray, min_depth: float,
                 max_depth: float) -> np.ndarray:
    """RGB image with the points drawn at their projection, jet-coloured by depth (near = red)."""
    out = image.copy()
    h, w = image.shape[:2]
    uv, z = project_points(torch.from_numpy(points[:, :3]).double(), K, T)
    uv, z = uv.numpy(), z.numpy()
    keep = (z > min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    uv, z = uv[keep], z[keep]
    order = np.argsort(-z)  # far first, so near points are drawn on top
    level = np.clip(255 * (1 - (z[order] - min_depth) / (max_depth - min_depth)), 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(level[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]  # BGR → RGB
    for (u, v), c in zip(np.rint(uv[order]).astype(int), colours.tolist(), strict=True):
        cv2.circle(out, (int(u), int(v)), 1, c, -1)
    return out


def draw_overlays(image: np.ndarray, points: np.ndarray, K: np.ndarray, stages: Sequence[np.ndarray],
                  labels: Sequence[str], path: Path, min_depth: float = 1.0, max_depth: float = 50.0,
                  max_width: int = 800) -> Path:
    """Paper Figs. 1 / 6: one panel per calibration in ``stages`` (4×4 each), stacked top to bottom.

    Panels wider than ``max_width`` pixels are drawn at full resolution and then halved (file size).
    """
    panels = []
    for T, label in zip(stages, labels, strict=True):
        panel = _draw_points(image, points, K, np.asarray(T), min_depth, max_depth)
        if panel.shape[1] > max_width:
            panel = cv2.resize(panel, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        cv2.rectangle(panel, (0, 0), (min(panel.shape[1], 12 + 9 * len(label)), 22), (0, 0, 0), -1)
        cv2.putText(panel, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(panel)
    return _save_image(np.concatenate(panels, axis=0), path)
