"""Procedural streets: one seed → one street with its objects, lighting and the ego trajectory.

Street frame (all scene coordinates): x along the street in the driving direction, y to the left,
z up, metres; the ground is z = 0 and the road is |y| <= ``road_half_width``. Objects are built
from three analytic primitive types, each held as one batch of arrays (see :mod:`.raycast`):
upright boxes turned by a yaw about z, vertical cylinders, and vertical-axis spheroids. Moving
objects carry a constant velocity; ``Primitives.at(t)`` gives their pose at time t (seconds).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np

FRAME_RATE_HZ = 10.0
# Vehicle geometry (KITTI's VW Passat): the IMU sits 0.93 m above the road, so that the LiDAR of
# KITTI's rig is at 1.73 m and camera 2 at 1.65 m.
IMU_HEIGHT_M = 0.93
GRAVITY = 9.81


class Mat(IntEnum):
    """Surface materials: they choose the texture, the LiDAR reflectance and the dropout rate."""

    SKY = 0
    ROAD = 1
    YARD = 2
    SIDEWALK = 3
    BUILDING = 4
    CAR_BODY = 5
    CAR_CABIN = 6
    WHEEL = 7
    TRUNK = 8
    CROWN = 9
    POLE = 10
    SIGN = 11
    LAMP = 12
    PEDESTRIAN = 13
    HEAD = 14
    HEDGE = 15


def srgb(*rgb: float) -> np.ndarray:
    """sRGB 0..255 → linear albedo 0..1 (the renderer shades in linear light)."""
    return (np.asarray(rgb, dtype=np.float64) / 255.0) ** 2.2


FACADE_COLORS = np.array(
    [
        srgb(*c)
        for c in [
            (222, 210, 185),
            (240, 236, 226),
            (196, 190, 182),
            (168, 92, 70),
            (214, 190, 140),
            (176, 170, 160),
            (232, 218, 170),
            (150, 140, 130),
            (205, 170, 150),
            (120, 118, 115),
        ]
    ]
)
CAR_COLORS = np.array(
    [
        srgb(*c)
        for c in [
            (235, 235, 235),
            (25, 25, 28),
            (170, 172, 175),
            (95, 98, 102),
            (150, 20, 25),
            (30, 55, 120),
            (40, 70, 50),
            (200, 180, 140),
            (220, 220, 215),
            (60, 60, 65),
        ]
    ]
)
CLOTH_COLORS = np.array(
    [
        srgb(*c)
        for c in [
            (30, 30, 40),
            (60, 60, 70),
            (150, 30, 30),
            (40, 60, 120),
            (200, 200, 190),
            (90, 70, 50),
            (30, 90, 60),
            (180, 150, 60),
        ]
    ]
)
SIGN_COLORS = np.array([srgb(*c) for c in [(20, 60, 160), (200, 20, 20), (240, 240, 240), (240, 200, 0)]])


@dataclass
class Primitives:
    """A batch of one primitive type (all arrays share the first dimension N; float64, street frame).

    center: N×3 (boxes, spheroids: the centre; cylinders: x, y and the z of the bottom).
    size: N×3 (boxes: half extents in the box's own x, y, z; cylinders: radius, radius, height;
    spheroids: horizontal radius, horizontal radius, vertical radius).
    yaw: N, radians about z (boxes only; others 0). velocity: N×2 m/s in x, y.
    mat: N int (``Mat``). color: N×3 linear albedo. style: N×4 material-specific texture parameters
    (buildings: floor height, window pitch, window width, ground-floor height; signs: border colour,
    facing ±1 along the box x axis; pedestrians: trouser colour, hip height; sidewalks: tile size).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    mat: np.ndarray
    color: np.ndarray
    style: np.ndarray

    def __len__(self) -> int:
        return len(self.center)

    def at(self, t: float) -> Primitives:
        """The batch at time ``t`` seconds (moving objects advanced along their velocity)."""
        center = self.center.copy()
        center[:, :2] += self.velocity * t
        return replace(self, center=center)


class _Builder:
    """Collects one primitive type during scene generation (Python lists; converted once)."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(
        self, center, size, mat: Mat, color, style=(0.0, 0.0, 0.0, 0.0), yaw: float = 0.0, velocity=(0.0, 0.0)
    ) -> None:
        self.rows.append((center, size, yaw, velocity, int(mat), color, style))

    def build(self) -> Primitives:
        if not self.rows:
            z3 = np.zeros((0, 3))
            return Primitives(
                z3, z3, np.zeros(0), np.zeros((0, 2)), np.zeros(0, np.int64), z3, np.zeros((0, 4))
            )
        cols = list(zip(*self.rows, strict=True))
        return Primitives(
            center=np.array(cols[0], dtype=np.float64).reshape(-1, 3),
            size=np.array(cols[1], dtype=np.float64).reshape(-1, 3),
            yaw=np.array(cols[2], dtype=np.float64),
            velocity=np.array(cols[3], dtype=np.float64).reshape(-1, 2),
            mat=np.array(cols[4], dtype=np.int64),
            color=np.array(cols[5], dtype=np.float64).reshape(-1, 3),
            style=np.array(cols[6], dtype=np.float64).reshape(-1, 4),
        )


@dataclass(frozen=True)
class Street:
    """The road surface: lanes, markings, kerbs and the cross streets (street frame, metres)."""

    road_half_width: float
    lane_width: float
    lanes_each_way: int
    parking: bool
    kerb_height: float
    sidewalk_width: float
    marking_width: float
    dash_on: float
    dash_period: float
    centre_solid: bool
    # K×2 [x_start, x_end) of side streets crossing the main one; K×2 x ranges of zebra crossings.
    cross_streets: np.ndarray
    crosswalks: np.ndarray
    yard_grass: bool
    asphalt: np.ndarray  # linear albedo
    sidewalk: np.ndarray
    yard: np.ndarray

    def lane_center(self, lane: int) -> float:
        """y of driving lane ``lane``: 0 = the right-most lane of the driving direction, then leftwards."""
        return -(self.lanes_each_way - lane - 0.5) * self.lane_width


@dataclass(frozen=True)
class Lighting:
    """Sun and sky of one drive. sun_dir: unit 3-vector towards the sun, street frame."""

    sun_dir: np.ndarray
    sun_color: np.ndarray
    sky_ambient: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    haze_m: float  # distance at which 63 % of the colour is haze
    clouds: float  # 0 clear .. 1 overcast
    exposure: float


@dataclass(frozen=True)
class Trajectory:
    """The ego vehicle's IMU pose as smooth functions of time (street frame).

    x(t) = v0·t + (a/w)(cos φ − cos(w t + φ)) (speed v0 + a sin(w t + φ)); y(t) = lane + A sin(ω t + ψ);
    heading = direction of travel; small sinusoidal pitch and roll from the suspension.
    """

    v0: float
    speed_amp: float
    speed_w: float
    speed_phase: float
    lane_y: float
    lat_amp: float
    lat_w: float
    lat_phase: float
    pitch_amp: float
    roll_amp: float
    body_w: float

    def position(self, t: np.ndarray) -> np.ndarray:
        """T×3 IMU position (metres) at times ``t`` (seconds)."""
        t = np.asarray(t, dtype=np.float64)
        x = self.v0 * t + self.speed_amp / self.speed_w * (
            np.cos(self.speed_phase) - np.cos(self.speed_w * t + self.speed_phase)
        )
        y = self.lane_y + self.lat_amp * np.sin(self.lat_w * t + self.lat_phase)
        return np.stack([x, y, np.full_like(t, IMU_HEIGHT_M)], axis=-1)

    def attitude(self, t: np.ndarray) -> np.ndarray:
        """T×3 (roll, pitch, yaw) radians of the IMU at times ``t``; yaw follows the velocity."""
        t = np.asarray(t, dtype=np.float64)
        vx = self.v0 + self.speed_amp * np.sin(self.speed_w * t + self.speed_phase)
        vy = self.lat_amp * self.lat_w * np.cos(self.lat_w * t + self.lat_phase)
        roll = self.roll_amp * np.sin(self.body_w * t + 1.0)
        pitch = self.pitch_amp * np.sin(1.3 * self.body_w * t)
        return np.stack([roll, pitch, np.arctan2(vy, vx)], axis=-1)

    def pose(self, t: float) -> np.ndarray:
        """4×4 IMU → street frame at time ``t`` (seconds)."""
        roll, pitch, yaw = self.attitude(np.array([t]))[0]
        T = np.eye(4)
        T[:3, :3] = rotation_rpy(roll, pitch, yaw)
        T[:3, 3] = self.position(np.array([t]))[0]
        return T


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll) (OXTS / pykitti convention), radians."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass
class Scene:
    """Everything of one drive that does not depend on the sensor rig."""

    street: Street
    lighting: Lighting
    trajectory: Trajectory
    boxes: Primitives
    cylinders: Primitives
    spheroids: Primitives
    heading_enu: float  # street x axis, radians counter-clockwise from east
    origin_lla: tuple[float, float, float]  # GPS of the first OXTS packet: latitude°, longitude°, altitude m

    def at(self, t: float) -> tuple[Primitives, Primitives, Primitives]:
        """(boxes, cylinders, spheroids) at time ``t`` seconds."""
        return self.boxes.at(t), self.cylinders.at(t), self.spheroids.at(t)


def _free(x: float, taken: list[tuple[float, float]], margin: float) -> bool:
    return all(x < a - margin or x > b + margin for a, b in taken)


def _in_any(x0: float, x1: float, intervals: np.ndarray) -> bool:
    return bool(np.any((x1 > intervals[:, 0]) & (x0 < intervals[:, 1]))) if len(intervals) else False


def _add_car(
    boxes: _Builder,
    rng: np.random.Generator,
    x: float,
    y: float,
    heading: float,
    velocity: tuple[float, float],
) -> None:
    """A car as body, cabin and four wheels (boxes turned by ``heading``)."""
    van = rng.random() < 0.15
    length = rng.uniform(4.6, 5.2) if van else rng.uniform(3.8, 4.9)
    width = rng.uniform(1.75, 1.95) if van else rng.uniform(1.68, 1.88)
    body_top = rng.uniform(1.05, 1.2) if van else rng.uniform(0.9, 1.05)
    roof = rng.uniform(1.8, 2.0) if van else rng.uniform(1.38, 1.52)
    color = CAR_COLORS[rng.integers(len(CAR_COLORS))] * rng.uniform(0.85, 1.1)
    c, s = np.cos(heading), np.sin(heading)

    def part(dx: float, dy: float, z0: float, z1: float, hx: float, hy: float, mat: Mat, col, style) -> None:
        boxes.add(
            (x + c * dx - s * dy, y + s * dx + c * dy, (z0 + z1) / 2),
            (hx, hy, (z1 - z0) / 2),
            mat,
            col,
            style,
            yaw=heading,
            velocity=velocity,
        )

    part(0.0, 0.0, 0.3, body_top, length / 2, width / 2, Mat.CAR_BODY, color, (body_top - 0.3, 0, 0, 0))
    cabin = length * (0.8 if van else rng.uniform(0.5, 0.6))
    part(
        -length * (0.05 if van else 0.08),
        0.0,
        body_top,
        roof,
        cabin / 2,
        width / 2 - 0.07,
        Mat.CAR_CABIN,
        color,
        (roof - body_top, 0, 0, 0),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            part(
                sx * (length / 2 - 0.8),
                sy * (width / 2 - 0.12),
                0.0,
                0.64,
                0.32,
                0.11,
                Mat.WHEEL,
                srgb(20, 20, 22),
                (0, 0, 0, 0),
            )


TRAFFIC = ("light", "heavy")
HEAVY_SHARE = 0.3  # of the vehicles in heavy traffic that are lorries or buses
MAX_CAR_M, MAX_LORRY_M, MAX_VEHICLE_M = 5.2, 10.0, 12.5  # the longest van, lorry and bus
TRUCK_COLORS = np.array([srgb(*c) for c in [(235, 235, 232), (200, 40, 35), (40, 70, 140), (225, 185, 40),
                                            (90, 95, 100), (30, 100, 60)]])


def _add_truck(
    boxes: _Builder,
    rng: np.random.Generator,
    x: float,
    y: float,
    heading: float,
    velocity: tuple[float, float],
    parked: bool = False,
) -> float:
    """A lorry (cab + cargo box) or a bus (one long glazed body) as boxes turned by ``heading``; → its length.

    Both stand 3-4 m tall beside the ego car, where the LiDAR's rings meet their sides instead of the road.
    ``y``: the vehicle's centre line; ``parked``: the kerb it stands against instead (a delivery lorry, no
    bus, narrow enough to leave 10 cm to a lorry in the next lane)."""
    bus = not parked and rng.random() < 0.35
    length = rng.uniform(10.5, MAX_VEHICLE_M) if bus else rng.uniform(6.5, MAX_LORRY_M)
    width = rng.uniform(2.2, 2.3) if parked else rng.uniform(2.4, 2.55)
    if parked:
        y = np.sign(y) * (abs(y) - width / 2 - 0.02)
    top = rng.uniform(2.9, 3.2) if bus else rng.uniform(3.2, 4.0)
    color = TRUCK_COLORS[rng.integers(len(TRUCK_COLORS))] * rng.uniform(0.85, 1.1)
    c, s = np.cos(heading), np.sin(heading)

    def part(dx: float, z0: float, z1: float, hx: float, hy: float, mat: Mat, col, style, dy: float = 0.0) -> None:
        boxes.add((x + c * dx - s * dy, y + s * dx + c * dy, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2), mat, col,
                  style, yaw=heading, velocity=velocity)

    body_top = 1.15
    part(0.0, 0.45, body_top, length / 2, width / 2, Mat.CAR_BODY, color, (body_top - 0.45, 0, 0, 0))
    if bus:
        part(0.0, body_top, top, length / 2, width / 2, Mat.CAR_CABIN, color, (top - body_top, 0, 0, 0))
    else:
        cab = rng.uniform(1.9, 2.3)
        part(length / 2 - cab / 2, body_top, rng.uniform(2.7, 3.0), cab / 2, width / 2 - 0.05, Mat.CAR_CABIN, color,
             (1.6, 0, 0, 0))
        cargo = TRUCK_COLORS[rng.integers(len(TRUCK_COLORS))] * rng.uniform(0.85, 1.1)
        part(-cab / 2 - 0.1, body_top, top, (length - cab - 0.2) / 2, width / 2, Mat.CAR_BODY, cargo, (0, 0, 0, 0))
    for dx in (length / 2 - 1.6, -length / 2 + 2.0):
        for sy in (-1, 1):
            part(dx, 0.0, 1.0, 0.5, 0.14, Mat.WHEEL, srgb(20, 20, 22), (0, 0, 0, 0), dy=sy * (width / 2 - 0.16))
    return length


def _add_vehicle(boxes: _Builder, rng: np.random.Generator, heavy: bool, x: float, y: float, heading: float,
                 velocity: tuple[float, float]) -> float:
    """A car, or in heavy traffic a lorry or bus with probability HEAVY_SHARE; → its length (cars: the longest)."""
    if heavy and rng.random() < HEAVY_SHARE:
        return _add_truck(boxes, rng, x, y, heading, velocity)
    _add_car(boxes, rng, x, y, heading, velocity)
    return MAX_CAR_M


def build_scene(rng: np.random.Generator, duration_s: float, traffic: str = "light") -> Scene:
    """A random street long enough for ``duration_s`` seconds of driving, with its objects and light.

    ``traffic``: "light", cars only, 18-90 m apart (centre to centre) in each lane, half the streets with a car
    16-40 m ahead; "heavy", 30 % of the vehicles lorries or buses (parked lorries too, not under trees),
    at least 2 m apart, and always one whose rear stays 8-28 m ahead (its speed swings). "light" draws exactly what
    it drew before "heavy" existed, so its drives stay byte for byte the same."""
    if traffic not in TRAFFIC:
        raise ValueError(f"traffic: expected one of {', '.join(TRAFFIC)}, got {traffic!r}")
    heavy = traffic == "heavy"
    urban = rng.random() < 0.6
    lanes = int(rng.choice([1, 1, 2]))
    lane_w = rng.uniform(3.0, 3.5)
    parking = bool(rng.random() < 0.75)
    half = lanes * lane_w + (2.2 if parking else 0.4)
    sidewalk_w = rng.uniform(2.5, 5.0) if urban else rng.uniform(1.8, 3.0)

    traj = Trajectory(
        v0=rng.uniform(6.0, 12.0),
        speed_amp=rng.uniform(0.0, 1.2),
        speed_w=2 * np.pi / rng.uniform(8, 20),
        speed_phase=rng.uniform(0, 2 * np.pi),
        lane_y=0.0,
        lat_amp=rng.uniform(0.05, 0.3),
        lat_w=2 * np.pi / rng.uniform(5, 15),
        lat_phase=rng.uniform(0, 2 * np.pi),
        pitch_amp=np.radians(rng.uniform(0.1, 0.4)),
        roll_amp=np.radians(rng.uniform(0.1, 0.3)),
        body_w=2 * np.pi / rng.uniform(1.0, 3.0),
    )
    x_end = traj.position(np.array([duration_s]))[0, 0]
    x_lo, x_hi = -150.0, x_end + 260.0

    cross = []
    x = x_lo + rng.uniform(20, 120)
    while x < x_hi:
        w = rng.uniform(10, 16)
        cross.append((x, x + w))
        x += w + rng.uniform(70, 220)
    cross_arr = np.array(cross).reshape(-1, 2)
    crosswalks = np.array([(a - 5.0, a - 1.0) for a, _ in cross if rng.random() < 0.5]).reshape(-1, 2)

    street = Street(
        road_half_width=half,
        lane_width=lane_w,
        lanes_each_way=lanes,
        parking=parking,
        kerb_height=rng.uniform(0.1, 0.18),
        sidewalk_width=sidewalk_w,
        marking_width=rng.uniform(0.1, 0.16),
        dash_on=3.0,
        dash_period=rng.choice([6.0, 9.0, 12.0]),
        centre_solid=bool(rng.random() < 0.3),
        cross_streets=cross_arr,
        crosswalks=crosswalks,
        yard_grass=not urban or rng.random() < 0.3,
        asphalt=srgb(*(rng.uniform(75, 110) * np.array([1.0, 1.0, 1.02]))),
        sidewalk=srgb(*(rng.uniform(150, 190) * np.array([1.0, 0.98, 0.95]))),
        yard=srgb(90, 120, 60) if not urban else srgb(130, 125, 115),
    )
    ego_lane = int(rng.integers(lanes))
    traj = replace(traj, lane_y=street.lane_center(ego_lane))

    boxes, cyls, sphs = _Builder(), _Builder(), _Builder()
    kerb = street.kerb_height

    # Sidewalks (kerb = their road-side face), interrupted by the cross streets.
    edges = [x_lo, *cross_arr.ravel(), x_hi]
    for a, b in zip(edges[0::2], edges[1::2], strict=False):
        for side in (-1, 1):
            yc = side * (half + sidewalk_w / 2)
            boxes.add(
                ((a + b) / 2, yc, (kerb - 0.3) / 2),
                ((b - a) / 2, sidewalk_w / 2, (kerb + 0.3) / 2),
                Mat.SIDEWALK,
                street.sidewalk,
                (rng.uniform(0.3, 0.6), 0, 0, 0),
            )

    # Buildings along both sides.
    for side in (-1, 1):
        x = x_lo
        while x < x_hi:
            length = rng.uniform(10, 32) if urban else rng.uniform(8, 15)
            if _in_any(x - 1.0, x + length + 1.0, cross_arr):
                x += 4.0
                continue
            setback = rng.uniform(0.0, 1.5) if urban else rng.uniform(3.0, 9.0)
            depth = rng.uniform(10, 20)
            height = rng.uniform(9, 24) if urban else rng.uniform(5.5, 9.5)
            y_front = half + sidewalk_w + setback
            color = FACADE_COLORS[rng.integers(len(FACADE_COLORS))] * rng.uniform(0.85, 1.1)
            floor_h = rng.uniform(2.8, 3.4)
            # style: floor height, window pitch, window width, ground-floor height.
            style = (floor_h, rng.uniform(2.2, 3.8), rng.uniform(0.9, 1.5), rng.uniform(3.2, 4.4))
            boxes.add(
                (x + length / 2, side * (y_front + depth / 2), height / 2),
                (length / 2, depth / 2, height / 2),
                Mat.BUILDING,
                color,
                style,
            )
            if not urban and rng.random() < 0.7:
                hedge_h = rng.uniform(0.8, 1.6)
                boxes.add(
                    (x + length / 2, side * (half + sidewalk_w + 0.5), hedge_h / 2),
                    (length / 2 - 0.3, 0.35, hedge_h / 2),
                    Mat.HEDGE,
                    srgb(55, 85, 40) * rng.uniform(0.8, 1.2),
                )
            gap = (
                0.0
                if (urban and rng.random() < 0.7)
                else (rng.uniform(2, 8) if urban else rng.uniform(4, 14))
            )
            x += length + gap

    # Street furniture on the kerb side of the sidewalks: trees, lamp posts, signs.
    tree_spacing = rng.uniform(8, 16) if rng.random() < 0.75 else np.inf
    crowns: dict[int, list[tuple[float, float]]] = {-1: [], 1: []}  # x spans of the tree crowns per side
    lamp_spacing = rng.uniform(24, 36)
    for side in (-1, 1):
        taken: list[tuple[float, float]] = [tuple(c) for c in cross_arr]
        y_kerb = side * (half + 0.7)
        x = x_lo + rng.uniform(0, lamp_spacing)
        while x < x_hi:
            if _free(x, taken, 1.0):
                h = rng.uniform(6.5, 9.0)
                cyls.add((x, y_kerb, 0.0), (0.09, 0.09, h), Mat.POLE, srgb(110, 112, 115))
                arm = rng.uniform(1.2, 2.0)
                boxes.add(
                    (x, y_kerb - side * arm / 2, h - 0.05),
                    (0.05, arm / 2, 0.05),
                    Mat.POLE,
                    srgb(110, 112, 115),
                )
                boxes.add((x, y_kerb - side * arm, h - 0.15), (0.3, 0.18, 0.08), Mat.LAMP, srgb(90, 92, 95))
                taken.append((x - 0.5, x + 0.5))
            x += lamp_spacing
        x = x_lo + rng.uniform(0, 10)
        while np.isfinite(tree_spacing) and x < x_hi:
            if _free(x, taken, 2.0):
                # The crown starts at trunk_h >= 2.3 m: above the cars, and above the LiDAR's horizon.
                trunk_h = rng.uniform(2.3, 4.0)
                rh, rv = rng.uniform(1.4, 3.0), rng.uniform(1.6, 3.4)
                cyls.add(
                    (x, y_kerb, 0.0),
                    (rng.uniform(0.1, 0.22),) * 2 + (trunk_h + rv * 0.6,),
                    Mat.TRUNK,
                    srgb(85, 65, 45) * rng.uniform(0.8, 1.2),
                )
                sphs.add(
                    (x, y_kerb, trunk_h + rv),
                    (rh, rh, rv),
                    Mat.CROWN,
                    srgb(60, 100, 45) * rng.uniform(0.7, 1.3),
                    (rng.uniform(0, 100), 0, 0, 0),
                )
                taken.append((x - rh, x + rh))
                crowns[side].append((x - rh, x + rh))
            x += tree_spacing * rng.uniform(0.8, 1.2)
        x = x_lo + rng.uniform(5, 40)
        while x < x_hi:
            if _free(x, taken, 0.6):
                h = rng.uniform(2.2, 2.9)
                cyls.add((x, y_kerb, 0.0), (0.035, 0.035, h), Mat.POLE, srgb(150, 152, 155))
                size = rng.uniform(0.5, 0.8)
                color = SIGN_COLORS[rng.integers(len(SIGN_COLORS))]
                border = SIGN_COLORS[rng.integers(len(SIGN_COLORS))]
                # Signs face the traffic of their side: the right side faces the ego car (−x).
                dx = -0.05 if side < 0 else 0.05
                boxes.add(
                    (x + dx, y_kerb, h - size / 2 + 0.05),
                    (0.015, size / 2, size / 2),
                    Mat.SIGN,
                    color,
                    (*border, 1.0 if side > 0 else -1.0),
                )
                taken.append((x - 0.5, x + 0.5))
            x += rng.uniform(25, 90)

    # Parked cars in the parking lanes.
    if parking:
        for side in (-1, 1):
            x = x_lo
            y = side * (half - 1.1)
            while x < x_hi:
                length = 5.0
                # a parked lorry needs up to 10 m; heavy traffic asks for its slot before the car's, and not
                # under a tree, whose crown starts at 2.3 m
                long = (heavy and rng.random() < HEAVY_SHARE
                        and not _in_any(x - 0.5, x + 10.5, np.array(crowns[side]).reshape(-1, 2)))
                slot = 10.0 if long else length
                if (
                    rng.random() < 0.65
                    and not _in_any(x - 2, x + slot + 2, cross_arr)
                    and not _in_any(x - 2, x + slot + 2, crosswalks)
                ):
                    if long:
                        length = _add_truck(boxes, rng, x + 5.0, side * half, 0.0 if side < 0 else np.pi, (0.0, 0.0),
                                            parked=True)
                        x += 5.0 - length / 2
                    else:
                        _add_car(
                            boxes,
                            rng,
                            x + length / 2,
                            y + rng.uniform(-0.15, 0.15),
                            np.radians(rng.uniform(-2, 2)) + (0 if side < 0 else np.pi * (rng.random() < 0.5)),
                            (0.0, 0.0),
                        )
                x += length + rng.uniform(0.6, 3.0)

    # Moving cars: oncoming lanes, the other lanes of the ego direction, a car ahead in the ego lane.
    span = (x_hi - x_lo) + 14.0 * duration_s
    for lane in range(lanes):
        for oncoming in (True, False):
            if not oncoming and lane == ego_lane:
                continue
            y = -street.lane_center(lane) if oncoming else street.lane_center(lane)
            speed = -rng.uniform(7, 14) if oncoming else traj.v0 + rng.uniform(-3, 3)
            x = x_lo - (14.0 * duration_s if not oncoming else 0.0) + rng.uniform(0, 40)
            while x < x_lo + span:
                length = _add_vehicle(boxes, rng, heavy, x, y, np.pi if oncoming else 0.0, (speed, 0.0))
                # centre to centre: at least half this one, half the longest, 2 m between
                x += rng.uniform(length / 2 + MAX_VEHICLE_M / 2 + 2.0, 40) if heavy else rng.uniform(18, 90)
    if heavy:
        # its rear at least `ahead` from the IMU at every time: the ego car's speed swings close up to 2a/ω
        ahead = rng.uniform(7, 20) + 2 * traj.speed_amp / traj.speed_w
        if rng.random() < HEAVY_SHARE:
            _add_truck(boxes, rng, ahead + MAX_VEHICLE_M / 2, traj.lane_y, 0.0, (traj.v0, 0.0))
        else:
            _add_car(boxes, rng, ahead + MAX_CAR_M / 2, traj.lane_y, 0.0, (traj.v0, 0.0))
    elif rng.random() < 0.5:
        _add_car(boxes, rng, rng.uniform(16, 40), traj.lane_y, 0.0, (traj.v0, 0.0))

    # Pedestrians on the sidewalks: body box + head spheroid, walking along x or standing.
    n_ped = rng.poisson((x_hi - x_lo) / 100.0 * (5 if urban else 2))
    for _ in range(n_ped):
        side = rng.choice([-1, 1])
        x = rng.uniform(x_lo, x_hi)
        y = side * (half + rng.uniform(1.0, sidewalk_w - 0.4))
        v = (rng.choice([-1, 1]) * rng.uniform(0.8, 1.6), 0.0) if rng.random() < 0.7 else (0.0, 0.0)
        h = rng.uniform(1.55, 1.9)
        body = h - 0.24
        shirt = CLOTH_COLORS[rng.integers(len(CLOTH_COLORS))]
        legs = CLOTH_COLORS[rng.integers(len(CLOTH_COLORS))]
        boxes.add(
            (x, y, kerb + body / 2),
            (0.14, 0.23, body / 2),
            Mat.PEDESTRIAN,
            shirt,
            (*legs, kerb + 0.47 * h),
            yaw=0.0,
            velocity=v,
        )
        sphs.add(
            (x, y, kerb + h - 0.12),
            (0.1, 0.1, 0.125),
            Mat.HEAD,
            srgb(200, 160, 130) * rng.uniform(0.6, 1.1),
            velocity=v,
        )

    overcast = rng.random() < 0.3
    sun_el = np.radians(rng.uniform(15, 65))
    sun_az = rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    if overcast:
        lighting = Lighting(
            sun_dir,
            np.array([1.0, 0.98, 0.95]) * rng.uniform(0.15, 0.35),
            np.array([0.85, 0.88, 0.92]) * rng.uniform(0.8, 1.0),
            srgb(170, 175, 185),
            srgb(205, 208, 212),
            rng.uniform(250, 600),
            1.0,
            rng.uniform(1.0, 1.2),
        )
    else:
        lighting = Lighting(
            sun_dir,
            np.array([1.0, 0.95, 0.86]) * rng.uniform(0.9, 1.2),
            np.array([0.55, 0.65, 0.85]) * rng.uniform(0.45, 0.6),
            srgb(70, 120, 200),
            srgb(185, 205, 225),
            rng.uniform(500, 1500),
            rng.uniform(0.0, 0.5),
            rng.uniform(0.8, 1.0),
        )
    return Scene(
        street=street,
        lighting=lighting,
        trajectory=traj,
        boxes=boxes.build(),
        cylinders=cyls.build(),
        spheroids=sphs.build(),
        heading_enu=rng.uniform(-np.pi, np.pi),
        origin_lla=(49.0 + rng.uniform(0, 0.05), 8.38 + rng.uniform(0, 0.08), rng.uniform(110, 120)),
    )
