"""One synthetic drive: a street, a rig and a trajectory, rendered frame by frame.

Everything is a function of (seed, drive index, number of frames, rig kind, LiDAR, traffic): the street, the rig,
the LiDAR's layout and every frame's sensor noise come from their own NumPy ``SeedSequence`` streams, so
frames can be rendered in any order or in parallel with identical results, and two drives that differ only in
the LiDAR have the same street, rig and camera images.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from regnet_pl.data.synthetic import camera, lidar
from regnet_pl.data.synthetic.lidar import LidarModel, lidar_model
from regnet_pl.data.synthetic.oxts import frame_time
from regnet_pl.data.synthetic.raycast import BOX, CYLINDER, SPHEROID
from regnet_pl.data.synthetic.rig import Rig, file_rig, kitti_rig, random_rig
from regnet_pl.data.synthetic.scene import Primitives, Scene, build_scene

RIGS = ("kitti", "random")  # or a calib.yaml file (rig.file_rig)
_SCENE, _RIG, _FRAME, _LIDAR = 0, 1, 2, 3  # SeedSequence stream tags


def is_rig_file(rig: str) -> bool:
    return rig not in RIGS and rig.lower().endswith((".yaml", ".yml"))


def check_rig(rig: str) -> None:
    """Refuse (ValueError) a rig that is neither a name of :data:`RIGS` nor a ``.yaml`` file name."""
    if not isinstance(rig, str) or not (rig in RIGS or is_rig_file(rig)):
        hint = (f" (the own-rig folder? pass {Path(rig) / 'calib.yaml'})"
                if isinstance(rig, str) and (Path(rig) / "calib.yaml").is_file() else "")
        raise ValueError(f"rig: expected one of {', '.join(RIGS)} or an own rig's calib.yaml, got {rig!r}{hint}")


@dataclass(frozen=True)
class DriveSpec:
    """What determines a drive: the seed, its 0-based index, its length in frames, the rig (a name of
    :data:`RIGS` or an own rig's calib.yaml), the LiDAR
    (a name of :data:`~regnet_pl.data.synthetic.lidar.LIDARS` or a layout's YAML file) and the traffic
    (:data:`~regnet_pl.data.synthetic.scene.TRAFFIC`)."""

    seed: int
    index: int
    frames: int
    rig: str
    lidar: str = "hdl64e"
    traffic: str = "light"
    lidar_height_m: float | None = None  # with a calib.yaml rig: the LiDAR's height above the road (None: KITTI's)

    def rng(self, *stream: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.index, *stream]))


class Drive:
    """Renders the frames of a ``DriveSpec``: camera-2 image and HDL-64E scan at 10 Hz."""

    def __init__(self, spec: DriveSpec) -> None:
        check_rig(spec.rig)
        self.spec = spec

    @cached_property
    def scene(self) -> Scene:
        return build_scene(self.spec.rng(_SCENE), frame_time(self.spec.frames), self.spec.traffic)

    @cached_property
    def lidar(self) -> LidarModel:
        return lidar_model(self.spec.lidar, self.spec.rng(_LIDAR))

    @cached_property
    def rig(self) -> Rig:
        if self.spec.rig == "kitti":
            return kitti_rig()
        if self.spec.rig == "random":
            return random_rig(self.spec.rng(_RIG))
        return file_rig(self.spec.rig, self.spec.lidar_height_m)

    def poses(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(T_street_velo, T_street_cam) 4×4 sensor → street poses at frame ``k``."""
        T_street_imu = self.scene.trajectory.pose(frame_time(k))
        T_street_velo = T_street_imu @ np.linalg.inv(self.rig.T_velo_imu)
        return T_street_velo, T_street_velo @ np.linalg.inv(self.rig.T_cam_velo)

    def primitives(self, k: int) -> dict[int, Primitives]:
        """The scene's primitive batches (kind → batch) at frame ``k``."""
        boxes, cylinders, spheroids = self.scene.at(frame_time(k))
        return {BOX: boxes, CYLINDER: cylinders, SPHEROID: spheroids}

    def depth(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of frame ``k``'s image: (H×W depth in metres, inf = sky; H×W ``Mat`` material)."""
        return camera.depth_material(
            self.primitives(k), self.scene.street, self.rig.K, self.rig.image_size, self.poses(k)[1]
        )

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(H×W×3 uint8 RGB image, N×4 float32 velodyne points) of frame ``k``."""
        prims = self.primitives(k)
        T_street_velo, T_street_cam = self.poses(k)
        rng_cam, rng_lidar = (
            np.random.default_rng(s)
            for s in np.random.SeedSequence([self.spec.seed, self.spec.index, _FRAME, k]).spawn(2)
        )
        image = camera.render(
            prims,
            self.scene.street,
            self.scene.lighting,
            self.rig.K,
            self.rig.image_size,
            T_street_cam,
            rng_cam,
        )
        points = lidar.scan(prims, self.scene.street, T_street_velo, rng_lidar, self.lidar)
        return image, points
