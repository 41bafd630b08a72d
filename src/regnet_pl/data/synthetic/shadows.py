"""Sun shadows: image edges without a depth edge, as on a real street (camera only).

A surface point p is in shadow if the ray p + μ·s (s towards the sun, μ > 0) hits a box (cars,
buildings, hedges, signs, lamps), a cylinder (poles, trunks) or a spheroid (crowns, heads). Points
are binned on a 2-D grid in the street plane, aligned with the sun; each caster's shadow covers a
rectangle of bins (its footprint swept along the sun's azimuth by its height), i.e. per bin column
one contiguous run of the sorted points, so the (point, caster) pairs are built without a Python
loop over points or casters and tested in one NumPy expression per caster type.
"""

from __future__ import annotations

import numpy as np

from regnet_pl.data.synthetic.raycast import BOX, CYLINDER
from regnet_pl.data.synthetic.scene import Mat, Primitives

BIN_M = 2.0  # side of the bins the ground points are sorted into
_CHUNK = 1 << 16  # pairs per NumPy call


def _pairs(key: np.ndarray, ny: int, bx0, bx1, by0, by1) -> tuple[np.ndarray, np.ndarray]:
    """(point, caster) pairs: points (sorted by bin ``key`` = bx·ny + by) in each caster's bin rectangle."""
    ncol = np.clip(bx1 - bx0 + 1, 0, None) * (by1 >= by0)
    caster = np.repeat(np.arange(len(bx0)), ncol)
    col = bx0[caster] + np.arange(len(caster)) - np.repeat(np.cumsum(ncol) - ncol, ncol)
    # One contiguous run of sorted points per (caster, bin column).
    start = np.searchsorted(key, col * ny + by0[caster], "left")
    stop = np.searchsorted(key, col * ny + by1[caster], "right")
    count = stop - start
    run = np.repeat(np.arange(len(count)), count)
    point = start[run] + np.arange(len(run)) - np.repeat(np.cumsum(count) - count, count)
    return point, caster[run]


def in_shadow(points: np.ndarray, sun_dir: np.ndarray, prims: dict[int, Primitives]) -> np.ndarray:
    """n bool: which of the points (3×n, street frame, metres) the sun does not reach.

    prims: kind (BOX, CYLINDER, SPHEROID) → batch, as for :func:`.raycast.cast`.
    """
    n = points.shape[1]
    s = np.asarray(sun_dir, np.float64)
    if n == 0 or s[2] <= 0.02 or np.hypot(s[0], s[1]) < 1e-6:
        return np.zeros(n, bool)
    # Bins in sun-aligned ground coordinates: a grows along the shadows, b across them, so that a
    # caster's shadow (its footprint swept along a) fills its bin rectangle.
    u = -s[:2] / np.hypot(s[0], s[1])
    along = np.hypot(s[0], s[1]) / s[2]  # shadow length per metre of height

    def ab(x, y):
        return x * u[0] + y * u[1], -x * u[1] + y * u[0]

    pa, pb = ab(points[0].astype(np.float64), points[1].astype(np.float64))
    ia, ib = np.floor(pa / BIN_M).astype(np.int64), np.floor(pb / BIN_M).astype(np.int64)
    a0, b0 = ia.min(), ib.min()
    na, nb = int(ia.max() - a0) + 1, int(ib.max() - b0) + 1
    key = (ia - a0) * nb + (ib - b0)
    order = np.argsort(key)
    key, sorted_points = key[order], np.ascontiguousarray(points[:, order])
    z_lo = float(points[2].min())
    shadow = np.zeros(n, bool)
    with np.errstate(divide="ignore", over="ignore"):  # ±inf for a component of 0
        inv_s = (1.0 / s).astype(np.float32)
    for kind, batch in prims.items():
        casters = batch.mat != Mat.SIDEWALK  # a kerb's own shadow is a few centimetres
        aligned = np.abs(np.sin(batch.yaw)) < 1e-9
        groups = (
            [(kind, casters)] if kind != BOX else [("aligned", casters & aligned), (BOX, casters & ~aligned)]
        )
        for test, mask in groups:
            idx = np.flatnonzero(mask)
            if len(idx) == 0:
                continue
            c, h, yaw = batch.center[idx], batch.size[idx], batch.yaw[idx]
            # Footprint corners (boxes: turned by yaw; cylinders, spheroids: their square) in (a, b).
            cy, sy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            lx, ly = h[:, :1] * np.array([[-1, -1, 1, 1]]), h[:, 1:2] * np.array([[-1, 1, -1, 1]])
            ca, cb = ab(c[:, :1] + cy * lx - sy * ly, c[:, 1:2] + sy * lx + cy * ly)
            top = c[:, 2] + h[:, 2] - z_lo  # boxes, spheroids: centre + half; cylinders: bottom + height
            lo_a, hi_a = ca.min(1), ca.max(1) + along * np.maximum(top, 0)
            bx0 = np.clip(np.floor(lo_a / BIN_M) - a0, 0, None).astype(np.int64)
            bx1 = np.clip(np.floor(hi_a / BIN_M) - a0, None, na - 1).astype(np.int64)
            by0 = np.clip(np.floor(cb.min(1) / BIN_M) - b0, 0, None).astype(np.int64)
            by1 = np.clip(np.floor(cb.max(1) / BIN_M) - b0, None, nb - 1).astype(np.int64)
            pt, obj = _pairs(key, nb, bx0, bx1, by0, by1)
            if len(pt) == 0:
                continue
            if test == "aligned":
                table = np.vstack([(c - h).T, (c + h).T])
            elif test == BOX:
                # Sun direction and its inverse in each box's own frame.
                ds = np.stack(
                    [np.cos(yaw) * s[0] + np.sin(yaw) * s[1], np.cos(yaw) * s[1] - np.sin(yaw) * s[0]]
                )
                with np.errstate(divide="ignore"):
                    table = np.vstack([c.T, h.T, np.cos(yaw), np.sin(yaw), 1.0 / ds])
            else:
                table = np.vstack([c.T, h.T])
            with np.errstate(over="ignore"):
                table = np.ascontiguousarray(table, dtype=np.float32)
            for i in range(0, len(pt), _CHUNK):
                p, o = pt[i : i + _CHUNK], obj[i : i + _CHUNK]
                q, t = sorted_points[:, p], np.take(table, o, axis=1)
                if test == "aligned":
                    hit = _aligned_box_hit(q, inv_s, t)
                elif test == BOX:
                    hit = _box_hit(q - t[0:3], inv_s[2], t[3:])
                elif test == CYLINDER:
                    hit = _cylinder_hit(q - t[0:3], s, t[3:6])
                else:
                    hit = _spheroid_hit(q - t[0:3], s, t[3:6])
                shadow[order[p[hit]]] = True
    return shadow


def _slabs(t1: tuple[np.ndarray, ...], t2: tuple[np.ndarray, ...]) -> np.ndarray:
    """Ray meets the box ahead: per-axis slab parameters t1, t2 → max(min) <= min(max), exit ahead."""
    tn = np.maximum(np.maximum(np.minimum(t1[0], t2[0]), np.minimum(t1[1], t2[1])), np.minimum(t1[2], t2[2]))
    tf = np.minimum(np.minimum(np.maximum(t1[0], t2[0]), np.maximum(t1[1], t2[1])), np.maximum(t1[2], t2[2]))
    return (tn <= tf) & (tf > 1e-3)


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _aligned_box_hit(q: np.ndarray, inv_s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rays from q (3×m) towards the sun (1/s per axis) against axis-aligned boxes t = [lo; hi] (6×m)."""
    return _slabs(
        tuple((t[k] - q[k]) * inv_s[k] for k in range(3)),
        tuple((t[k + 3] - q[k]) * inv_s[k] for k in range(3)),
    )


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _box_hit(q: np.ndarray, inv_sz: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rays from q (3×m, relative to the centre) towards the sun against yawed boxes.

    t (7×m): half extents, cos and sin of the yaw, 1/(sun direction x, y) in the box's frame.
    """
    h, c, si, ix, iy = t[0:3], t[3], t[4], t[5], t[6]
    ox, oy = c * q[0] + si * q[1], c * q[1] - si * q[0]
    return _slabs(
        ((-h[0] - ox) * ix, (-h[1] - oy) * iy, (-h[2] - q[2]) * inv_sz),
        ((h[0] - ox) * ix, (h[1] - oy) * iy, (h[2] - q[2]) * inv_sz),
    )


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _cylinder_hit(q: np.ndarray, s: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Rays from q (3×m, relative to the axis at the bottom) towards ``s`` against upright cylinders.

    h (3×m): radius, radius, height.
    """
    a = s[0] * s[0] + s[1] * s[1]
    b = q[0] * s[0] + q[1] * s[1]
    disc = b * b - a * (q[0] * q[0] + q[1] * q[1] - h[0] * h[0])
    root = np.sqrt(disc)
    t1, t2 = (-b - root) / a, (-b + root) / a
    # Heights along the ray while inside the infinite cylinder, against [0, height].
    z1, z2 = q[2] + t1 * s[2], q[2] + t2 * s[2]
    return (disc >= 0) & (t2 > 1e-3) & (z2 >= 0) & (z1 <= h[2])


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _spheroid_hit(q: np.ndarray, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rays from q (3×m, relative to the centre) towards ``s`` against vertical spheroids (radii 3×m)."""
    k = r[0] / r[2]
    oz, dz = q[2] * k, s[2] * k
    a = s[0] * s[0] + s[1] * s[1] + dz * dz
    b = q[0] * s[0] + q[1] * s[1] + oz * dz
    cc = q[0] * q[0] + q[1] * q[1] + oz * oz - r[0] * r[0]
    disc = b * b - a * cc
    far = (-b + np.sqrt(disc)) / a
    return (disc >= 0) & (far > 1e-3)
