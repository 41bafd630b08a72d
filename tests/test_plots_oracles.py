"""What :mod:`regnet_pl.plots` draws from which field, in which unit (degrees; centimetres from metres), and
that it writes each file atomically: the figures are read back through their Axes, the overlays from the PNG."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import matplotlib.axes
import matplotlib.figure
import numpy as np
import pytest

from regnet_pl import plots


class Drawn:
    """Records every saved Figure and every boxplot's data, calling the real matplotlib underneath."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.figures: list[matplotlib.figure.Figure] = []
        self.boxplots: list[tuple[matplotlib.axes.Axes, list[np.ndarray], dict]] = []
        savefig, boxplot = matplotlib.figure.Figure.savefig, matplotlib.axes.Axes.boxplot

        def record_savefig(fig, *args, **kwargs):
            self.figures.append(fig)
            return savefig(fig, *args, **kwargs)

        def record_boxplot(ax, data, *args, **kwargs):
            self.boxplots.append((ax, [np.array(d, dtype=np.float64) for d in data], kwargs))
            return boxplot(ax, data, *args, **kwargs)

        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record_savefig)
        monkeypatch.setattr(matplotlib.axes.Axes, "boxplot", record_boxplot)


def test_fig5_draws_each_experts_per_bin_mean_and_points_in_degrees_and_centimetres(tmp_path, monkeypatch):
    drawn = Drawn(monkeypatch)
    # bins=2 over [0, 4]: initial values 1, 1.5, 2 fall in the first bin, 3, 4 in the second
    x = np.array([1.0, 1.5, 2.0, 3.0, 4.0])
    y = np.array([0.1, 0.2, 0.6, 0.5, 1.5])  # first bin: mean 0.3, median 0.2
    initial = {"angle_deg": x, "translation_m": x / 10}
    errors = {"e1": {"angle_deg": y, "translation_m": y / 10}}
    path = plots.plot_error_vs_magnitude(initial, errors, tmp_path / "fig5.png", bins=2)
    assert path == tmp_path / "fig5.png" and path.is_file()
    (fig,) = drawn.figures
    rot, trans = fig.axes[:2]
    for ax, scale, unit in ((rot, 1.0, "°"), (trans, 10.0, "cm")):  # translation: m / 10 → cm ×100
        diagonal, means = ax.lines
        np.testing.assert_allclose(diagonal.get_xdata(), [0.0, 4.0 * scale], rtol=1e-3, atol=0)
        np.testing.assert_allclose(diagonal.get_ydata(), diagonal.get_xdata(), rtol=0, atol=0)
        np.testing.assert_allclose(means.get_xdata(), [1.0 * scale, 3.0 * scale], rtol=1e-3, atol=0)
        np.testing.assert_allclose(means.get_ydata(), [0.3 * scale, 1.0 * scale], rtol=1e-12, atol=0)
        assert means.get_label() == "e1"
        np.testing.assert_allclose(ax.collections[0].get_offsets(), np.column_stack([x, y]) * scale, rtol=1e-12)
        assert ax.get_ylabel() == f"error after the expert ({unit})"
    assert rot.get_xlabel() == "initial decalibration angle (°)" and rot.get_title() == "rotation"
    assert trans.get_xlabel() == "initial decalibration (cm)" and trans.get_title() == "translation"


def test_boxplots_draw_rotations_in_degrees_and_translations_in_centimetres_per_axis(tmp_path, monkeypatch):
    drawn = Drawn(monkeypatch)
    errors = np.random.default_rng(0).normal(0, [0.1, 0.2, 0.3, 0.01, 0.02, 0.03], (7, 6))
    plots.plot_filtered_boxplots(errors, tmp_path / "box.png", "passes")
    (fig,) = drawn.figures
    (ax_rot, rot, rot_kw), (ax_trans, trans, trans_kw) = drawn.boxplots
    assert (ax_rot, ax_trans) == tuple(fig.axes[:2])
    np.testing.assert_allclose(np.stack(rot), errors[:, :3].T, rtol=0, atol=0)
    np.testing.assert_allclose(np.stack(trans), errors[:, 3:].T * 100, rtol=1e-15, atol=0)
    assert list(rot_kw["tick_labels"]) == ["roll", "pitch", "yaw"]
    assert list(trans_kw["tick_labels"]) == ["x", "y", "z"]
    assert (ax_rot.get_ylabel(), ax_trans.get_ylabel()) == ("degrees", "cm")
    assert fig.texts[0].get_text() == "passes"


def test_fig7_marks_the_truth_and_the_filtered_estimate_at_each_axis_box(tmp_path, monkeypatch):
    drawn = Drawn(monkeypatch)
    rng = np.random.default_rng(1)
    estimates = rng.normal(0, 0.1, (9, 6))
    truth, filtered = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
    plots.plot_sequence_distribution(estimates, truth, filtered, tmp_path / "fig7.png", "pass 0")
    (fig,) = drawn.figures
    rot, trans = fig.axes[:2]
    for ax, part, scale in ((rot, slice(0, 3), 1.0), (trans, slice(3, 6), 100.0)):
        marks = {line.get_label(): line for line in ax.lines if line.get_label() in ("true φ", "filtered")}
        assert sorted(marks) == ["filtered", "true φ"]
        for label, value in (("true φ", truth), ("filtered", filtered)):
            # boxplot puts box i at x = i + 1
            np.testing.assert_array_equal(marks[label].get_xdata(), [1, 2, 3])
            np.testing.assert_allclose(marks[label].get_ydata(), value[part] * scale, rtol=1e-15, atol=0)
    assert [t.get_text() for t in rot.get_legend().get_texts()] == ["true φ", "filtered"]
    np.testing.assert_allclose(np.stack(drawn.boxplots[1][1]), estimates[:, 3:].T * 100, rtol=1e-15)


def test_a_figure_is_closed_after_it_is_written(tmp_path):
    import matplotlib.pyplot as plt

    plt.close("all")
    plots.plot_filtered_boxplots(np.zeros((3, 6)), tmp_path / "box.png", "t")
    assert plt.get_fignums() == []


@pytest.mark.parametrize("writer", ["figure", "image"])
def test_a_failed_write_leaves_the_earlier_file_and_no_temporary_file(tmp_path, monkeypatch, writer):
    """Written to a temporary name and renamed over the target: a failed rename keeps the old file whole."""
    import matplotlib.pyplot as plt

    target = tmp_path / "out.png"
    target.write_bytes(b"earlier")

    def fail(src, dst):
        assert Path(src).is_file()  # the new file was complete before the rename
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        if writer == "figure":
            plots.plot_filtered_boxplots(np.zeros((3, 6)), target, "t")
        else:
            plots.draw_overlays(np.zeros((24, 32, 3), np.uint8), np.zeros((0, 4)), np.eye(3), [np.eye(4)], ["a"],
                                target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]
    assert target.read_bytes() == b"earlier"
    assert plt.get_fignums() == []


H, W, F, CX, CY = 48, 64, 50.0, 32.0, 30.0
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1]])


def _lidar_point(u: float, v: float, z: float) -> list[float]:
    """The point at depth z that projects to (u, v) with T = I (the LiDAR frame is the camera's)."""
    return [(u - CX) / F * z, (v - CY) / F * z, z, 0.5]


def _jet_rgb(z: float, min_depth: float = 1.0, max_depth: float = 50.0) -> np.ndarray:
    level = np.uint8(np.clip(255 * (1 - (z - min_depth) / (max_depth - min_depth)), 0, 255))
    return cv2.applyColorMap(np.array([[level]], np.uint8), cv2.COLORMAP_JET)[0, 0, ::-1]


def _read_rgb(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


def test_overlay_draws_the_nearer_point_on_top_red_near_blue_far_in_rgb(tmp_path):
    points = np.array([_lidar_point(20, 30, 2.0), _lidar_point(20, 30, 45.0),  # the same pixel
                       _lidar_point(44, 40, 45.0)])                             # alone, far
    out = _read_rgb(plots.draw_overlays(np.zeros((H, W, 3), np.uint8), points, K, [np.eye(4)], ["a"],
                                        tmp_path / "o.png", max_width=W))
    near, far = out[30, 20], out[40, 44]
    np.testing.assert_array_equal(near, _jet_rgb(2.0))
    np.testing.assert_array_equal(far, _jet_rgb(45.0))
    assert near[0] > 100 > near[2] and far[2] > 100 > far[0]  # red near, blue far, independently of cv2's table


def test_overlay_culls_points_at_min_depth_and_past_the_last_pixel_centre(tmp_path):
    """Kept: depth > min_depth and 0 <= u <= W-1, 0 <= v <= H-1 (pixel centres at integers)."""
    points = np.array([_lidar_point(40, 40, 1.0),         # at min_depth: dropped
                       _lidar_point(W - 0.6, 35, 10.0),   # rounds onto the last column, but is past its centre
                       _lidar_point(32, H - 0.6, 10.0),   # the same for the last row (H < W)
                       _lidar_point(-0.4, 35, 10.0),
                       _lidar_point(20, 40, 1.01)])       # just beyond min_depth: drawn
    out = _read_rgb(plots.draw_overlays(np.zeros((H, W, 3), np.uint8), points, K, [np.eye(4)], ["a"],
                                        tmp_path / "o.png", max_width=W))
    assert out[40, 20].any()
    lit = np.argwhere(out[23:].any(axis=2)) + [23, 0]  # below the label box
    assert np.abs(lit - [40, 20]).max() <= 1, lit


def test_overlay_projects_with_T_cam_velo_not_its_inverse_one_panel_per_stage(tmp_path):
    shift = np.eye(4)
    shift[0, 3] = 0.6  # LiDAR → camera: +0.6 m along x, so a point 10 m ahead moves 3 px right
    points = np.array([_lidar_point(32, 35, 10.0)])
    out = _read_rgb(plots.draw_overlays(np.zeros((H, W, 3), np.uint8), points, K, [np.eye(4), shift],
                                        ["a", "b"], tmp_path / "o.png", max_width=W))
    assert out.shape == (2 * H, W, 3)  # stacked top to bottom, not halved at exactly max_width
    assert out[35, 32].any() and not out[35, 35].any()
    assert out[H + 35, 35].any() and not out[H + 35, 32].any() and not out[H + 35, 29].any()


def test_overlay_panels_wider_than_max_width_are_halved(tmp_path):
    out = _read_rgb(plots.draw_overlays(np.zeros((H, W, 3), np.uint8), np.zeros((0, 4)), K, [np.eye(4)] * 2,
                                        ["a", "b"], tmp_path / "o.png", max_width=W - 1))
    assert out.shape == (H, W // 2, 3)
