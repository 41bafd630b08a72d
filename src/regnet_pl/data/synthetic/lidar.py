"""Spinning LiDARs like the HDL-64E: beams on cones, a full 360° sweep, range noise, dropouts, reflectance.

Points are in the velodyne frame (x forward, y left, z up), metres, as KITTI's ``.bin`` files:
N×4 float32 (x, y, z, reflectance in [0, 1]), ordered ring by ring from the top beam down, each
ring by increasing azimuth from behind the vehicle. The sweep is treated as instantaneous (no
motion distortion); the range noise is along the ray, so every point keeps its beam's elevation.

Which cones: a :class:`LidarModel`, by name (:data:`LIDARS`) or from a YAML file of one's own sensor. The
beam layout is a property of the sensor that a network can learn by heart: with every drive scanned by the same
64 cones on the same flat ground, where each ring meets the road says where the LiDAR is, without the camera.
The HDL-64E in KITTI's car has its lowest beam 1.2° above the data sheet's (``hdl64e-kitti``), and
that alone moves a cascade trained on ``hdl64e`` drives by a third of a metre (docs/accuracy.md, "The LiDAR's
beam layout"). Scan the training drives with the target sensor's layout, or with ``random``, another one per
drive.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from regnet_pl.data.files import load_yaml
from regnet_pl.data.synthetic.raycast import MISS, RayGrid, cast, spherical_bounds
from regnet_pl.data.synthetic.scene import Mat, Primitives, Street
from regnet_pl.data.synthetic.surface import surfaces
from regnet_pl.data.synthetic.textures import features, reflectance

# The data sheet's HDL-64E S2. Upper block: 32 lasers +2° .. −8.33° (1/3° apart); lower block: 32 lasers
# −8.83° .. −24.8°. Top beam first.
BEAM_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])
N_AZIMUTH = 2240  # 0.161° steps
MAX_RANGE_M = 120.0
MIN_RANGE_M = 2.0  # no return closer (default; a layout file's min_range_m, e.g. for a LiDAR low on a robot)
MIN_RANGE_LIMITS_M = (0.1, 10.0)
RANGE_NOISE_M = 0.02
DROPOUT = 0.03
_TILE = (8, 32)
_AZ0 = -np.pi
_MAX_BEAMS = 256


@dataclass(frozen=True)
class LidarModel:
    """A spinning LiDAR's beam layout: each laser's elevation (degrees, top beam first, strictly descending),
    the azimuth steps of one sweep (a multiple of 32) and the range below which it returns nothing (metres)."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int = N_AZIMUTH
    min_range_m: float = MIN_RANGE_M

    def __post_init__(self) -> None:
        el = np.asarray(self.elevations_deg, dtype=np.float64)
        where = f"LiDAR {self.name!r}"
        if el.ndim != 1 or not 2 <= len(el) <= _MAX_BEAMS:
            raise ValueError(f"{where}: elevations_deg must be a list of 2..{_MAX_BEAMS} angles, got {len(el)}")
        if not np.isfinite(el).all() or np.abs(el).max() >= 60.0:
            raise ValueError(f"{where}: elevations_deg must be finite angles within ±60°")
        if not (np.diff(el) < 0).all():
            raise ValueError(f"{where}: elevations_deg must be strictly descending (top beam first)")
        steps = self.azimuth_steps
        if not isinstance(steps, int) or isinstance(steps, bool) or steps % _TILE[1] or not 320 <= steps <= 8192:
            raise ValueError(f"{where}: azimuth_steps must be a multiple of {_TILE[1]} in 320..8192, got {steps!r}")
        low, high = MIN_RANGE_LIMITS_M
        m = self.min_range_m
        if isinstance(m, bool) or not isinstance(m, int | float) or not low <= m <= high:
            raise ValueError(f"{where}: min_range_m must be a number of metres in {low:g}..{high:g}, got {m!r}")

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def record(self) -> dict:
        """What a drive's manifest says of its LiDAR (JSON)."""
        record = {"name": self.name, "elevations_deg": [float(e) for e in self.elevations_deg],
                  "azimuth_steps": self.azimuth_steps}
        if self.min_range_m != MIN_RANGE_M:  # the manifests of drives written before it could be chosen stay equal
            record["min_range_m"] = float(self.min_range_m)
        return record


HDL64E = LidarModel("hdl64e", tuple(BEAM_ELEVATIONS_DEG.tolist()))
# KITTI's HDL-64E as its scans show it: the ground returns of the KITTI raw sample (../shared/data), ring by
# ring from the bottom, put the lower block at −8.9° .. −23.6° (tests/test_synthetic.py measures it), its lowest
# beam 1.2° above the data sheet's. The upper block meets the road within 25 m only down to −3.1°, where it is
# within 0.06° of the data sheet's; its top, +2°, is the data sheet's.
HDL64E_KITTI = LidarModel(
    "hdl64e-kitti", tuple(np.concatenate([np.linspace(2.0, -8.39, 32), np.linspace(-8.9, -23.6, 32)]).tolist())
)
LIDARS = ("hdl64e", "hdl64e-kitti", "random")
# per-drive layouts of `random`: both named sensors lie inside these ranges (degrees)
RANDOM_TOP_DEG = (1.0, 3.5)
RANDOM_SPLIT_DEG = (-9.5, -7.5)  # the upper block's lowest beam
RANDOM_GAP_DEG = (0.3, 0.7)  # between the blocks
RANDOM_BOTTOM_DEG = (-25.5, -22.5)
RANDOM_LASER_SIGMA_DEG = 0.04  # each laser's own offset


def random_lidar(rng: np.random.Generator) -> LidarModel:
    """An HDL-64E-like layout of one's own: both blocks' spans drawn, each laser a little off its line."""
    top, split, gap, bottom = (rng.uniform(*r) for r in (RANDOM_TOP_DEG, RANDOM_SPLIT_DEG, RANDOM_GAP_DEG,
                                                        RANDOM_BOTTOM_DEG))
    el = np.concatenate([np.linspace(top, split, 32), np.linspace(split - gap, bottom, 32)])
    el = np.sort(el + rng.normal(0.0, RANDOM_LASER_SIGMA_DEG, 64))[::-1]
    return LidarModel("random", tuple(el.tolist()))


def load_lidar(path: Path | str) -> LidarModel:
    """A LiDAR from a YAML file: ``elevations_deg`` (list, degrees, top beam first) and, optionally,
    ``azimuth_steps`` (default 2240) and ``min_range_m`` (default 2.0); a ValueError naming the file otherwise."""
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict) or "elevations_deg" not in data:
        raise ValueError(f"{path}: a LiDAR layout is a mapping with elevations_deg (and optionally azimuth_steps)")
    unknown = set(data) - {"elevations_deg", "azimuth_steps", "min_range_m"}
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(sorted(map(str, unknown)))}; expected elevations_deg, "
                         "azimuth_steps, min_range_m")
    el = data["elevations_deg"]
    if not isinstance(el, list) or not all(isinstance(e, int | float) and not isinstance(e, bool) for e in el):
        raise ValueError(f"{path}: elevations_deg must be a list of numbers (degrees)")
    try:
        return LidarModel(str(path), tuple(float(e) for e in el), data.get("azimuth_steps", N_AZIMUTH),
                          data.get("min_range_m", MIN_RANGE_M))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


def lidar_model(kind: str, rng: np.random.Generator) -> LidarModel:
    """The LiDAR of a drive: a name of :data:`LIDARS` (``random`` draws from ``rng``) or a YAML file's path."""
    if not isinstance(kind, str):
        raise ValueError(f"lidar: expected one of {', '.join(LIDARS)} or a .yaml file, got {kind!r}")
    if kind == "random":
        return random_lidar(rng)
    named = {m.name: m for m in (HDL64E, HDL64E_KITTI)}
    if kind in named:
        return named[kind]
    if kind.endswith((".yaml", ".yml")):
        return load_lidar(kind)
    raise ValueError(f"lidar: expected one of {', '.join(LIDARS)} or a .yaml file of elevations_deg, got {kind!r}")


@lru_cache(maxsize=8)
def beam_directions(model: LidarModel = HDL64E) -> np.ndarray:
    """beams × azimuth_steps × 3 unit ray directions in the velodyne frame; row 0 is the lowest beam.

    Each laser fires at its own fixed fraction of an azimuth step (as the HDL-64E's lasers have
    individual rotational offsets), so rings do not share azimuths exactly.
    """
    el = np.radians(np.asarray(model.elevations_deg)[::-1])
    offset = (np.arange(model.beams) * 0.618034) % 1.0
    az = _AZ0 + (np.arange(model.azimuth_steps)[None, :] + offset[:, None]) * (2 * np.pi / model.azimuth_steps)
    ce = np.cos(el)[:, None]
    d = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], az.shape)], axis=-1)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=8)
def _velo_grid(model: LidarModel) -> RayGrid:
    return RayGrid.from_dirs(beam_directions(model).astype(np.float32), _TILE, wrap=True)


def scan(
    prims: dict[int, Primitives],
    street: Street,
    T_street_velo: np.ndarray,
    rng: np.random.Generator,
    model: LidarModel = HDL64E,
) -> np.ndarray:
    """One sweep of ``model`` at pose ``T_street_velo`` (4×4, velodyne → street) → N×4 float32 points."""
    R = T_street_velo[:3, :3]
    origin = T_street_velo[:3, 3]
    d_velo = beam_directions(model)
    grid = _velo_grid(model).rotated(R)
    bounds = spherical_bounds(R.T, np.radians(np.asarray(model.elevations_deg)[::-1]), _AZ0, model.azimuth_steps)
    hits = cast(grid, bounds, prims, origin, MAX_RANGE_M + 1.0)

    t = grid.untile(hits.t)[::-1].ravel()  # top beam first
    kind = grid.untile(hits.kind)[::-1].ravel()
    index = grid.untile(hits.index)[::-1].ravel()
    d_velo = d_velo[::-1].reshape(-1, 3)
    sel = np.flatnonzero((kind != MISS) & (t <= MAX_RANGE_M) & (t >= model.min_range_m))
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
