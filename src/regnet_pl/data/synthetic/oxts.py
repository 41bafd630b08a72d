"""OXTS (GPS/IMU) packets and timestamps of a synthetic drive, in KITTI raw's text formats.

The 30 values per packet follow KITTI's ``oxts/dataformat.txt``. Positions are chosen so that
pykitti's Mercator conversion (scale = cos(latitude of the first packet)) gives back the IMU
trajectory exactly: East-North-Up, origin at the first packet, the street's x axis heading
``Scene.heading_enu`` from east. x/y/z quantities are in the IMU's body axes, f/l/u ones in the
levelled vehicle axes (heading only); accelerations are specific forces (gravity included), as an
accelerometer measures them.
"""

from __future__ import annotations

import datetime as dt

import numpy as np

from regnet_pl.data.synthetic.scene import FRAME_RATE_HZ, GRAVITY, Scene, rotation_rpy

EARTH_RADIUS_M = 6378137.0  # pykitti's value
FIELDS = (
    "lat",
    "lon",
    "alt",
    "roll",
    "pitch",
    "yaw",
    "vn",
    "ve",
    "vf",
    "vl",
    "vu",
    "ax",
    "ay",
    "az",
    "af",
    "al",
    "au",
    "wx",
    "wy",
    "wz",
    "wf",
    "wl",
    "wu",
    "pos_accuracy",
    "vel_accuracy",
    "navstat",
    "numsats",
    "posmode",
    "velmode",
    "orimode",
)
DATAFORMAT = """\
lat:   latitude of the oxts-unit (deg)
lon:   longitude of the oxts-unit (deg)
alt:   altitude of the oxts-unit (m)
roll:  roll angle (rad),  0 = level, positive = left side up (-pi..pi)
pitch: pitch angle (rad), 0 = level, positive = front down (-pi/2..pi/2)
yaw:   heading (rad),     0 = east,  positive = counter clockwise (-pi..pi)
vn:    velocity towards north (m/s)
ve:    velocity towards east (m/s)
vf:    forward velocity, i.e. parallel to earth-surface (m/s)
vl:    leftward velocity, i.e. parallel to earth-surface (m/s)
vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)
ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)
ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)
az:    acceleration in z, i.e. in direction of vehicle top (m/s^2)
af:    forward acceleration (m/s^2)
al:    leftward acceleration (m/s^2)
au:    upward acceleration (m/s^2)
wx:    angular rate around x (rad/s)
wy:    angular rate around y (rad/s)
wz:    angular rate around z (rad/s)
wf:    angular rate around forward axis (rad/s)
wl:    angular rate around leftward axis (rad/s)
wu:    angular rate around upward axis (rad/s)
pos_accuracy:  velocity accuracy (north/east in m)
vel_accuracy:  velocity accuracy (north/east in m/s)
navstat:       navigation status (see navstat_to_string)
numsats:       number of satellites tracked by primary GPS receiver
posmode:       position mode of primary GPS receiver (see gps_mode_to_string)
velmode:       velocity mode of primary GPS receiver (see gps_mode_to_string)
orimode:       orientation mode of primary GPS receiver (see gps_mode_to_string)
"""
_H = 1e-3  # seconds, step of the central differences


def _enu_pose(scene: Scene, t: float) -> np.ndarray:
    """4×4 IMU → ENU (origin at the IMU position at t = 0)."""
    c, s = np.cos(scene.heading_enu), np.sin(scene.heading_enu)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = scene.trajectory.pose(t)
    T0 = scene.trajectory.pose(0.0)
    out = np.eye(4)
    out[:3, :3] = Rz @ T[:3, :3]
    out[:3, 3] = Rz @ (T[:3, 3] - T0[:3, 3])
    return out


def _rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (radians) of a small rotation."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    s = np.linalg.norm(w)
    return w if s < 1e-12 else w * np.arcsin(min(s, 1.0)) / s


def packet(scene: Scene, t: float) -> np.ndarray:
    """The 30 OXTS values (``FIELDS``) at time ``t`` seconds."""
    lat0, lon0, alt0 = scene.origin_lla
    scale = np.cos(np.radians(lat0))
    T, Tp, Tm = _enu_pose(scene, t), _enu_pose(scene, t + _H), _enu_pose(scene, t - _H)
    R, p = T[:3, :3], T[:3, 3]
    v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * _H)
    a = (Tp[:3, 3] - 2 * p + Tm[:3, 3]) / (_H * _H)
    w_world = _rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * _H)
    roll, pitch = scene.trajectory.attitude(np.array([t]))[0, :2]
    yaw = np.arctan2(R[1, 0], R[0, 0])
    level = rotation_rpy(0.0, 0.0, yaw)  # forward/left/up axes

    tx0 = scale * np.radians(lon0) * EARTH_RADIUS_M
    ty0 = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat0) / 2))
    lon = np.degrees((tx0 + p[0]) / (scale * EARTH_RADIUS_M))
    lat = np.degrees(2 * np.arctan(np.exp((ty0 + p[1]) / (scale * EARTH_RADIUS_M)))) - 90.0
    specific = a + np.array([0.0, 0.0, GRAVITY])
    v_flu, a_body, a_flu = level.T @ v, R.T @ specific, level.T @ specific
    w_body, w_flu = R.T @ w_world, level.T @ w_world
    return np.array(
        [
            lat,
            lon,
            alt0 + p[2],
            roll,
            pitch,
            yaw,
            v[1],
            v[0],
            *v_flu,
            *a_body,
            *a_flu,
            *w_body,
            *w_flu,
            0.05,
            0.02,
            4,
            10,
            4,
            4,
            0,
        ],
        dtype=np.float64,
    )


def format_packet(values: np.ndarray) -> str:
    """One ``oxts/data/*.txt`` line: 25 floats then 5 integers, space separated."""
    floats = " ".join(repr(float(v)) for v in values[:25])
    return floats + " " + " ".join(str(int(v)) for v in values[25:]) + "\n"


def frame_time(k: int) -> float:
    """Seconds from the start of the drive to frame ``k`` (10 Hz)."""
    return k / FRAME_RATE_HZ


def format_timestamp(date: str, start_s: int, offset_ns: int) -> str:
    """KITTI timestamp ``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` of ``date`` (YYYY_MM_DD) at start_s + offset_ns."""
    total_ns = start_s * 1_000_000_000 + offset_ns
    seconds, ns = divmod(total_ns, 1_000_000_000)
    # past midnight the next day's date (hours counted on, "24:00:00", were refused by pykitti's and any strptime)
    when = dt.datetime.strptime(date, "%Y_%m_%d") + dt.timedelta(seconds=seconds)
    return f"{when.year:04d}-{when.month:02d}-{when.day:02d} {when:%H:%M:%S}.{ns:09d}"  # %Y: "999" for 0999
