"""Crop every frame to one (height, width) and shift K to match.

KITTI image sizes differ by recording day (1242×375, 1241×376, 1238×374, 1226×370, 1224×370), so a
network input of fixed size needs a crop. The window is **centred horizontally and bottom-aligned**:
the Velodyne HDL-64E sees from about +2° to −25° elevation, so the top rows (sky) hold no LiDAR points
and are the ones worth losing; centring horizontally keeps the principal point near the middle.

Cropping moves the pixel origin by (left, top), so a camera-frame point lands at
u' = u − left, v' = v − top: K's cx and cy shift by the offset, fx, fy and skew are unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from regnet_pl.data.frame import DataError


def parse_crop_size(crop: Sequence[int] | None) -> tuple[int, int] | None:
    """Validate a configured crop ``(height, width)`` in pixels; ``None`` means no crop."""
    if crop is None:
        return None
    try:
        height, width = (int(v) for v in crop)
    except (TypeError, ValueError) as err:
        raise ValueError(f"crop: expected (height, width) in pixels, got {crop!r}") from err
    if height <= 0 or width <= 0 or (height, width) != tuple(crop):
        raise ValueError(f"crop: expected two positive integers (height, width), got {crop!r}")
    return height, width


@dataclass(frozen=True)
class CropWindow:
    """A crop of ``height``×``width`` pixels whose top-left corner is at (``top``, ``left``)."""

    top: int
    left: int
    height: int
    width: int

    @classmethod
    def fit(cls, image_size: tuple[int, int], crop_size: tuple[int, int], where: str) -> CropWindow:
        """Centred-horizontally, bottom-aligned window of ``crop_size`` in an image of ``image_size``.

        ``where`` names the file that states the image size, for the error when the crop does not fit.
        """
        (H, W), (h, w) = image_size, crop_size
        if h > H or w > W:
            raise DataError(
                f"{where}: crop {h}x{w} (height x width) is larger than the image, {H}x{W}; "
                "choose a crop no larger than the smallest image of the data set (KITTI: 370x1224)"
            )
        return cls(top=H - h, left=(W - w) // 2, height=h, width=w)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) after the crop, pixels."""
        return self.height, self.width

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K (3×3, pixels) of the cropped image: the principal point shifts by the window's offset."""
        K = np.array(K, dtype=np.float64)
        K[0, 2] -= self.left
        K[1, 2] -= self.top
        return K

    def image(self, image: np.ndarray, path: object) -> np.ndarray:
        """The cropped H×W×C image (contiguous copy); ``path`` names the file if it is too small."""
        H, W = image.shape[:2]
        if self.top + self.height > H or self.left + self.width > W:
            raise DataError(f"{path}: image {H}x{W} is smaller than crop {self.height}x{self.width}")
        return np.ascontiguousarray(
            image[self.top : self.top + self.height, self.left : self.left + self.width]
        )
