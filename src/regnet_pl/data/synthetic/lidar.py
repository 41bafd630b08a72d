"""An HDL-64E-like spinning LiDAR: 64 beams, a full 360° sweep, range noise, dropouts, reflectance.

Points are in the velodyne frame (x forward, y left, z up), metres, as KITTI's ``.bin`` files:
N×4 float32 (x, y, z, reflectance in [0, 1]), ordered ring by ring from the top beam down, each
ring by increasing azimuth from behind the vehicle. The sweep is treated as instantaneous (no
motion distortion); the range noise is along the ray, so every point keeps its beam's elevation.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from regnet_pl.data.synthetic.raycast import MISS, RayGrid, cast, spherical_bounds
from regnet_pl.data.synthetic.scene import Mat, Primitives, Street
from regnet_pl.data.synthetic.surface import surfaces
from regnet_pl.data.synthetic.textures import features, reflectance

# Upper block: 32 lasers +2° .. −8.33° (1/3° apart); lower block: 32 lasers −8.83° .. −24.8°.
BEAM_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
N_AZIMUTH = 2240  # 0.161° steps
MAX_RANGE_M = 120.0
MIN_RANGE_M = 2.0
RANGE_NOISE_M = 0.02
DROPOUT = 0.03
_TILE = (8, 32)
_AZ0 = -np.pi


@lru_cache(maxsize=1)
def beam_directions() -> np.ndarray:
    """64 × N_AZIMUTH × 3 unit ray directions in the velodyne frame; row 0 is the lowest beam.

    Each laser fires at its own fixed fraction of an azimuth step (as the HDL-64E's lasers have
    individual rotational offsets), so rings do not share azimuths exactly.
    """
    el = np.radians(BEAM_ELEVATIONS_DEG[::-1])
    offset = (np.arange(64) * 0.618034) % 1.0
    az = _AZ0 + (np.arange(N_AZIMUTH)[None, :] + offset[:, None]) * (2 * np.pi / N_AZIMUTH)
    ce = np.cos(el)[:, None]
    d = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], az.shape)], axis=-1)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=1)
def _velo_grid() -> RayGrid:
    return RayGrid.from_dirs(beam_directions().astype(np.float32), _TILE, wrap=True)


def scan(
    prims: dict[int, Primitives],
    street: Street,
    T_street_velo: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """One sweep from the LiDAR at pose ``T_street_velo`` (4×4, velodyne → street) → N×4 float32 points."""
    R = T_street_velo[:3, :3]
    origin = T_street_velo[:3, 3]
    d_velo = beam_directions()
    grid = _velo_grid().rotated(R)
    bounds = spherical_bounds(R.T, np.radians(BEAM_ELEVATIONS_DEG[::-1]), _AZ0, N_AZIMUTH)
    hits = cast(grid, bounds, prims, origin, MAX_RANGE_M + 1.0)

    t = grid.untile(hits.t)[::-1].ravel()  # top beam first
    kind = grid.untile(hits.kind)[::-1].ravel()
    index = grid.untile(hits.index)[::-1].ravel()
    d_velo = d_velo[::-1].reshape(-1, 3)
    sel = np.flatnonzero((kind != MISS) & (t <= MAX_RANGE_M) & (t >= MIN_RANGE_M))
    d_street = (d_velo[sel] @ R.T).T.astype(np.float32)

    surf = surfaces(t[sel], kind[sel], index[sel], d_street, origin, prims, street)
    refl, extra_drop = reflectance(surf, features(surf, street))
    cos_inc = np.abs((surf.normal * d_street[:, surf.order]).sum(0))
    # Back from material order to the sensor's ring-by-ring order (that of `sel`).
    back = np.empty_like(surf.order)
    back[surf.order] = np.arange(len(back))
    refl, extra_drop, cos_inc, mat = refl[back], extra_drop[back], cos_inc[back], surf.mat[back]
    r = t[sel] / MAX_RANGE_M
    # Returns fade at grazing incidence, on dark far surfaces, on far ground and through glass.
    p_drop = DROPOUT + extra_drop + 0.5 * np.clip(1 - cos_inc / 0.12, 0, 1) + 0.25 * r * r * (refl < 0.15)
    p_drop += 0.05 * r * (mat <= Mat.YARD)
    keep = rng.random(len(r)) >= p_drop
    rays = sel[keep]
    ranges = t[rays] + rng.normal(0.0, RANGE_NOISE_M, len(rays))
    intensity = refl[keep] * (0.35 + 0.65 * cos_inc[keep]) + rng.normal(0.0, 0.02, len(rays))
    points = np.empty((len(rays), 4), np.float32)
    points[:, :3] = d_velo[rays] * ranges[:, None]
    points[:, 3] = np.round(np.clip(intensity, 0.0, 1.0), 2)  # KITTI stores steps of 0.01
    return points
