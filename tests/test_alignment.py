"""regnet_pl.alignment: the Levinson-style edge alignment score and its two halves."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from regnet_pl.alignment import ALPHA, GAMMA, alignment_score, depth_edge_weights, frame_scores, image_edge_idt
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.geometry import params_to_se3


def decalibration(axis: int, amount: float) -> np.ndarray:
    """φ for one parameter of [roll, pitch, yaw (rad), x, y, z (m)] in the LiDAR frame: H_init = H_gt @ φ."""
    params = torch.zeros(6, dtype=torch.float64)
    params[axis] = amount
    return params_to_se3(params).numpy()


# ------------------------------------------------------------------------------------------ real data


@pytest.fixture(scope="module")
def kitti_frames(kitti_sample_root: Path):
    frames = list(KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown"))
    idts = [image_edge_idt(f.image) for f in frames]
    true = np.array([alignment_score(f.image, f.points, f.K, f.T_cam_velo, idt=d)
                     for f, d in zip(frames, idts, strict=True)])
    return frames, idts, true


# ±1° about the LiDAR's x, y, z and ±5 cm along its y (sideways) and z (up). A 5 cm shift along x, the
# viewing direction, moves a point by u·Δz/z ≲ 1-2 px and one frame does not resolve it (the score is
# flat there within ±1.5 %, and KITTI's reference calibration is not more exact than that either).
DECALIBRATIONS = [(axis, sign * math.radians(1)) for axis in range(3) for sign in (1, -1)]
DECALIBRATIONS += [(axis, sign * 0.05) for axis in (4, 5) for sign in (1, -1)]


@pytest.mark.parametrize(("axis", "amount"), DECALIBRATIONS)
def test_true_calibration_aligns_better_than_1deg_or_5cm(kitti_frames, axis, amount):
    # Asserted on the mean over the 10 frames (with a 1 % margin; measured 3-26 %), and in at least 8
    # frames each: one frame with few depth edges in view (open road) may tie within its noise.
    frames, idts, true = kitti_frames
    phi = decalibration(axis, amount)
    off = np.array([alignment_score(f.image, f.points, f.K, f.T_cam_velo @ phi, idt=d)
                    for f, d in zip(frames, idts, strict=True)])
    assert true.mean() >= 1.01 * off.mean()
    assert (true > off).sum() >= 8


def test_frame_scores_are_each_calibrations_score_of_each_frame(kitti_frames):
    frames, _, true = kitti_frames
    off = [f.T_cam_velo @ decalibration(2, math.radians(1)) for f in frames[:2]]
    scores = frame_scores(frames[:2], [frames[0].T_cam_velo, off[0]])
    assert scores.shape == (2, 2)
    np.testing.assert_array_equal(scores[:, 0], true[:2])  # the drive has one calibration for all frames
    assert scores[0, 1] == alignment_score(frames[0].image, frames[0].points, frames[0].K, off[0])
    assert scores[1, 1] == alignment_score(frames[1].image, frames[1].points, frames[1].K, off[0])


def test_score_is_a_mean_edge_proximity(kitti_frames):
    frames, _, true = kitti_frames
    f = frames[0]
    score = alignment_score(f.image, f.points, f.K, f.T_cam_velo)
    assert score == true[0]
    assert 0.1 < score < 1  # the true calibration: LiDAR depth edges sit close to image edges


def test_score_is_the_gap_weighted_mean_of_the_edge_map_at_the_near_side_of_each_depth_edge():
    """The definition, by hand: Σ w·D / Σ w with w = gap^0.5 on the near point of each depth edge. Two edges of
    different gaps (4 m and 16 m: weights 2 and 4) over known edge-map values; an unweighted mean gives 0.6."""
    K = np.array([[10.0, 0, 9.5], [0, 10.0, 9.5], [0, 0, 1]])
    pixels = {(5, 5): 4.0, (5, 6): 8.0, (14, 14): 2.0, (14, 15): 18.0}  # (row, col): depth, metres
    # camera frame = LiDAR frame (T = I): a point at depth z that lands on the centre of pixel (row, col)
    points = np.array([[(c - 9.5) * z / 10, (r - 9.5) * z / 10, z] for (r, c), z in pixels.items()])
    idt = np.random.default_rng(0).uniform(0, 1, (20, 20))
    idt[5, 5], idt[14, 14] = 0.3, 0.9
    score = alignment_score(np.zeros((20, 20, 3), np.uint8), points, K, np.eye(4), idt=idt)
    assert score == pytest.approx((2 * 0.3 + 4 * 0.9) / (2 + 4), rel=1e-12)


# ------------------------------------------------------------------------------------ synthetic scene

# LiDAR (x forward, y left, z up) → camera (x right, y down, z forward); f = 300 px, 320×240 image.
R_CAM_LIDAR = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=np.float64)
K_SYN = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
SIZE_SYN = (240, 320)


def synthetic_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2 m square board 4 m ahead of a wall 10 m ahead; the image shows the board white on black."""
    T = np.eye(4)
    T[:3, :3] = R_CAM_LIDAR
    T[:3, 3] = [0.02, -0.05, 0.1]
    ys, zs = np.meshgrid(np.arange(-8, 8, 0.05), np.arange(-3, 5, 0.05))
    wall = np.stack([np.full(ys.size, 10.0), ys.ravel(), zs.ravel()], 1)
    # 1 cm ≈ 0.7 px at 4 m: dense enough that no wall point shows through a gap in the board
    ys, zs = np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201))
    board = np.stack([np.full(ys.size, 4.0), ys.ravel(), zs.ravel()], 1)
    points = np.concatenate([wall, board])
    corners = np.array([[4.0, 1, 1], [4.0, -1, -1]]) @ T[:3, :3].T + T[:3, 3]
    (u0, v0), (u1, v1) = (corners @ K_SYN.T)[:, :2] / corners[:, 2:]
    image = np.zeros((*SIZE_SYN, 3), np.uint8)
    cv2.rectangle(image, (round(u0), round(v0)), (round(u1), round(v1)), (255, 255, 255), thickness=-1)
    return image, points, T


def test_synthetic_scene_scores_best_at_the_true_calibration():
    image, points, T = synthetic_scene()
    idt = image_edge_idt(image)
    true = alignment_score(image, points, K_SYN, T, idt=idt)
    assert true > 0.8  # the board's silhouette lies on the rectangle's edges
    for axis, amount in [(a, s * math.radians(1)) for a in range(3) for s in (1, -1)] + \
                        [(a, s * 0.05) for a in (4, 5) for s in (1, -1)]:
        assert alignment_score(image, points, K_SYN, T @ decalibration(axis, amount), idt=idt) < true - 0.02


def test_score_is_zero_when_no_depth_edge_is_in_view():
    image, points, T = synthetic_scene()
    behind = T @ decalibration(2, math.pi)  # the scene is now behind the camera
    assert alignment_score(image, points, K_SYN, behind) == 0.0


# ------------------------------------------------------------------------------------------- pieces


def test_idt_of_a_step_edge_decays_as_levinson():
    image = np.zeros((40, 60), np.uint8)
    image[:, 30:] = 255
    idt = image_edge_idt(image)
    assert idt.dtype == np.float32 and idt.shape == (40, 60)
    # E = 1 on both sides of the step (columns 29, 30); IDT = α E + (1 - α) γ^d elsewhere
    np.testing.assert_allclose(idt[:, 29:31], 1.0, rtol=1e-6)
    for d in (1, 2, 5, 20):
        np.testing.assert_allclose(idt[:, 30 + d], (1 - ALPHA) * GAMMA**d, rtol=1e-5)
        np.testing.assert_allclose(idt[:, 29 - d], (1 - ALPHA) * GAMMA**d, rtol=1e-5)
    assert idt.min() >= 0 and idt.max() <= 1 + 1e-6
    flat = image_edge_idt(np.full((20, 20, 3), 128, np.uint8))
    assert (flat == 0).all()


def test_depth_edge_weights_mark_the_near_side_of_a_discontinuity():
    depth = np.zeros((20, 20), np.float32)
    depth[2:18, 2:18] = 1 / 10  # a wall 10 m away
    depth[8:12, 8:12] = 1 / 2  # a post 2 m away, in front of it
    depth[3, 3] = 1 / 10.5  # 0.5 m deeper than its neighbours: below the 1 m threshold
    w = depth_edge_weights(torch.from_numpy(depth))
    # every post pixel has a wall pixel within 2 px: gap 8 m, weight sqrt(8)
    np.testing.assert_allclose(w[8:12, 8:12], math.sqrt(8), rtol=1e-5)
    post = np.zeros_like(depth, bool)
    post[8:12, 8:12] = True
    assert (w[~post] == 0).all()  # the wall (far side), the small step and empty pixels weigh nothing
    big = np.zeros((20, 20))
    big[2:18, 2:18], big[6:14, 6:14] = 1 / 10, 1 / 2
    inner = depth_edge_weights(big)
    assert inner[10, 10] == 0 and inner[6, 6] > 0  # only within the window of a far point


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="image"):
        image_edge_idt(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(ValueError, match="image"):
        image_edge_idt(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="gamma"):
        image_edge_idt(np.zeros((10, 10), np.uint8), gamma=1.0)
    with pytest.raises(ValueError, match="window"):
        depth_edge_weights(np.zeros((10, 10)), window=4)
    with pytest.raises(ValueError, match="inverse_depth"):
        depth_edge_weights(np.zeros((2, 10, 10)))
    image, points, T = synthetic_scene()
    with pytest.raises(ValueError, match="idt"):
        alignment_score(image, points, K_SYN, T, idt=np.zeros((10, 10), np.float32))


def test_idt_of_one_bright_pixel_is_levinsons_chessboard_decay_up_to_the_truncation():
    """float64 oracle: one white pixel on black gives E = 1 on it and its 8 neighbours (a diagonal neighbour differs
    by 255 too), then ``(1 - α) γ^d`` at chessboard distance d from that 3×3 block, kept while d <= 44 (the first d
    with γ^d < 0.01: ceil(log 0.01 / log 0.9) rounds) and 0 beyond."""
    n, c = 101, 50
    image = np.zeros((n, n), np.uint8)
    image[c, c] = 255
    rows, cols = np.mgrid[:n, :n]
    d = np.maximum(np.abs(rows - c), np.abs(cols - c)) - 1  # chessboard distance to the 3×3 block of E = 1
    expected = np.where(d <= 0, 1.0, np.where(d <= 44, (1 - ALPHA) * GAMMA ** d.astype(np.float64), 0.0))
    np.testing.assert_allclose(image_edge_idt(image), expected, rtol=1e-5, atol=1e-7)


def test_idt_edge_magnitude_is_of_the_rgb_images_grey_value():
    """E is of the grey value 0.299 R + 0.587 G + 0.114 B of an RGB image: a pure red half (76 grey) and a pure blue
    block (29 grey) on black, farther apart than the IDT reaches: on each one's vertical step edge, IDT = E."""
    image = np.zeros((120, 40, 3), np.uint8)
    image[:10, 20:, 0] = 255  # red
    image[60:, 20:, 2] = 255  # blue
    idt = image_edge_idt(image)
    np.testing.assert_allclose(idt[2:5, 19:21], round(0.299 * 255) / 255, rtol=1e-6)
    np.testing.assert_allclose(idt[100:110, 19:21], round(0.114 * 255) / 255, rtol=1e-6)


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_idt_alpha_weighs_the_edge_against_its_decay(alpha):
    """α = 0: D is the decay alone, α = 1: the edge magnitude alone; both ends of [0, 1] are accepted."""
    image = np.zeros((20, 40), np.uint8)
    image[:, 20:] = 255
    idt = image_edge_idt(image, alpha=alpha)
    np.testing.assert_allclose(idt[:, 19:21], 1.0, rtol=1e-6)
    np.testing.assert_allclose(idt[:, 23], 0.0 if alpha == 1 else GAMMA**3, rtol=1e-5)  # 3 px from column 20


def test_a_depth_gap_of_exactly_min_gap_counts():
    """``gap >= min_gap`` weighs: points at 2 m and 4 m (inverse depths 0.5, 0.25, exact in binary) differ by 2 m."""
    depth = np.zeros((5, 5))
    depth[:, :2], depth[:, 2:] = 0.5, 0.25
    w = depth_edge_weights(depth, window=3, min_gap=2.0)
    np.testing.assert_array_equal(w[:, 1], math.sqrt(2))
    assert (w[:, [0, 2, 3, 4]] == 0).all()


def test_points_closer_than_min_depth_do_not_count():
    """A depth edge at 5 cm in front of the camera counts with ``min_depth=0.01`` but not with the default 0.1 m."""
    K = np.array([[10.0, 0, 9.5], [0, 10.0, 9.5], [0, 0, 1]])
    pixels = {(5, 5): 4.0, (5, 6): 8.0, (14, 14): 0.05, (14, 15): 18.0}  # (row, col): depth, metres
    points = np.array([[(c - 9.5) * z / 10, (r - 9.5) * z / 10, z] for (r, c), z in pixels.items()])
    idt = np.zeros((20, 20))
    idt[5, 5], idt[14, 14] = 0.3, 0.9
    image = np.zeros((20, 20), np.uint8)
    assert alignment_score(image, points, K, np.eye(4), idt=idt) == pytest.approx(0.3, rel=1e-12)
    gap = 18.0 - 0.05
    assert alignment_score(image, points, K, np.eye(4), idt=idt, min_depth=0.01) == pytest.approx(
        (2 * 0.3 + math.sqrt(gap) * 0.9) / (2 + math.sqrt(gap)), rel=1e-9)
