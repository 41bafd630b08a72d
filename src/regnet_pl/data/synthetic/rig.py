# ruff: noqa: E501  (the official calibration text below keeps its own long lines)
"""Sensor rigs of the synthetic drives: KITTI's 2011_09_26 rig, a random plausible one per drive, or the
camera and mounting of a user's rig, read from its ``calib.yaml`` (:func:`file_rig`).

A rig is defined by the text of its three KITTI calibration files; every matrix used to render is
parsed back from that text, so the files written are exactly the geometry the images and scans were
made with (no rounding gap between "truth" and what a loader reads).

Frames: ``T_cam_velo`` maps LiDAR (velodyne: x forward, y left, z up) points into the rectified
camera-2 frame (x right, y down, z forward), metres, with the convention of
:mod:`regnet_pl.data.kitti`: ``T_cam_velo = [I | K⁻¹ P_rect_02[:, 3]] · R_rect_00 · [R|T]``.
``T_velo_imu`` maps IMU/GPS (OXTS: x forward, y left, z up) points into the LiDAR frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regnet_pl.data.files import check_camera
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import MAX_CAMERA_DISTANCE_M, attitude_problem, read_rig_calib
from regnet_pl.data.synthetic.scene import IMU_HEIGHT_M

# The official 2011_09_26 calibration, byte for byte (calib_time, key order and %e formatting included).
KITTI_CAM_TO_CAM = """\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_01: 1.392000e+03 5.120000e+02
K_01: 9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 2.455590e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_01: -3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02
R_01: 9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 -8.421873e-03 3.067156e-02 8.998467e-03 9.994890e-01
T_01: -5.370000e-01 4.822061e-03 -1.252488e-02
S_rect_01: 1.242000e+03 3.750000e+02
R_rect_01: 9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 4.418952e-03 -2.335503e-02 -4.210612e-03 9.997184e-01
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_02: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02
R_02: 9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03 4.570332e-03 3.389843e-03 9.999838e-01
T_02: 5.956621e-02 2.900141e-04 2.577209e-03
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_03: 1.392000e+03 5.120000e+02
K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_03: -3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02
R_03: 9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03 2.427880e-02 2.223358e-03 9.997028e-01
T_03: -4.731050e-01 5.551470e-03 -5.250882e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 -1.683901e-02 2.415116e-03 9.998553e-01
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""

KITTI_VELO_TO_CAM = """\
calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""

KITTI_IMU_TO_VELO = """\
calib_time: 25-May-2012 16:47:16
R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01
T: -8.086759e-01 3.195559e-01 -7.997231e-01
"""

# Rectified offsets of cameras 0..3 from camera 0 along x, metres (KITTI: P_rect_0i[0, 3] / fx).
_BASELINES_M = (0.0, -0.5371, 0.06217, -0.4706)
# Where a random rig may put things (uniform, per axis) around KITTI's mounting.
RANDOM_LIDAR_ROTATION_DEG = 4.0
RANDOM_LIDAR_TRANSLATION_M = 0.25
RANDOM_CAMERA_ROTATION_DEG = 1.5
RANDOM_CAMERA_TRANSLATION_M = 0.05
RANDOM_FOCAL_PX = (650.0, 800.0)
# At least the (370, 1224) crop the configs use, at most a little over KITTI's largest rectified size.
RANDOM_HEIGHT_PX = (370, 400)
RANDOM_WIDTH_PX = (1224, 1300)


def parse_calib_text(text: str, where: str) -> dict[str, np.ndarray]:
    """KITTI ``key: v v v`` text → float64 arrays of the numeric keys (non-numeric ones, e.g. calib_time, skipped)."""
    data: dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), 1):
        key, sep, value = line.partition(":")
        if not sep:
            raise ValueError(f"{where}: line {number} is not 'key: values': {line!r}")
        try:
            data[key] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue
    return data


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


@dataclass(frozen=True)
class Rig:
    """One camera-2 + HDL-64E rig, as its calibration texts and the matrices parsed from them.

    K: 3×3 rectified camera-2 intrinsics (pixels). image_size: (height, width) pixels.
    T_cam_velo: 4×4 LiDAR → rectified camera 2 (metres). T_velo_imu: 4×4 IMU → LiDAR (metres).
    """

    cam_to_cam: str
    velo_to_cam: str
    imu_to_velo: str
    K: np.ndarray
    image_size: tuple[int, int]
    T_cam_velo: np.ndarray
    T_velo_imu: np.ndarray

    @classmethod
    def from_texts(cls, cam_to_cam: str, velo_to_cam: str, imu_to_velo: str) -> Rig:
        cam = parse_calib_text(cam_to_cam, "calib_cam_to_cam.txt")
        velo = parse_calib_text(velo_to_cam, "calib_velo_to_cam.txt")
        imu = parse_calib_text(imu_to_velo, "calib_imu_to_velo.txt")
        P = cam["P_rect_02"].reshape(3, 4)
        K = P[:, :3].copy()
        offset = _rigid(np.eye(3), np.linalg.solve(K, P[:, 3]))
        R_rect = _rigid(cam["R_rect_00"], np.zeros(3))
        width, height = cam["S_rect_02"]
        return cls(
            cam_to_cam=cam_to_cam,
            velo_to_cam=velo_to_cam,
            imu_to_velo=imu_to_velo,
            K=K,
            image_size=(int(height), int(width)),
            T_cam_velo=offset @ R_rect @ _rigid(velo["R"], velo["T"]),
            T_velo_imu=_rigid(imu["R"], imu["T"]),
        )

    @property
    def T_imu_cam(self) -> np.ndarray:
        """4×4 rectified camera 2 → IMU, metres: where the camera sits on the vehicle."""
        return np.linalg.inv(self.T_cam_velo @ self.T_velo_imu)


def kitti_rig() -> Rig:
    """KITTI's 2011_09_26 rig (rectified camera 2, 1242×375, official extrinsics)."""
    return Rig.from_texts(KITTI_CAM_TO_CAM, KITTI_VELO_TO_CAM, KITTI_IMU_TO_VELO)


def _rotation(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll), radians."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _perturbation(rng: np.random.Generator, max_deg: float, max_m: float) -> np.ndarray:
    rpy = np.radians(rng.uniform(-max_deg, max_deg, 3))
    return _rigid(_rotation(rpy), rng.uniform(-max_m, max_m, 3))


def _row(key: str, values: np.ndarray | list[float]) -> str:
    return f"{key}: " + " ".join(f"{v:e}" for v in np.asarray(values, dtype=np.float64).ravel())


def random_rig(rng: np.random.Generator) -> Rig:
    """A plausible other rig: KITTI's mounting moved by a few cm..dm and degrees, another pinhole camera.

    The LiDAR moves by up to ±RANDOM_LIDAR_TRANSLATION_M / ±RANDOM_LIDAR_ROTATION_DEG per axis relative
    to the camera; the camera moves slightly on the vehicle; focal length and image size are drawn
    from KITTI-like ranges.
    """
    kitti = kitti_rig()
    height = int(rng.integers(RANDOM_HEIGHT_PX[0], RANDOM_HEIGHT_PX[1] + 1))
    width = int(rng.integers(RANDOM_WIDTH_PX[0], RANDOM_WIDTH_PX[1] + 1))
    f = float(rng.uniform(*RANDOM_FOCAL_PX))
    cx = width / 2 + float(rng.uniform(-20.0, 20.0))
    cy = height / 2 + float(rng.uniform(-15.0, 10.0))
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    T_imu_cam = kitti.T_imu_cam @ _perturbation(rng, RANDOM_CAMERA_ROTATION_DEG, RANDOM_CAMERA_TRANSLATION_M)
    T_cam_velo = kitti.T_cam_velo @ _perturbation(rng, RANDOM_LIDAR_ROTATION_DEG, RANDOM_LIDAR_TRANSLATION_M)
    T_velo_imu = np.linalg.inv(T_cam_velo) @ np.linalg.inv(T_imu_cam)
    return rig_from_matrices(K, (height, width), T_cam_velo, T_velo_imu)


def rig_from_matrices(K: np.ndarray, image_size: tuple[int, int], T_cam_velo: np.ndarray,
                      T_velo_imu: np.ndarray) -> Rig:
    """The rig of a rectified camera 2 with intrinsics K (3×3, pixels) and image_size (height, width), the LiDAR
    at T_cam_velo (LiDAR → camera, metres) and the IMU at T_velo_imu (IMU → LiDAR, metres), as KITTI texts.

    Cameras 0..3 share K and size at KITTI's baselines. The rectified projections have no y/z offsets, so
    pykitti's ``T_cam2_velo`` and :class:`~regnet_pl.data.kitti.KittiRawDrive` agree exactly.
    """
    height, width = image_size
    cam = parse_calib_text(KITTI_CAM_TO_CAM, "KITTI calib_cam_to_cam.txt")
    R_rect = _rigid(cam["R_rect_00"], np.zeros(3))
    offset2 = _rigid(np.eye(3), [_BASELINES_M[2], 0.0, 0.0])
    velo_to_cam0 = np.linalg.inv(R_rect) @ np.linalg.inv(offset2) @ T_cam_velo

    lines = ["calib_time: 01-Jan-2012 00:00:00", "corner_dist: 9.950000e-02"]
    for i, b in enumerate(_BASELINES_M):
        P = np.hstack([K, K @ np.array([[b], [0.0], [0.0]])])
        lines += [
            _row(f"S_0{i}", [width, height]),
            _row(f"K_0{i}", K),
            _row(f"D_0{i}", np.zeros(5)),
            _row(f"R_0{i}", np.eye(3)),
            _row(f"T_0{i}", [b, 0.0, 0.0]),
            _row(f"S_rect_0{i}", [width, height]),
            _row(f"R_rect_0{i}", R_rect[:3, :3]),
            _row(f"P_rect_0{i}", P),
        ]
    velo = [
        "calib_time: 01-Jan-2012 00:00:00",
        _row("R", velo_to_cam0[:3, :3]),
        _row("T", velo_to_cam0[:3, 3]),
        _row("delta_f", [0.0, 0.0]),
        _row("delta_c", [0.0, 0.0]),
    ]
    imu = ["calib_time: 01-Jan-2012 00:00:00", _row("R", T_velo_imu[:3, :3]), _row("T", T_velo_imu[:3, 3])]
    return Rig.from_texts("\n".join(lines) + "\n", "\n".join(velo) + "\n", "\n".join(imu) + "\n")


# Where a user's camera may be for the synthetic streets to show it something: above the road and near the LiDAR,
# and (data.rig.attitude_problem) looking neither at the sky nor at the asphalt, and upright. A T in cm puts the
# camera metres away, an inverted T (camera → LiDAR) rolls it on its side.
FILE_RIG_CAMERA_HEIGHT_M = (0.3, 4.0)
FILE_RIG_MAX_DISTANCE_M = MAX_CAMERA_DISTANCE_M
LIDAR_HEIGHT_M = (0.2, 5.0)  # where --lidar-height may put the LiDAR: a ground robot's to a lorry's


def check_lidar_height(lidar_height_m: object) -> None:
    """Refuse (ValueError) a LiDAR height that is not a number of metres in :data:`LIDAR_HEIGHT_M`."""
    low, high = LIDAR_HEIGHT_M
    if isinstance(lidar_height_m, bool) or not isinstance(lidar_height_m, int | float) \
            or not low <= lidar_height_m <= high:
        raise ValueError(f"lidar_height_m (--lidar-height): expected the LiDAR's height above the road in metres, "
                         f"{low:g}-{high:g}, got {lidar_height_m!r}")


def file_rig(path: Path | str, lidar_height_m: float | None = None) -> Rig:
    """The camera (K, image size) and mounting (T_cam_velo) of an own rig's ``calib.yaml``, with the LiDAR where
    KITTI's is on the car: upright, x forward, 1.73 m above the road or ``lidar_height_m``. The camera sits where
    T_cam_velo puts it, facing wherever it faces (a rear camera sees the street behind). A lens distortion in the
    file is not rendered: the images are those of the pinhole camera K that undistortion gives.
    """
    calibration = read_rig_calib(path)
    # what regnet check and the loaders refuse in the drive afterwards (a size given as width x height)
    check_camera(calibration.K, calibration.image_size, str(path), "its image_size")
    if calibration.K[0, 1] != 0:
        # the renderer's rays take fx, fy, cx, cy: the written K would disagree with the images by skew·y/fy px
        raise DataError(f"{path}: K has a skew of {calibration.K[0, 1]:g} px (K[0][1]); the synthetic camera renders "
                        "without skew: give K with 0 there (OpenCV and ROS calibrations have none)")
    T_imu_velo = np.linalg.inv(kitti_rig().T_velo_imu)
    if lidar_height_m is not None:
        check_lidar_height(lidar_height_m)
        T_imu_velo[2, 3] = lidar_height_m - IMU_HEIGHT_M  # the car's IMU stays where it is; the LiDAR moves
    rig = rig_from_matrices(calibration.K, calibration.image_size, calibration.T_cam_velo, np.linalg.inv(T_imu_velo))
    hint = "Is T_cam_velo LiDAR → camera (not its inverse), in metres, into the camera's optical frame (z forward, " \
           "x right, y down)?"
    distance = float(np.linalg.norm(calibration.T_cam_velo[:3, 3]))
    if distance > FILE_RIG_MAX_DISTANCE_M:
        raise DataError(f"{path}: T_cam_velo puts the camera {distance:.2f} m from the LiDAR, expected at most "
                        f"{FILE_RIG_MAX_DISTANCE_M:g} m. {hint}")
    T_imu_cam = rig.T_imu_cam  # the camera's axes in the car's frame (z up) are its columns
    height = IMU_HEIGHT_M + T_imu_cam[2, 3]
    low, high = FILE_RIG_CAMERA_HEIGHT_M
    if not low <= height <= high:
        lidar_height = IMU_HEIGHT_M + np.linalg.inv(rig.T_velo_imu)[2, 3]
        raise DataError(f"{path}: T_cam_velo puts the camera at a height of {height:.2f} m over the road, with the "
                        f"LiDAR at {lidar_height:.2f} m; expected "
                        f"{low:g}-{high:g} m. {hint}")
    if problem := attitude_problem(T_imu_cam[:3, :3], "the LiDAR upright"):
        raise DataError(f"{path}: {problem}. {hint}")
    return rig
