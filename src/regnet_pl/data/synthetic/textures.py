"""Procedural textures: albedo for the camera, reflectance and dropout for the LiDAR, per material.

Textures are functions of the hit position (street frame, metres) and the face coordinates, built
from hashed value noise, so the same surface point looks the same from every frame and sensor.
They carry the image edges that have no depth edge (lane markings, windows, tiles, lights), and the
LiDAR sees the same patterns as reflectance (retro-reflective markings and signs, dark glass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regnet_pl.data.synthetic.scene import Mat, Street, srgb
from regnet_pl.data.synthetic.surface import Surface

_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _lattice(floored: np.ndarray, axis: int) -> np.ndarray:
    """Integer lattice coordinates (already floored) scrambled for one axis, uint32."""
    return np.asarray(floored).astype(np.int32).view(np.uint32) * _PRIMES[axis]


def _finish(h: np.ndarray, seed: int) -> np.ndarray:
    """Avalanche a combined lattice hash into a uniform [0, 1) float32."""
    h = h ^ np.uint32(seed * 0x9E3779B1 & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _hash(seed: int, *coords: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) float32 per integer lattice point (integer-valued arrays of one shape)."""
    h = _lattice(coords[0], 0)
    for axis, c in enumerate(coords[1:], 1):
        h = h ^ _lattice(c, axis)
    return _finish(h, seed)


def noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) with unit lattice spacing."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = (x - ix).astype(np.float32), (y - iy).astype(np.float32)
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    hx, hy = _lattice(ix, 0), _lattice(iy, 1)
    hx1, hy1 = hx + _PRIMES[0], hy + _PRIMES[1]  # lattice(i + 1), by linearity mod 2^32
    a, b = _finish(hx ^ hy, seed), _finish(hx1 ^ hy, seed)
    c, d = _finish(hx ^ hy1, seed), _finish(hx1 ^ hy1, seed)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """3-D smooth value noise in [0, 1) with unit lattice spacing."""
    ix, iy, iz = np.floor(x), np.floor(y), np.floor(z)
    f = [(v - i).astype(np.float32) for v, i in ((x, ix), (y, iy), (z, iz))]
    fx, fy, fz = (w * w * (3 - 2 * w) for w in f)
    hx, hy, hz = _lattice(ix, 0), _lattice(iy, 1), _lattice(iz, 2)
    out = np.zeros(np.shape(x), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            hxy = (hx + _PRIMES[0] * np.uint32(dx)) ^ (hy + _PRIMES[1] * np.uint32(dy))
            wxy = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
            for dz in (0, 1):
                w = wxy * (fz if dz else 1 - fz)
                out += w * _finish(hxy ^ (hz + _PRIMES[2] * np.uint32(dz)), seed)
    return out


@dataclass
class Features:
    """Per hit: sub-material masks shared by both sensors (n each, bool)."""

    marking: np.ndarray  # painted road marking
    glass: np.ndarray  # window or car glass
    light: np.ndarray  # car head/tail light or number plate (retro-reflective)
    # On the building slice: window frames and doors, cornices, an id per window pane.
    frame: np.ndarray
    cornice: np.ndarray
    window: np.ndarray


def _road_marking(x: np.ndarray, y: np.ndarray, street: Street) -> np.ndarray:
    w = street.marking_width / 2
    lw, lanes = street.lane_width, street.lanes_each_way
    dashed = (x % street.dash_period) < street.dash_on
    ay = np.abs(y)
    mark = (ay < w) & (dashed | street.centre_solid)
    for k in range(1, lanes):
        mark |= (np.abs(ay - k * lw) < w) & dashed
    edge = lanes * lw + w if street.parking else street.road_half_width - 0.3
    mark |= np.abs(ay - edge) < w
    cs = street.cross_streets
    if len(cs):
        i = np.clip(np.searchsorted(cs[:, 0], x, "right") - 1, 0, None)
        mark &= ~((x >= cs[i, 0]) & (x < cs[i, 1]))
    for a, b in street.crosswalks:
        mark |= (x >= a) & (x < b) & (ay < street.road_half_width - 0.3) & ((y % 1.0) < 0.5)
    return mark & (ay <= street.road_half_width)


def _windows(s: Surface, i: slice) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(glass, frame, cornice, window number in the building) on the building hits ``i`` (vertical faces).

    Upper floors get a grid of windows; the ground floor either shop windows and a door, or
    windows like the floors above (chosen per building).
    """
    u, v = s.uv[0, i], s.uv[1, i]
    floor_h, pitch, ww, ground = s.style[:, i]
    along = 2 * np.where(s.face[i] == 0, s.half[1, i], s.half[0, i])
    height = 2 * s.half[2, i]
    n = np.floor((along - 0.8) / pitch)
    m0 = (along - n * pitch) / 2
    du = np.abs((u - m0) % pitch - pitch / 2)
    inside_u = (u > m0) & (u < along - m0)
    shops = _hash(16, s.oid[i] & 0xFFFFFFF) < 0.5
    base = np.where(shops, ground, 0.0)
    fv = (v - base) % floor_h
    win_h = np.minimum(1.5, floor_h - 1.2)
    wall = s.face[i] != 2
    rows = wall & (v > base) & (v < height - 0.9)
    glass = rows & inside_u & (du < ww / 2) & (fv > 0.85) & (fv < 0.85 + win_h)
    frame = rows & inside_u & (du < ww / 2 + 0.08) & (fv > 0.77) & (fv < 0.93 + win_h) & ~glass
    du2 = np.abs((u - m0) % (2 * pitch) - pitch)
    shop = shops & wall & (v > 0.5) & (v < ground - 0.6) & inside_u & (du2 < 0.6 * pitch)
    door = wall & (v < 2.3) & (np.abs(u - along * 0.37) < 0.6)
    glass = (glass | shop) & ~door
    frame = (frame & ~door) | door
    cornice = wall & (np.abs(fv) < 0.12) & (v > base - 0.2)
    window = np.floor((u - m0) / pitch) * 64 + np.floor((v - base) / floor_h)
    return glass, frame, cornice, window


def features(s: Surface, street: Street) -> Features:
    """Marking, glass and light masks of all hits."""
    n = len(s.mat)
    marking, glass, light = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    r = s.of(Mat.ROAD)
    marking[r] = _road_marking(s.point[0, r], s.point[1, r], street)
    b = s.of(Mat.BUILDING)
    glass[b], frame, cornice, window = _windows(s, b)
    c = s.of(Mat.CAR_CABIN)
    u, v, hc, length = s.uv[0, c], s.uv[1, c], 2 * s.half[2, c], 2 * s.half[0, c]
    glass[c] = np.where(
        s.face[c] == 1,
        (u > 0.12) & (u < length - 0.12) & (np.abs(u - length / 2) > 0.05) & (v > 0.06) & (v < hc - 0.05),
        (s.face[c] == 0) & (np.abs(s.local[1, c]) < s.half[1, c] - 0.1) & (v > 0.05) & (v < hc - 0.05),
    )
    f = s.of(Mat.CAR_BODY)
    v, hb, ay, hy = s.uv[1, f], s.style[0, f], np.abs(s.local[1, f]), s.half[1, f]
    lamps = (v > 0.55 * hb) & (v < 0.85 * hb) & (ay > hy - 0.4) & (ay < hy - 0.05)
    plate = (ay < 0.26) & (v > 0.2) & (v < 0.32)
    light[f] = (s.face[f] == 0) & (lamps | plate)
    return Features(marking, glass, light, frame, cornice, window)


def _set(alb: np.ndarray, sl: slice, mask: np.ndarray, value: np.ndarray) -> None:
    """alb[:, sl][:, mask] = value (value: 3 or 3×mask.sum())."""
    view = alb[:, sl]
    view[:, mask] = np.asarray(value, np.float32).reshape(3, -1)


def albedo(s: Surface, feats: Features, street: Street) -> tuple[np.ndarray, np.ndarray]:
    """(albedo 3×n, emission 3×n) in linear light for the camera."""
    n = len(s.mat)
    alb = s.color.copy()
    emit = np.zeros((3, n), np.float32)
    x, y, z = s.point
    glass_tint = np.asarray([0.7, 0.8, 1.0], np.float32)[:, None]

    i = s.of(Mat.ROAD)
    grain = 0.8 + 0.35 * noise2(x[i] * 4.0, y[i] * 4.0, 1) + 0.2 * noise2(x[i] / 7.0, y[i] / 7.0, 2)
    alb[:, i] = street.asphalt[:, None] * grain
    m = feats.marking[i]
    paint = 0.8 + 0.25 * noise2(x[i][m] * 2, y[i][m] * 2, 3)
    _set(alb, i, m, srgb(225, 225, 220)[:, None] * paint)

    i = s.of(Mat.YARD)
    if street.yard_grass:
        shade = 0.6 + 0.7 * noise2(x[i] * 1.5, y[i] * 1.5, 4) * noise2(x[i] * 6, y[i] * 6, 5)
    else:
        shade = 0.85 + 0.3 * noise2(x[i] * 2, y[i] * 2, 6)
    alb[:, i] = street.yard[:, None] * shade

    i = s.of(Mat.SIDEWALK)
    ts = s.style[0, i]
    gx, gy = x[i] / ts, y[i] / ts
    grout = ((gx % 1.0) < 0.05) | ((gy % 1.0) < 0.05)
    tile = 0.88 + 0.24 * _hash(7, np.floor(gx), np.floor(gy))
    shade = np.where(s.face[i] == 2, np.where(grout, 0.7, tile), 1.2)
    shade = shade * (0.9 + 0.15 * noise2(x[i] * 3, y[i] * 3 + z[i] * 3, 8))
    alb[:, i] = street.sidewalk[:, None] * shade

    i = s.of(Mat.BUILDING)
    glass, frame, cornice, window = feats.glass[i], feats.frame, feats.cornice, feats.window
    plaster = 0.88 + 0.2 * noise2(s.uv[0, i] * 2.0, s.uv[1, i] * 2.0, 9)
    alb[:, i] *= np.where(cornice, 0.82, 1.0) * np.where(s.uv[1, i] < 0.5, 0.7, 1.0) * plaster
    roof = s.face[i] == 2
    _set(alb, i, roof, srgb(90, 80, 75)[:, None] * (0.8 + 0.4 * noise2(x[i][roof], y[i][roof], 10)))
    door = s.uv[1, i][frame] < 2.3
    _set(alb, i, frame, np.where(door, srgb(90, 60, 40)[:, None], srgb(235, 235, 230)[:, None]))
    pane = _hash(11, s.oid[i][glass] & 0xFFFFFFF, window[glass])
    curtain = pane > 0.8
    _set(
        alb,
        i,
        glass,
        np.where(curtain, srgb(200, 185, 150)[:, None], srgb(25, 32, 42)[:, None] * (0.5 + pane)),
    )
    _set(emit, i, glass, np.where(curtain, 0.0, 0.08) * glass_tint)

    i = s.of(Mat.CAR_BODY)
    alb[:, i] *= np.where(s.uv[1, i] < 0.12, 0.25, 1.0)
    lit = feats.light[i]
    front = s.local[0, i][lit] > 0
    plate = np.abs(s.local[1, i][lit]) < 0.26
    lamp = np.where(front, srgb(230, 230, 210)[:, None], srgb(180, 20, 20)[:, None])
    _set(alb, i, lit, np.where(plate, srgb(230, 230, 225)[:, None], lamp))
    _set(emit, i, lit, np.where(front & ~plate, 0.05, 0.0) * np.ones((3, 1), np.float32))

    i = s.of(Mat.CAR_CABIN)
    g = feats.glass[i]
    _set(alb, i, g, srgb(30, 35, 40))
    _set(emit, i, g, 0.06 * glass_tint * np.ones(int(g.sum()), np.float32))

    i = s.of(Mat.WHEEL)
    rim = (s.face[i] == 1) & (np.hypot(s.uv[0, i] - 0.32, s.uv[1, i] - 0.32) < 0.17)
    alb[:, i] = np.where(rim, srgb(140, 140, 145)[:, None], srgb(22, 22, 24)[:, None])

    i = s.of(Mat.TRUNK)
    alb[:, i] *= 0.7 + 0.5 * noise2(s.uv[0, i] * 10, s.uv[1, i] * 2, 12)
    for mat, freq in ((Mat.CROWN, 2.5), (Mat.HEDGE, 4.0)):
        i = s.of(mat)
        leaf = noise3(x[i] * freq, y[i] * freq, z[i] * freq, 13)
        leaf = leaf * (0.6 + 0.8 * noise3(x[i] * 9, y[i] * 9, z[i] * 9, 14))
        alb[:, i] *= 0.45 + 0.9 * leaf
    for mat in (Mat.POLE, Mat.LAMP):
        i = s.of(mat)
        alb[:, i] *= 0.9 + 0.2 * noise2(s.uv[0, i] * 3, s.uv[1, i] * 3, 15)
    i = s.of(Mat.LAMP)
    _set(alb, i, s.normal[2, i] < -0.5, srgb(235, 235, 225))

    i = s.of(Mat.SIGN)
    front = (s.face[i] == 0) & (np.sign(s.local[0, i]) == s.style[3, i])
    border = (np.abs(s.local[1, i]) > s.half[1, i] - 0.07) | (np.abs(s.local[2, i]) > s.half[2, i] - 0.07)
    alb[:, i] = np.where(front, np.where(border, s.style[:3, i], s.color[:, i]), srgb(150, 150, 150)[:, None])

    i = s.of(Mat.PEDESTRIAN)
    hip = s.style[3, i]
    alb[:, i] = np.where(z[i] < hip, s.style[:3, i], s.color[:, i])
    _set(alb, i, z[i] < hip - 0.75, srgb(25, 25, 25))
    i = s.of(Mat.HEAD)
    _set(alb, i, s.normal[2, i] > 0.3, srgb(60, 40, 25))
    return alb, emit


# LiDAR reflectance in [0, 1] at normal incidence, per material.
_REFLECTANCE = {
    Mat.ROAD: 0.1,
    Mat.YARD: 0.35,
    Mat.SIDEWALK: 0.25,
    Mat.BUILDING: 0.3,
    Mat.CAR_BODY: 0.4,
    Mat.CAR_CABIN: 0.35,
    Mat.WHEEL: 0.05,
    Mat.TRUNK: 0.3,
    Mat.CROWN: 0.45,
    Mat.POLE: 0.35,
    Mat.SIGN: 0.9,
    Mat.LAMP: 0.3,
    Mat.PEDESTRIAN: 0.25,
    Mat.HEAD: 0.3,
    Mat.HEDGE: 0.45,
}
_REFL_TABLE = np.array([_REFLECTANCE.get(Mat(k), 0.0) for k in range(len(Mat))], np.float32)


def reflectance(s: Surface, feats: Features) -> tuple[np.ndarray, np.ndarray]:
    """(reflectance at normal incidence n, extra dropout probability n) for the LiDAR."""
    refl = _REFL_TABLE[s.mat]
    refl = np.where(feats.marking, 0.55, refl)
    refl = np.where(feats.light, 0.85, refl)
    refl = np.where(feats.glass, 0.04, refl)
    # Glass mostly lets the beam through (or mirrors it away): few returns.
    dropout = np.where(feats.glass, 0.6, 0.0)
    return refl, dropout
