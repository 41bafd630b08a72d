"""Crop window placement and the K adjustment: a projected point must land on the same image content."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from regnet_pl.data.crop import CropWindow, parse_crop_size
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive

KITTI_SIZES = [(375, 1242), (376, 1241), (374, 1238), (370, 1226), (370, 1224)]  # (height, width)


def project(points: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 pinhole oracle: (u, v) of the points in front of the camera and the mask of those points."""
    cam = (T[:3, :3] @ points[:, :3].astype(np.float64).T).T + T[:3, 3]
    front = cam[:, 2] > 1.0
    uvw = (K @ cam[front].T).T
    return uvw[:, :2] / uvw[:, 2:], front


@pytest.mark.parametrize("size", KITTI_SIZES)
def test_window_is_centred_horizontally_and_bottom_aligned(size: tuple[int, int]) -> None:
    window = CropWindow.fit(size, (370, 1224), "calib")
    H, W = size
    assert window.top == H - 370 and window.top + window.height == H
    assert window.left == (W - 1224) // 2
    right_margin = W - (window.left + window.width)
    assert 0 <= right_margin - window.left <= 1


@given(
    H=st.integers(1, 600),
    W=st.integers(1, 1400),
    h_frac=st.floats(0.01, 1.0),
    w_frac=st.floats(0.01, 1.0),
    u=st.floats(-50, 1450),
    v=st.floats(-50, 650),
)
def test_intrinsics_shift_equals_pixel_shift(
    H: int, W: int, h_frac: float, w_frac: float, u: float, v: float
):
    """Under K' a camera point projects to (u - left, v - top) for every window that fits."""
    h, w = max(1, int(H * h_frac)), max(1, int(W * w_frac))
    window = CropWindow.fit((H, W), (h, w), "calib")
    assert 0 <= window.top and window.top + h <= H and 0 <= window.left and window.left + w <= W
    K = np.array([[700.0, 0.3, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]])
    z = 7.5
    p = np.linalg.solve(K, np.array([u * z, v * z, z]))  # the point that lands on (u, v) under K
    uvw = window.intrinsics(K) @ p
    np.testing.assert_allclose(uvw[:2] / uvw[2], [u - window.left, v - window.top], rtol=0, atol=1e-9)


def test_crop_larger_than_image_names_the_file() -> None:
    with pytest.raises(DataError, match="calib.yaml: crop 376x1000 .* larger than the image, 375x1242"):
        CropWindow.fit((375, 1242), (376, 1000), "calib.yaml")
    with pytest.raises(DataError, match="img.png: image 100x100 is smaller than crop 370x1224"):
        CropWindow.fit((375, 1242), (370, 1224), "calib").image(np.zeros((100, 100, 3), np.uint8), "img.png")


def test_a_crop_too_wide_is_refused_as_one_too_tall() -> None:
    """Each axis on its own: a crop or an image that fits in height but not in width (a window with a negative
    left edge would slice a wrong strip without a word)."""
    with pytest.raises(DataError, match="calib.yaml: crop 370x1243 .* larger than the image, 375x1242"):
        CropWindow.fit((375, 1242), (370, 1243), "calib.yaml")
    window = CropWindow.fit((375, 1242), (370, 1224), "calib")
    with pytest.raises(DataError, match="img.png: image 375x1232 is smaller than crop 370x1224"):
        window.image(np.zeros((375, 1232, 3), np.uint8), "img.png")
    assert window.image(np.zeros((375, 1242, 3), np.uint8), "img.png").shape == (370, 1224, 3)


@pytest.mark.parametrize("bad", [(370,), (370, 0), (0, 1224), (-1, 5), ("a", 5), (370.5, 1224), 370])
def test_parse_crop_size_rejects(bad: object) -> None:
    with pytest.raises(ValueError, match="crop"):
        parse_crop_size(bad)  # type: ignore[arg-type]


def test_parse_crop_size_accepts_lists() -> None:
    assert parse_crop_size([370, 1224]) == (370, 1224)
    assert parse_crop_size(None) is None


def test_cropped_source_projects_onto_the_same_content(kitti_sample_root: Path) -> None:
    """Pixels under the projected LiDAR points are the same in the full and the cropped image."""
    full = KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")
    crop = KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown", crop=(352, 1216))
    assert crop.image_size == (352, 1216) and full.image_size == (375, 1242)
    np.testing.assert_allclose(crop.K[:2, 2], full.K[:2, 2] - [13, 23], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(crop.K[:, :2], full.K[:, :2])
    np.testing.assert_array_equal(crop.T_cam_velo, full.T_cam_velo)
    np.testing.assert_array_equal(crop.calib_K, full.K)

    f_full, f_crop = full[0], crop[0]
    assert f_crop.image.shape == (352, 1216, 3) and f_crop.image.flags.c_contiguous
    np.testing.assert_array_equal(f_crop.K, crop.K)
    uv_full, front = project(f_full.points, f_full.K, f_full.T_cam_velo)
    uv_crop, _ = project(f_crop.points, f_crop.K, f_crop.T_cam_velo)
    cols_c, rows_c = np.floor(uv_crop + 0.5).astype(int).T
    inside = (cols_c >= 0) & (cols_c < 1216) & (rows_c >= 0) & (rows_c < 352)
    assert inside.sum() > 10_000  # about 16k of the sample's points fall in the image
    cols_f, rows_f = np.floor(uv_full + 0.5).astype(int).T
    np.testing.assert_array_equal(
        f_crop.image[rows_c[inside], cols_c[inside]], f_full.image[rows_f[inside], cols_f[inside]]
    )
