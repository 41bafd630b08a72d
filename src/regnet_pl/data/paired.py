"""A FrameSource over image files and point files paired by frame, with one fixed calibration.

The KITTI raw, KITTI odometry and own-rig sources differ only in where the files and the calibration
live; they parse the calibration and list the files once, then hand them to this class.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from regnet_pl.data.crop import CropWindow, parse_crop_size
from regnet_pl.data.files import check_camera, check_image_size, image_header_size, load_points, load_rgb
from regnet_pl.data.frame import DataError, Frame


class PairedFrames:
    """Frames ``image_files[i]`` + ``point_files[i]`` with intrinsics ``K`` and extrinsics ``T_cam_velo``.

    ``calib_K`` / ``calib_image_size`` are the calibration as stated by its file (before any crop);
    ``K`` / ``image_size`` are what every frame has after the crop. ``size_source`` names the file that
    states the image size, ``K_source`` the file K comes from, for error messages. ``undistort`` maps each image
    as read to the pinhole image of ``K`` (:class:`~regnet_pl.data.distortion.Undistorter`), before the crop.
    """

    def __init__(
        self,
        name: str,
        frame_ids: Sequence[str],
        image_files: Sequence[Path],
        point_files: Sequence[Path],
        K: np.ndarray,
        T_cam_velo: np.ndarray,
        image_size: tuple[int, int],
        size_source: str,
        crop: Sequence[int] | None = None,
        undistort: Callable[[np.ndarray], np.ndarray] | None = None,
        K_source: str | None = None,
    ) -> None:
        if not (len(frame_ids) == len(image_files) == len(point_files)):
            raise ValueError("frame_ids, image_files and point_files must have the same length")
        self.name = name
        self.frame_ids = list(frame_ids)
        self.image_files = list(image_files)
        self.point_files = list(point_files)
        self.calib_K = np.asarray(K, dtype=np.float64)
        self.calib_image_size = (int(image_size[0]), int(image_size[1]))
        check_camera(self.calib_K, self.calib_image_size, name, size_source, K_source)
        self.T_cam_velo = np.asarray(T_cam_velo, dtype=np.float64)
        self._size_source = size_source
        self.undistort = undistort
        crop_size = parse_crop_size(crop)
        self.crop = (
            None if crop_size is None else CropWindow.fit(self.calib_image_size, crop_size, size_source)
        )
        self.K = self.calib_K.copy() if self.crop is None else self.crop.intrinsics(self.calib_K)
        self.image_size = self.calib_image_size if self.crop is None else self.crop.size

    def check_image_sizes(self) -> None:
        """Refuse the first image whose header's (height, width) is not the calibration's, reading headers only:
        training checks its folders so before the first step instead of meeting the image in an epoch."""
        for path in self.image_files:
            check_image_size(path, image_header_size(path), self.calib_image_size, self._size_source)

    def __len__(self) -> int:
        return len(self.image_files)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not isinstance(index, int | np.integer):
            raise TypeError(f"{self.name}: frames are read one at a time (source[i]), got {type(index).__name__}")
        if not -n <= index < n:
            raise IndexError(f"{self.name}: frame index {index} out of range for {n} frames")
        image_path, point_path = self.image_files[index], self.point_files[index]
        image = load_rgb(image_path, self.calib_image_size, self._size_source)
        if self.undistort is not None:
            image = self.undistort(image)
        if self.crop is not None:
            image = self.crop.image(image, image_path)
        points = load_points(point_path)
        # With the reference calibration a usable scan has some point in front of the camera.
        # (float32 is plenty for a sign test and avoids copying the scan.)
        z_cam = points[:, :3] @ self.T_cam_velo[2, :3].astype(np.float32) + np.float32(self.T_cam_velo[2, 3])
        if not (z_cam > 0).any():
            raise DataError(f"{point_path}: no point lies in front of the camera under the folder's T_cam_velo "
                            f"({len(points)} points): an empty scan, or a T_cam_velo that is not LiDAR → camera "
                            "in metres")
        return Frame(
            image=image,
            points=points,
            K=self.K.copy(),
            T_cam_velo=self.T_cam_velo.copy(),
            frame_id=self.frame_ids[index],
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, image_size={self.image_size})"
