"""The unit every source yields: one camera image and the LiDAR scan taken with it.

Frames: ``points`` are in the LiDAR (velodyne) frame, metres. ``T_cam_velo`` maps LiDAR points into
the (rectified) camera frame, metres. ``K`` is the 3×3 pinhole intrinsic matrix of that camera, pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class DataError(ValueError):
    """Bad input data: the message names the file (or key) and what is wrong with it."""


@dataclass(frozen=True)
class Frame:
    """One synchronised camera image + LiDAR scan with the rig's calibration.

    image: H×W×3 uint8, RGB order.
    points: N×4 float32, (x, y, z, reflectance) in the LiDAR frame, metres; finite.
    K: 3×3 float64 camera intrinsics (pixels).
    T_cam_velo: 4×4 float64 rigid transform, LiDAR → camera, metres (the ground truth / reference).
    frame_id: stable identifier, e.g. ``"2011_09_26_drive_0005/0000000012"``.
    """

    image: np.ndarray
    points: np.ndarray
    K: np.ndarray
    T_cam_velo: np.ndarray
    frame_id: str

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return int(self.image.shape[0]), int(self.image.shape[1])


@runtime_checkable
class FrameSource(Protocol):
    """A sequence of frames from one rig: one drive, sequence or own-rig folder.

    Calibration is parsed once when the source is opened, never per frame.
    """

    name: str
    K: np.ndarray  # 3×3 float64, after any crop
    T_cam_velo: np.ndarray  # 4×4 float64, LiDAR → camera
    camera_frame: str  # which camera frame T_cam_velo maps into, in the data's own terms (calibration.yaml says it)
    image_size: tuple[int, int]  # (height, width) after any crop

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...


def swap_partner(index: int, length: int) -> int:
    """The frame whose camera image frame ``index`` of a ``length``-frame sequence gets in a camera-dependence
    check: the one half a sequence away, ``(index + length // 2) mod length`` (another view, same rig)."""
    return (index + length // 2) % length
