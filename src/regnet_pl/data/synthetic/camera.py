"""A rectified pinhole camera: ray-cast, textured, sun-and-sky shaded, with optics blur and sensor noise.

Camera frame: x right, y down, z forward (OpenCV / KITTI rectified), metres; pixel centres at integer
(u, v), u = fx·x/z + cx, v = fy·y/z + cy. The output is H×W×3 uint8 RGB (sRGB-like gamma).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from regnet_pl.data.synthetic.raycast import MISS, RayGrid, cast, pinhole_bounds
from regnet_pl.data.synthetic.scene import Lighting, Mat, Primitives, Street
from regnet_pl.data.synthetic.shadows import in_shadow
from regnet_pl.data.synthetic.surface import surfaces
from regnet_pl.data.synthetic.textures import albedo, features, noise2

MAX_DEPTH_M = 400.0  # beyond this only the ground plane and the sky are drawn, fading into haze
_TILE = (8, 16)
READ_NOISE = 1.2 / 255  # std of the additive sensor noise, in output units
SHOT_NOISE = 0.012  # std of the signal-dependent noise at full scale
BLUR_SIGMA_PX = 0.55  # optics: a touch of blur, as in KITTI's images


@dataclass(frozen=True)
class _Rays:
    """Per camera (K, size): pixel rays in the camera frame, tiled and flat, and per-pixel constants."""

    grid: RayGrid  # camera-frame directions (z = 1), tiled
    dirs: np.ndarray  # 3×(H·W) the same, row-major pixel order
    length: np.ndarray  # H·W, |direction|: depth → distance
    vignette: np.ndarray  # H×W


@lru_cache(maxsize=2)  # ~15 MB each; drives (one rig each) are rendered one after the other
def _pixel_rays(K_key: tuple[float, ...], size: tuple[int, int]) -> _Rays:
    fx, _, cx, _, fy, cy = K_key[:6]
    height, width = size
    u = ((np.arange(width) - cx) / fx).astype(np.float32)
    v = ((np.arange(height) - cy) / fy).astype(np.float32)
    d = np.empty((height, width, 3), np.float32)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    r2 = u[None, :] ** 2 + v[:, None] ** 2
    vignette = (1.0 / (1.0 + 0.35 * r2) ** 2).astype(np.float32)  # natural vignetting, cos⁴-like
    return _Rays(
        RayGrid.from_dirs(d, _TILE),
        np.ascontiguousarray(d.reshape(-1, 3).T),
        np.sqrt(1.0 + r2).ravel().astype(np.float32),
        vignette,
    )


_GAMMA_LUT = (np.linspace(0.0, 1.0, 4096, dtype=np.float32) ** (1 / 2.2)).astype(np.float32)


def _sky(d: np.ndarray, light: Lighting) -> np.ndarray:
    """3×n linear radiance of the sky along unit directions ``d`` (3×n, street frame)."""
    e = np.clip(d[2], 0.0, 1.0)
    col = light.sky_horizon[:, None] + (light.sky_zenith - light.sky_horizon)[:, None] * np.sqrt(e)
    cos_sun = np.clip(light.sun_dir.astype(np.float32) @ d, 0.0, 1.0)
    col = col + light.sun_color[:, None] * (2.0 * cos_sun**400 + 0.25 * cos_sun**8) * (1 - light.clouds)
    if light.clouds > 0:
        h = np.maximum(d[2], 0.03)
        cx, cy = d[0] / h * 0.6, d[1] / h * 0.6
        density = np.clip((noise2(cx, cy, 21) * 0.7 + noise2(cx * 3, cy * 3, 22) * 0.3 - 0.45) * 3.0, 0, 1)
        density = density * light.clouds
        col = col * (1 - density) + (light.sky_horizon * 1.1)[:, None] * density
    return col.astype(np.float32)


def _cast(prims: dict[int, Primitives], K: np.ndarray, size: tuple[int, int], T_street_cam: np.ndarray):
    """(camera rays, R street←camera float32, t, kind, index per pixel in row-major order)."""
    R = T_street_cam[:3, :3]
    rays = _pixel_rays(tuple(np.asarray(K, np.float64).ravel().tolist()), tuple(size))
    grid = rays.grid.rotated(R)
    hits = cast(grid, pinhole_bounds(K, R.T, size), prims, T_street_cam[:3, 3], MAX_DEPTH_M)
    t = grid.untile(hits.t).ravel()
    kind = grid.untile(hits.kind).ravel()
    index = grid.untile(hits.index).ravel()
    return rays, R.astype(np.float32), t, kind, index


def depth_material(
    prims: dict[int, Primitives],
    street: Street,
    K: np.ndarray,
    size: tuple[int, int],
    T_street_cam: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """What each pixel sees: (H×W float32 depth along the optical axis, metres, inf = sky; H×W ``Mat``)."""
    rays, R, t, kind, index = _cast(prims, K, size, T_street_cam)
    mat = np.full(t.shape, int(Mat.SKY), np.int64)
    sel = np.flatnonzero(kind != MISS)
    surf = surfaces(
        t[sel], kind[sel], index[sel], R @ np.take(rays.dirs, sel, axis=1), T_street_cam[:3, 3], prims, street
    )
    mat[sel[surf.order]] = surf.mat
    return np.where(kind == MISS, np.inf, t).astype(np.float32).reshape(size), mat.reshape(size)


def render(
    prims: dict[int, Primitives],
    street: Street,
    light: Lighting,
    K: np.ndarray,
    size: tuple[int, int],
    T_street_cam: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """The H×W×3 uint8 RGB image of a camera with intrinsics ``K`` at pose ``T_street_cam`` (cam → street)."""
    height, width = size
    origin = T_street_cam[:3, 3]
    rays, R, t, kind, index = _cast(prims, K, size, T_street_cam)
    length, vignette = rays.length, rays.vignette
    rgb = np.empty((3, height * width), np.float32)

    sel = np.flatnonzero(kind != MISS)
    surf = surfaces(t[sel], kind[sel], index[sel], R @ np.take(rays.dirs, sel, axis=1), origin, prims, street)
    sel = sel[surf.order]
    alb, emit = albedo(surf, features(surf, street), street)
    n = surf.normal
    sun = np.clip(light.sun_dir.astype(np.float32) @ n, 0.0, None)
    if light.clouds < 1.0:  # an overcast sky casts no hard shadows
        lit = np.flatnonzero(sun > 0)
        # Shadow rays start 2 cm off the surface, so that no surface shadows itself.
        sun[lit[in_shadow(surf.point[:, lit] + 0.02 * n[:, lit], light.sun_dir, prims)]] = 0.0
    # Sky light from the upper hemisphere, and a little contact darkening of walls near the ground.
    sky = 0.55 + 0.45 * n[2]
    contact = 1.0 - 0.35 * np.exp(-np.maximum(surf.point[2], 0.0) / 0.25) * (np.abs(n[2]) < 0.5)
    keep = np.exp(-(surf.t * length[sel]) / light.haze_m)
    for c in range(3):
        # (albedo · irradiance + emission) fading into the horizon's haze with distance.
        lit = (light.sun_color[c] * sun + light.sky_ambient[c] * sky) * contact
        rgb[c, sel] = (alb[c] * lit + emit[c]) * keep + light.sky_horizon[c] * (1 - keep)

    miss = np.flatnonzero(kind == MISS)
    rgb[:, miss] = _sky(R @ np.take(rays.dirs, miss, axis=1) / length[miss], light)

    img = rgb.reshape(3, height, width)
    for c in range(3):
        img[c] = cv2.GaussianBlur(img[c], (0, 0), BLUR_SIGMA_PX) * (vignette * light.exposure)
    q = np.clip(img * 4095.0 + 0.5, 0, 4095).astype(np.int16)
    img = np.take(_GAMMA_LUT, q)
    # Sensor noise: triangular (sum of two uniform bytes), unit variance, read + shot noise.
    raw = np.frombuffer(rng.bytes(2 * img.size), np.uint8).reshape(2, *img.shape)
    noise = (raw[0].astype(np.float32) + raw[1] - 255.0) * np.float32(1 / 104.1)
    img += noise * np.sqrt(READ_NOISE**2 + SHOT_NOISE**2 * img)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out.transpose(1, 2, 0))
