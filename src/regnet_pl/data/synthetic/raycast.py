"""Vectorised ray casting of one ray origin against batches of boxes, cylinders and spheroids.

The rays of a sensor form a 2-D grid (camera: pixel rows × columns; LiDAR: beams × azimuth steps),
stored tile by tile. Each object's bounding box is mapped to the grid rows and columns it can cover
(the sensor's ``bounds`` function), and only the (tile, object) pairs that can intersect are tested:
one NumPy expression per primitive type over many pairs at once, with object parameters
broadcast along the rays of a tile. The nearest hit per ray wins (a depth buffer of ``t``), so
occlusion is exact for both sensors.

Coordinates are relative to the ray origin (street axes, metres, float32): ``t`` is the ray
parameter, i.e. range for unit directions, depth for camera rays with z_cam = 1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from regnet_pl.data.synthetic.scene import Primitives

MISS, GROUND, BOX, CYLINDER, SPHEROID = 0, 1, 2, 3, 4
# Ray tests per NumPy call: 64k, so that the temporaries stay in the CPU's L2 cache.
_ELEMENTS_PER_CHUNK = 1 << 16
_EPS = 1e-3  # metres: hits nearer than this are self-hits / the origin inside an object

# bounds(center N×3, half N×3, yaw N) -> (row0, row1, col0, col1), half-open grid ranges per object;
# columns may run past either end of the grid when it wraps around (LiDAR azimuth).
Bounds = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


@dataclass
class RayGrid:
    """Ray directions of one sensor, tile-major: ``dirs`` is 3 × n_tiles × (tile_h·tile_w), float32."""

    rows: int
    cols: int
    tile: tuple[int, int]
    dirs: np.ndarray
    wrap: bool

    def rotated(self, R: np.ndarray) -> RayGrid:
        """The same rays turned by the 3×3 rotation ``R`` (e.g. sensor → street)."""
        dirs = (R.astype(np.float32) @ self.dirs.reshape(3, -1)).reshape(self.dirs.shape)
        return RayGrid(self.rows, self.cols, self.tile, dirs, self.wrap)

    @cached_property
    def inverse(self) -> np.ndarray:
        """1 / dirs (±inf where a component is 0), for the slab tests of axis-aligned boxes."""
        with np.errstate(divide="ignore", over="ignore"):
            return (1.0 / self.dirs).astype(np.float32)

    @classmethod
    def from_dirs(cls, dirs: np.ndarray, tile: tuple[int, int], wrap: bool = False) -> RayGrid:
        """Grid from rows × cols × 3 directions (street axes); ``wrap``: columns form a circle."""
        rows, cols, _ = dirs.shape
        th, tw = tile
        if wrap and cols % tw:
            raise ValueError(f"a wrapping grid needs cols ({cols}) divisible by the tile width ({tw})")
        pad = np.zeros((-(-rows // th) * th, -(-cols // tw) * tw, 3), dtype=np.float32)
        pad[:rows, :cols] = dirs
        pad[rows:, :, 2] = pad[:, cols:, 2] = 1.0  # padding rays: valid directions, results discarded
        return cls(rows, cols, tile, np.ascontiguousarray(cls._tiled(pad, tile).transpose(2, 0, 1)), wrap)

    @staticmethod
    def _tiled(a: np.ndarray, tile: tuple[int, int]) -> np.ndarray:
        th, tw = tile
        R, C = a.shape[:2]
        rest = a.shape[2:]
        return (
            a.reshape(R // th, th, C // tw, tw, *rest)
            .swapaxes(1, 2)
            .reshape((R // th) * (C // tw), th * tw, *rest)
        )

    @property
    def tile_rows(self) -> int:
        return -(-self.rows // self.tile[0])

    @property
    def tile_cols(self) -> int:
        return -(-self.cols // self.tile[1])

    def untile(self, values: np.ndarray) -> np.ndarray:
        """n_tiles × T × ... tiled values → rows × cols × ... in grid order."""
        th, tw = self.tile
        rest = values.shape[2:]
        a = values.reshape(self.tile_rows, self.tile_cols, th, tw, *rest).swapaxes(1, 2)
        return a.reshape(self.tile_rows * th, self.tile_cols * tw, *rest)[: self.rows, : self.cols]


@dataclass
class Hits:
    """Nearest hit per ray (tile-major like the grid): ``t`` (inf = miss), ``kind``, ``index`` within kind."""

    t: np.ndarray
    kind: np.ndarray
    index: np.ndarray


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _box_kernel(dx, dy, dz, p):
    lx = p["c"] * dx + p["s"] * dy
    ly = p["c"] * dy - p["s"] * dx
    ix, iy, iz = 1.0 / lx, 1.0 / ly, 1.0 / dz
    a, b = p["lox"] * ix, p["hix"] * ix
    tn, tf = np.minimum(a, b), np.maximum(a, b)
    a, b = p["loy"] * iy, p["hiy"] * iy
    tn, tf = np.maximum(tn, np.minimum(a, b)), np.minimum(tf, np.maximum(a, b))
    a, b = p["loz"] * iz, p["hiz"] * iz
    tn, tf = np.maximum(tn, np.minimum(a, b)), np.minimum(tf, np.maximum(a, b))
    return np.where((tn <= tf) & (tn > _EPS), tn, np.inf).astype(np.float32, copy=False)


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _aligned_box_kernel(ix, iy, iz, p):
    # Boxes with yaw 0 or π (a box is symmetric): slabs along the street axes, no rotation.
    a, b = p["lox"] * ix, p["hix"] * ix
    tn, tf = np.minimum(a, b), np.maximum(a, b)
    a, b = p["loy"] * iy, p["hiy"] * iy
    tn, tf = np.maximum(tn, np.minimum(a, b)), np.minimum(tf, np.maximum(a, b))
    a, b = p["loz"] * iz, p["hiz"] * iz
    tn, tf = np.maximum(tn, np.minimum(a, b)), np.minimum(tf, np.maximum(a, b))
    return np.where((tn <= tf) & (tn > _EPS), tn, np.inf)


def _aligned_box_params(prims: Primitives, center: np.ndarray) -> dict[str, np.ndarray]:
    h = prims.size
    return {
        "lox": -h[:, 0] + center[:, 0],
        "hix": h[:, 0] + center[:, 0],
        "loy": -h[:, 1] + center[:, 1],
        "hiy": h[:, 1] + center[:, 1],
        "loz": -h[:, 2] + center[:, 2],
        "hiz": h[:, 2] + center[:, 2],
    }


def _box_params(prims: Primitives, center: np.ndarray) -> dict[str, np.ndarray]:
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    # Ray origin (0) in each box's own frame; the slabs are [-half, half] there.
    ox = -(c * center[:, 0] + s * center[:, 1])
    oy = -(c * center[:, 1] - s * center[:, 0])
    oz = -center[:, 2]
    h = prims.size
    return {
        "c": c,
        "s": s,
        "lox": -h[:, 0] - ox,
        "hix": h[:, 0] - ox,
        "loy": -h[:, 1] - oy,
        "hiy": h[:, 1] - oy,
        "loz": -h[:, 2] - oz,
        "hiz": h[:, 2] - oz,
    }


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _cylinder_kernel(dx, dy, dz, p):
    # Vertical cylinder, open bottom (it stands on the ground), closed top.
    a = dx * dx + dy * dy
    b = p["ox"] * dx + p["oy"] * dy
    disc = b * b - a * p["cc"]
    t = (-b - np.sqrt(disc)) / a
    z = t * dz
    side = np.where((disc >= 0) & (t > _EPS) & (z >= p["z0"]) & (z <= p["z1"]), t, np.inf)
    tc = p["z1"] / dz
    qx, qy = p["ox"] + tc * dx, p["oy"] + tc * dy
    cap = np.where((tc > _EPS) & (qx * qx + qy * qy <= p["r2"]), tc, np.inf)
    return np.minimum(side, cap).astype(np.float32, copy=False)


def _cylinder_params(prims: Primitives, center: np.ndarray) -> dict[str, np.ndarray]:
    r = prims.size[:, 0]
    ox, oy = -center[:, 0], -center[:, 1]
    return {
        "ox": ox,
        "oy": oy,
        "cc": ox * ox + oy * oy - r * r,
        "r2": r * r,
        "z0": center[:, 2],
        "z1": center[:, 2] + prims.size[:, 2],
    }


@np.errstate(all="ignore")  # inf / NaN are part of the arithmetic here
def _spheroid_kernel(dx, dy, dz, p):
    # Scale z so that the spheroid becomes a sphere of the horizontal radius.
    ez = dz * p["k"]
    a = dx * dx + dy * dy + ez * ez
    b = p["ox"] * dx + p["oy"] * dy + p["oz"] * ez
    disc = b * b - a * p["cc"]
    t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _EPS), t, np.inf).astype(np.float32, copy=False)


def _spheroid_params(prims: Primitives, center: np.ndarray) -> dict[str, np.ndarray]:
    r, k = prims.size[:, 0], prims.size[:, 0] / prims.size[:, 2]
    ox, oy, oz = -center[:, 0], -center[:, 1], -center[:, 2] * k
    return {"k": k, "ox": ox, "oy": oy, "oz": oz, "cc": ox * ox + oy * oy + oz * oz - r * r}


def bounding_box(
    kind: int, prims: Primitives, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, half extents, yaw) of a box enclosing each primitive; ``center`` relative to the origin."""
    if kind == BOX:
        return center, prims.size, prims.yaw
    if kind == CYLINDER:
        r, h = prims.size[:, 0], prims.size[:, 2]
        c = center.copy()
        c[:, 2] += h / 2
        return c, np.stack([r, r, h / 2], axis=1), np.zeros(len(r))
    return center, prims.size, np.zeros(len(center))


# kind → [(selects the objects it handles, kernel, its parameters, kernel takes 1/dirs)]
_KERNELS = {
    BOX: [
        (lambda p: np.abs(np.sin(p.yaw)) < 1e-9, _aligned_box_kernel, _aligned_box_params, True),
        (lambda p: np.abs(np.sin(p.yaw)) >= 1e-9, _box_kernel, _box_params, False),
    ],
    CYLINDER: [(lambda p: np.ones(len(p), bool), _cylinder_kernel, _cylinder_params, False)],
    SPHEROID: [(lambda p: np.ones(len(p), bool), _spheroid_kernel, _spheroid_params, False)],
}


def _tile_pairs(grid: RayGrid, r0, r1, c0, c1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tile, object, layer) of every tile an object's grid range touches, ordered by layer then tile.

    Within one layer a tile appears at most once, so a layer's depth-buffer update needs no reduction.
    """
    th, tw = grid.tile
    ntc = grid.tile_cols
    tr0, tr1 = r0 // th, -(-r1 // th)
    tc0, tc1 = c0 // tw, -(-c1 // tw)
    nr = np.clip(tr1 - tr0, 0, None)
    nc = np.clip(tc1 - tc0, 0, ntc if grid.wrap else None)
    count = nr * nc
    total = int(count.sum())
    if total == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    obj = np.repeat(np.arange(len(count)), count)
    k = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    row = tr0[obj] + k // nc[obj]
    col = tc0[obj] + k % nc[obj]
    if grid.wrap:
        col %= ntc
    tile = row * ntc + col
    order = np.argsort(tile, kind="stable")
    tile, obj = tile[order], obj[order]
    first = np.r_[True, tile[1:] != tile[:-1]]
    layer = np.arange(total) - np.maximum.accumulate(np.where(first, np.arange(total), 0))
    order = np.lexsort((tile, layer))
    return tile[order], obj[order], layer[order]


def cast(
    grid: RayGrid,
    bounds: Bounds,
    primitives: dict[int, Primitives],
    origin: np.ndarray,
    max_range: float,
) -> Hits:
    """Nearest hit of every ray from ``origin`` (street frame, metres) among ground z = 0 and ``primitives``.

    primitives: kind (BOX, CYLINDER, SPHEROID) → batch in the street frame. Objects whose bounding box
    lies beyond ``max_range`` (in ``t`` units of the grid's directions, at most) are skipped.
    """
    dz = grid.dirs[2]
    with np.errstate(divide="ignore", over="ignore"):
        zt = np.where(dz < 0, -origin[2] / dz, np.inf).astype(np.float32)
    # Depth-buffer ids: kind in the high bits, index in the low 28.
    zid = np.where(np.isfinite(zt), GROUND << 28, MISS << 28).astype(np.int32)
    T = grid.tile[0] * grid.tile[1]
    chunk = max(1, _ELEMENTS_PER_CHUNK // T)
    for kind, prims in primitives.items():
        if len(prims) == 0:
            continue
        center = prims.center - origin
        bc, bh, byaw = bounding_box(kind, prims, center)
        within = np.linalg.norm(bc, axis=1) - np.linalg.norm(bh, axis=1) < max_range
        for select, kernel, make_params, inverse in _KERNELS[kind]:
            near = np.flatnonzero(within & select(prims))
            if len(near) == 0:
                continue
            tile, obj, layer = _tile_pairs(grid, *bounds(bc[near], bh[near], byaw[near]))
            if len(tile) == 0:
                continue
            sub = Primitives(
                prims.center[near],
                prims.size[near],
                prims.yaw[near],
                prims.velocity[near],
                prims.mat[near],
                prims.color[near],
                prims.style[near],
            )
            params = {k: v.astype(np.float32) for k, v in make_params(sub, center[near]).items()}
            ids = ((kind << 28) + near).astype(np.int32)
            rays = grid.inverse if inverse else grid.dirs
            # Chunk boundaries: every layer change, and every `chunk` pairs within a layer.
            cuts = np.flatnonzero(np.r_[True, layer[1:] != layer[:-1]])
            starts = np.unique(
                np.concatenate(
                    [np.arange(a, b, chunk) for a, b in zip(cuts, np.r_[cuts[1:], len(tile)], strict=True)]
                )
            )
            for a, b in zip(starts, np.r_[starts[1:], len(tile)], strict=True):
                tl, ob = tile[a:b], obj[a:b]
                t = kernel(rays[0][tl], rays[1][tl], rays[2][tl], {k: v[ob, None] for k, v in params.items()})
                old = zt[tl]
                better = t < old
                zt[tl] = np.where(better, t, old)
                zid[tl] = np.where(better, ids[ob, None], zid[tl])
    return Hits(t=zt, kind=(zid >> 28).astype(np.int8), index=(zid & ((1 << 28) - 1)).astype(np.int64))


def pinhole_bounds(
    K: np.ndarray, R_cam_street: np.ndarray, size: tuple[int, int], near: float = 0.05
) -> Bounds:
    """Pixel ranges of boxes for a pinhole camera (K 3×3 pixels, street → camera rotation, (height, width)).

    The box is clipped at the near plane first, so boxes beside and behind the camera get exact ranges.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    height, width = size
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    edges = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])

    def bounds(center, half, yaw):
        local = signs[None] * half[:, None, :]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        pts = (
            np.stack(
                [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]],
                axis=-1,
            )
            + center[:, None, :]
        )
        q = pts @ R_cam_street.T  # N×8×3 camera frame
        a, b = q[:, edges[:, 0]], q[:, edges[:, 1]]
        za, zb = a[..., 2] - near, b[..., 2] - near
        crosses = za * zb < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(crosses, za / (za - zb), 0.0)
        cut = a + w[..., None] * (b - a)
        allp = np.concatenate([q, cut], axis=1)
        valid = np.concatenate([q[..., 2] >= near, crosses], axis=1)
        z = np.where(valid, np.maximum(allp[..., 2], near), 1.0)
        u = fx * allp[..., 0] / z + cx
        v = fy * allp[..., 1] / z + cy
        umin = np.where(valid, u, np.inf).min(1)
        umax = np.where(valid, u, -np.inf).max(1)
        vmin = np.where(valid, v, np.inf).min(1)
        vmax = np.where(valid, v, -np.inf).max(1)
        ok = valid.any(1) & (umax >= -1) & (umin <= width) & (vmax >= -1) & (vmin <= height)
        # Pixel centres are at integer coordinates; one pixel of margin against rounding.
        c0 = np.where(ok, np.clip(np.floor(np.nan_to_num(umin)) - 1, 0, width), 0).astype(np.int64)
        c1 = np.where(ok, np.clip(np.floor(np.nan_to_num(umax)) + 2, 0, width), 0).astype(np.int64)
        r0 = np.where(ok, np.clip(np.floor(np.nan_to_num(vmin)) - 1, 0, height), 0).astype(np.int64)
        r1 = np.where(ok, np.clip(np.floor(np.nan_to_num(vmax)) + 2, 0, height), 0).astype(np.int64)
        return r0, r1, c0, c1

    return bounds


def spherical_bounds(R_velo_street: np.ndarray, elevations: np.ndarray, az0: float, n_az: int) -> Bounds:
    """Beam and azimuth-column ranges of boxes for a spinning LiDAR.

    elevations: ascending beam elevations (radians), one grid row each. Column j looks at azimuth
    ``az0 + (j + δ_beam) · 2π / n_az`` (0 ≤ δ_beam < 1) in the LiDAR frame. Ranges are computed in the
    levelled frame (LiDAR heading, street z up), where boxes are upright, then widened by the LiDAR's
    tilt from vertical, which bounds the angle differences between the two frames.
    """
    step = 2 * np.pi / n_az
    psi = np.arctan2(R_velo_street[0, 1], R_velo_street[0, 0])
    tilt = float(np.arccos(np.clip(R_velo_street[2, 2], -1.0, 1.0)))
    m_el, m_az = tilt + 1e-3, 2 * tilt + 1e-3
    cp, sp = np.cos(psi), np.sin(psi)
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], dtype=np.float64)

    def bounds(center, half, yaw):
        x = cp * center[:, 0] + sp * center[:, 1]
        y = -sp * center[:, 0] + cp * center[:, 1]
        z = center[:, 2]
        yl = yaw - psi
        c, s = np.cos(yl)[:, None], np.sin(yl)[:, None]
        lx, ly = signs[None, :, 0] * half[:, None, 0], signs[None, :, 1] * half[:, None, 1]
        px, py = x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly
        az_c = np.arctan2(y, x)
        rel = np.angle(np.exp(1j * (np.arctan2(py, px) - az_c[:, None])))
        lo, hi = az_c + rel.min(1) - m_az, az_c + rel.max(1) + m_az
        # The origin in the box's own frame → distance from the z axis to the footprint.
        ox, oy = -(c[:, 0] * x + s[:, 0] * y), -(c[:, 0] * y - s[:, 0] * x)
        qx, qy = np.abs(ox) - half[:, 0], np.abs(oy) - half[:, 1]
        inside = (qx <= 0) & (qy <= 0)
        dmin = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0))
        dmax = np.hypot(px, py).max(1)
        top, bottom = z + half[:, 2], z - half[:, 2]
        el_hi = np.where(top > 0, np.arctan2(top, dmin), np.arctan2(top, dmax)) + m_el
        el_lo = np.where(bottom < 0, np.arctan2(bottom, dmin), np.arctan2(bottom, dmax)) - m_el
        r0 = np.searchsorted(elevations, el_lo, "left")
        r1 = np.searchsorted(elevations, el_hi, "right")
        c0 = np.floor((lo - az0) / step).astype(np.int64) - 1
        c1 = np.floor((hi - az0) / step).astype(np.int64) + 2
        full = inside | (c1 - c0 >= n_az)
        c0 = np.where(full, 0, c0)
        c1 = np.where(full, n_az, c1)
        return r0, r1, c0, c1

    return bounds
