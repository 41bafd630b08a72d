"""A camera's lens distortion, undone on every image before the pinhole projection sees it (own rigs).

Models, by the names of ROS's ``CameraInfo`` and with OpenCV's conventions and coefficient order:

==========================  ==============================  ======================================
``distortion_model``        ``distortion``                  OpenCV
==========================  ==============================  ======================================
``plumb_bob`` (default)     k1, k2, p1, p2[, k3]            ``cv2.undistort``'s radial-tangential
``rational_polynomial``     k1, k2, p1, p2, k3, k4, k5, k6  the same with ``CALIB_RATIONAL_MODEL``
``equidistant``             k1, k2, k3, k4                  ``cv2.fisheye``
==========================  ==============================  ======================================

An image is resampled onto the pinhole camera with the same K and size, as ``cv2.undistort`` does (bilinear,
black where no source pixel falls), so K, the projection and a written calibration are unchanged.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from regnet_pl.data.frame import DataError

MODELS: dict[str, tuple[int, ...]] = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
# below this share of the undistorted image holding camera pixels the coefficients are not this camera's
MIN_VALID_FRACTION = 0.5
# a lens's decentring gives |p1|, |p2| of a few 1e-3 (KITTI's cameras: 2e-3); 0.03 moves a 90° camera's edge by
# ~100 px, what a k3 in p1's place does (MATLAB lists k1, k2, k3 and p1, p2 apart: joined, k3 lands third)
MAX_TANGENTIAL = 0.03


@dataclass(frozen=True)
class Distortion:
    """``model`` (a key of :data:`MODELS`) and its ``coefficients`` (OpenCV's order, unitless)."""

    model: str
    coefficients: tuple[float, ...]

    @classmethod
    def parse(cls, model: object, coefficients: object, where: str) -> Distortion:
        """From a calibration file's values; a DataError naming ``where`` when they are not a model's."""
        if not isinstance(model, str) or model not in MODELS:
            alias = " (OpenCV's fisheye model is equidistant)" if model in ("fisheye", "kannala_brandt") else ""
            raise DataError(f"{where}: distortion_model must be one of {', '.join(MODELS)}, got {model!r}{alias}")
        ok = isinstance(coefficients, list | tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= sys.float_info.max  # no OverflowError
            for v in coefficients)
        if not ok or not np.isfinite(np.asarray(coefficients, dtype=np.float64)).all():
            raise DataError(f"{where}: distortion must be a list of finite numbers, got {coefficients!r}")
        if len(coefficients) not in MODELS[model]:
            counts = " or ".join(map(str, MODELS[model]))
            others = [m for m, n in MODELS.items() if len(coefficients) in n]
            hint = (f" (the {' or '.join(others)} model takes {len(coefficients)}: give distortion_model)"
                    if others else "")
            raise DataError(f"{where}: the {model} model takes {counts} distortion coefficients, got "
                            f"{len(coefficients)}{hint}")
        return cls(str(model), tuple(float(v) for v in coefficients))


def undistortion_maps(K: np.ndarray, model: str, D: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """cv2.remap's fixed-point maps from the pinhole camera K to the camera K with the lens ``model`` / ``D``
    (as cv2.undistort makes them, with the interpolation table: about 2x faster to remap than float maps)."""
    height, width = image_size
    skew = K[0, 1]
    # OpenCV inverts the whole new camera matrix but distorts with fx, fy, cx, cy alone: a skewed K's pixels
    # would move by skew·y (7 px at 20 px of skew); u = fx·x + skew·y + cx is put back by hand
    kind = cv2.CV_16SC2 if skew == 0 else cv2.CV_32FC1
    if model == "equidistant":
        maps = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, (width, height), kind)
    else:
        maps = cv2.initUndistortRectifyMap(K, D, None, K, (width, height), kind)
    if skew == 0:
        return maps
    map_u, map_v = maps
    map_u += skew * (map_v - K[1, 2]) / K[1, 1]
    return cv2.convertMaps(map_u, map_v, cv2.CV_16SC2)


class Undistorter:
    """Resamples H×W×3 images taken through ``distortion`` with intrinsics ``K`` (3×3, pixels) onto the pinhole
    camera with the same K and ``image_size`` (height, width); the maps are made once, here."""

    def __init__(self, K: np.ndarray, distortion: Distortion, image_size: tuple[int, int], where: str) -> None:
        self.distortion = distortion = Distortion.parse(distortion.model, list(distortion.coefficients), where)
        self.image_size = height, width = int(image_size[0]), int(image_size[1])
        D = np.asarray(distortion.coefficients, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64)
        self._maps = undistortion_maps(K, distortion.model, D, (height, width))
        inside = self(np.full((height, width, 1), 255, np.uint8))
        self.valid_fraction = float(np.count_nonzero(inside) / inside.size)
        if self.valid_fraction < MIN_VALID_FRACTION:
            warnings.warn(f"{where}: the {distortion.model} distortion {list(distortion.coefficients)} leaves "
                          f"{100 * self.valid_fraction:.0f} % of the undistorted {height}x{width} image with camera "
                          "pixels: are the coefficients this camera's, for this image size and in OpenCV's order?",
                          stacklevel=2)
        tangential = distortion.coefficients[2:4] if distortion.model != "equidistant" else ()
        if any(abs(p) > MAX_TANGENTIAL for p in tangential):
            warnings.warn(f"{where}: the {distortion.model} distortion {list(distortion.coefficients)} has tangential "
                          f"coefficients p1, p2 = {tangential[0]:g}, {tangential[1]:g}, where lenses have a few 1e-3: "
                          "is the order k1, k2, p1, p2, k3 (OpenCV's; MATLAB lists k3 with k1, k2)?", stacklevel=2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The undistorted image (same shape and dtype)."""
        out = cv2.remap(image, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return out.reshape(image.shape)
