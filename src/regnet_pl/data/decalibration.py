"""Random decalibrations φ (the paper's training strategy, Sec. III-A) and perturbation CSV files.

φ acts in the LiDAR frame: ``H_init = H_gt @ φ``. Each of the six parameters (roll, pitch, yaw about the
LiDAR x, y, z axes; x, y, z translation in metres) is drawn uniformly in ``[-max, max]``: the paper gives
the ranges ("random decalibrations in the range of [-1.5 m, 1.5 m] and [-20°, 20°]") but not the distribution.

A perturbation CSV fixes the draws so two runs — or two projects — evaluate on exactly the same
decalibrations. Its header is ``id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m``, one decalibration per row.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import torch
from torch import Tensor

from regnet_pl.data.files import atomic_write_text
from regnet_pl.data.frame import DataError
from regnet_pl.geometry import check_ranges, params_to_se3, se3_to_params

CSV_COLUMNS = ("id", "roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")


def sample_params(
    n: int, max_rotation_deg: float, max_translation_m: float, generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``n×6`` parameters [roll, pitch, yaw (rad), x, y, z (m)], each uniform in its symmetric range."""
    check_ranges(max_rotation_deg, max_translation_m)
    u = torch.rand(n, 6, generator=generator, dtype=dtype) * 2.0 - 1.0
    scale = torch.tensor([math.radians(max_rotation_deg)] * 3 + [max_translation_m] * 3, dtype=dtype)
    return u * scale


def sample_decalibration(
    n: int, max_rotation_deg: float, max_translation_m: float, generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``n×4×4`` random decalibrations φ, every parameter uniform in ``[-max, max]``."""
    return params_to_se3(sample_params(n, max_rotation_deg, max_translation_m, generator, dtype))


def fixed_decalibrations(n: int, max_rotation_deg: float, max_translation_m: float, seed: int) -> Tensor:
    """The same ``n×4×4`` φ for the same seed on every machine (CPU generator, float64)."""
    return sample_decalibration(n, max_rotation_deg, max_translation_m, torch.Generator().manual_seed(seed))


def write_perturbations(path: str | os.PathLike, phis: Tensor) -> Path:
    """Write ``n×4×4`` decalibrations as a perturbation CSV (atomically: temp file, then rename)."""
    params = se3_to_params(phis.to(torch.float64)).tolist()
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(CSV_COLUMNS)
    for i, p in enumerate(params):
        writer.writerow([i, *(f"{math.degrees(v):.12g}" for v in p[:3]), *(f"{v:.12g}" for v in p[3:])])
    return atomic_write_text(Path(path), text.getvalue())


def read_perturbations(path: str | os.PathLike) -> Tensor:
    """Read a perturbation CSV into ``n×4×4`` float64 decalibrations; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: perturbation file not found")
    try:
        # utf-8-sig: spreadsheets save "CSV UTF-8" with a byte-order mark before the header
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start}); save the CSV as "
                        "UTF-8") from None
    if not rows or tuple(c.strip() for c in rows[0]) != CSV_COLUMNS:
        got = ",".join(rows[0]) if rows else "<empty file>"
        raise DataError(f"{path}: header must be {','.join(CSV_COLUMNS)!r}, got {got!r}")
    params = []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(CSV_COLUMNS):
            raise DataError(f"{path}:{line}: expected {len(CSV_COLUMNS)} columns, got {len(row)}")
        try:
            values = [float(v) for v in row[1:]]
        except ValueError as exc:
            raise DataError(f"{path}:{line}: not a number ({exc})") from None
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"{path}:{line}: NaN or inf value")
        # Euler angles name one rotation only within these bounds; beyond them the file's row is read back (and
        # reported) as other angles than it says
        if abs(values[1]) >= 90 or max(abs(values[0]), abs(values[2])) > 180:
            raise DataError(f"{path}:{line}: roll and yaw must lie within ±180° and pitch within ±90° (exclusive), "
                            f"got roll {values[0]:g}°, pitch {values[1]:g}°, yaw {values[2]:g}°")
        params.append([math.radians(v) for v in values[:3]] + values[3:])
    if not params:
        raise DataError(f"{path}: no perturbations (only a header)")
    return params_to_se3(torch.tensor(params, dtype=torch.float64))
