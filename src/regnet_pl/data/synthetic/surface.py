"""What a ray hit: point, normal, material and face coordinates of the nearest surface, per hit ray.

Hits are sorted by material, so that every material (and every primitive type within it) is one
contiguous slice: textures then work on views instead of gathering and scattering. Per-hit arrays
are component-major (k × n), which broadcasts against per-hit scalars (n,).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regnet_pl.data.synthetic.raycast import BOX, CYLINDER, GROUND, SPHEROID
from regnet_pl.data.synthetic.scene import Mat, Primitives, Street


@dataclass
class Surface:
    """n hits in material order (street frame, metres; all float32 unless stated).

    order: n int, position of each sorted hit in the caller's hit list. t: n ray parameters.
    point: 3×n hit points. normal: 3×n unit outward normals. mat: n int (``Mat``).
    face: n int (boxes: 0/1/2 = the box axis of the face hit; cylinders: 0 side, 2 top; else 0).
    uv: 2×n face coordinates (boxes: along the face, and up from the box bottom (top faces: local x, y
    from the corner); cylinders: around and up). local: 3×n hit point in the object's own frame.
    color: 3×n the object's linear albedo. style: 4×n its texture parameters. half: 3×n its size.
    oid: n int, a stable id of the object (kind << 28 | index), to vary textures per object.
    """

    order: np.ndarray
    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    mat: np.ndarray
    face: np.ndarray
    uv: np.ndarray
    local: np.ndarray
    color: np.ndarray
    style: np.ndarray
    half: np.ndarray
    oid: np.ndarray
    bounds: np.ndarray  # len(Mat) + 1 slice boundaries: material m is [bounds[m], bounds[m + 1])

    def of(self, mat: Mat) -> slice:
        """The slice of the hits on material ``mat``."""
        return slice(int(self.bounds[mat]), int(self.bounds[mat + 1]))


def ground_material(x: np.ndarray, y: np.ndarray, street: Street) -> np.ndarray:
    """ROAD on the carriageway and the cross streets, YARD elsewhere (the sidewalks are boxes above it)."""
    on_road = np.abs(y) <= street.road_half_width
    cs = street.cross_streets
    if len(cs):
        i = np.searchsorted(cs[:, 0], x, "right") - 1
        on_road |= (i >= 0) & (x < cs[np.clip(i, 0, None), 1])
    return np.where(on_road, int(Mat.ROAD), int(Mat.YARD))


def _columns(p: Primitives) -> np.ndarray:
    """15×N float32 per-object table: color 0-2, style 3-6, size 7-9, center 10-12, cos/sin yaw 13-14."""
    return np.ascontiguousarray(
        np.vstack([p.color.T, p.style.T, p.size.T, p.center.T, np.cos(p.yaw), np.sin(p.yaw)]),
        dtype=np.float32,
    )


def surfaces(
    t: np.ndarray,
    kind: np.ndarray,
    index: np.ndarray,
    dirs: np.ndarray,
    origin: np.ndarray,
    prims: dict[int, Primitives],
    street: Street,
) -> Surface:
    """Surface data of n hits: ``t``, ``kind``, ``index`` (n each) and ray ``dirs`` (3×n) from ``origin``."""
    o = origin.astype(np.float32)[:, None]
    point = o + dirs * t
    mat = np.zeros(len(t), np.uint8)
    g = kind == GROUND
    mat[g] = ground_material(point[0, g], point[1, g], street)
    for k, p in prims.items():
        m = kind == k
        mat[m] = p.mat[index[m]]
    # (material, kind) < 128: a uint8 key, which NumPy's stable argsort sorts by radix in O(n).
    key = mat * np.uint8(8) + kind.astype(np.uint8)
    order = np.argsort(key, kind="stable")
    t, kind, index, mat, key = t[order], kind[order], index[order], mat[order].astype(np.int64), key[order]
    point = np.take(point, order, axis=1)
    n = len(t)
    normal = np.zeros((3, n), np.float32)
    face = np.zeros(n, np.int64)
    uv = np.zeros((2, n), np.float32)
    local = np.zeros((3, n), np.float32)
    attr = np.zeros((10, n), np.float32)  # the objects' colour, style and size, per hit
    color, style, half = attr[0:3], attr[3:7], attr[7:10]
    cuts = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    tables = {k: _columns(p) for k, p in prims.items()}
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        k = int(kind[a])
        sl = slice(a, b)
        if k == GROUND:
            normal[2, sl] = 1.0
            local[:, sl] = point[:, sl]
            continue
        cols = np.take(tables[k], index[sl], axis=1)
        attr[:, sl] = cols[0:10]
        q = point[:, sl] - cols[10:13]
        if k == BOX:
            c, s = cols[13], cols[14]
            lx, ly, lz = c * q[0] + s * q[1], c * q[1] - s * q[0], q[2]
            hx, hy, hz = half[:, sl]
            rx, ry, rz = np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz
            ax = np.where(rx >= ry, np.where(rx >= rz, 0, 2), np.where(ry >= rz, 1, 2))
            nx = np.where(ax == 0, np.sign(lx), 0.0)
            ny = np.where(ax == 1, np.sign(ly), 0.0)
            normal[0, sl], normal[1, sl], normal[2, sl] = (
                c * nx - s * ny,
                s * nx + c * ny,
                np.where(ax == 2, np.sign(lz), 0.0),
            )
            face[sl] = ax
            uv[0, sl] = np.where(ax == 0, ly + hy, lx + hx)
            uv[1, sl] = np.where(ax == 2, ly + hy, lz + hz)
            local[0, sl], local[1, sl], local[2, sl] = lx, ly, lz
        elif k == CYLINDER:
            r, top = half[0, sl], half[2, sl]
            cap = q[2] >= top - 1e-3
            normal[0, sl] = np.where(cap, 0.0, q[0] / r)
            normal[1, sl] = np.where(cap, 0.0, q[1] / r)
            normal[2, sl] = cap
            face[sl] = np.where(cap, 2, 0)
            uv[0, sl], uv[1, sl] = np.arctan2(q[1], q[0]) * r, q[2]
            local[:, sl] = q
        elif k == SPHEROID:
            grad = q / (half[:, sl] * half[:, sl])
            normal[:, sl] = grad / np.sqrt((grad * grad).sum(0))
            local[:, sl] = q
    bounds = np.searchsorted(mat, np.arange(len(Mat) + 1))
    return Surface(
        order,
        t,
        point,
        normal,
        mat,
        face,
        uv,
        local,
        color,
        style,
        half,
        (kind.astype(np.int64) << 28) | index,
        bounds,
    )
