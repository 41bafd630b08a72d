"""``regnet synth``: write synthetic drives in the KITTI raw layout (see :mod:`.writer`).

Options not given on the command line come from ``--preset`` (a YAML file of the same keys, by name
from ``conf/synthetic/<name>.yaml`` or by path), then from the defaults below.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from regnet_pl.data.files import load_yaml
from regnet_pl.data.rig import read_rig_calib
from regnet_pl.data.synthetic.drive import RIGS, is_rig_file
from regnet_pl.data.synthetic.lidar import LIDARS
from regnet_pl.data.synthetic.scene import TRAFFIC
from regnet_pl.data.synthetic.writer import generate
from regnet_pl.exits import program, say_error

DEFAULTS = {"drives": 4, "frames": 40, "seed": 0, "date": "2011_09_26", "rig": "kitti", "workers": 1,
            "lidar": "hdl64e", "traffic": "light", "lidar_height_m": None}
_TYPES = {"drives": int, "frames": int, "seed": int, "date": str, "rig": str, "workers": int, "lidar": str,
          "traffic": str, "lidar_height_m": (int, float)}
PRESET_DIRS = (Path("conf") / "synthetic", Path(__file__).resolve().parents[4] / "conf" / "synthetic")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} synth",
        description="Generate synthetic street drives (camera 2 + HDL-64E-like LiDAR + OXTS) in the KITTI "
        "raw layout, readable by pykitti.raw and regnet's KITTI loader. Same seed -> identical files. "
        "Complete drives already in --out are skipped, interrupted ones resumed.",
    )
    p.add_argument(
        "--out", required=True, type=Path, help="output root (gets <date>/<date>_drive_NNNN_sync/)"
    )
    p.add_argument("--drives", type=int, help=f"number of drives (default {DEFAULTS['drives']})")
    p.add_argument("--frames", type=int, help=f"frames per drive, 10 Hz (default {DEFAULTS['frames']})")
    p.add_argument("--seed", type=int, help=f"random seed (default {DEFAULTS['seed']})")
    p.add_argument(
        "--date",
        help=f"date folder YYYY_MM_DD (default {DEFAULTS['date']}); with --rig random the "
        "first of consecutive dates, one per drive",
    )
    p.add_argument(
        "--rig",
        metavar="{" + ",".join(RIGS) + "} or calib.yaml",
        help="kitti: KITTI's 2011_09_26 camera 2 + LiDAR for all drives (default); "
        "random: a different plausible mounting and camera per drive; or an own rig's calib.yaml: its camera "
        "(K, image size) and T_cam_velo for all drives, the LiDAR upright where KITTI's is on the car",
    )
    p.add_argument(
        "--lidar",
        metavar="{" + ",".join(LIDARS) + "} or FILE.yaml",
        help="the LiDAR's beam layout: hdl64e, the data sheet's HDL-64E (default); hdl64e-kitti, the one in "
        "KITTI's car (its lowest beam at -23.6°, not -24.8°); random, another HDL-64E-like layout per drive, so that "
        "a network cannot learn one sensor's rings by heart; or a YAML file with elevations_deg (degrees, "
        "top beam first) and optionally azimuth_steps and min_range_m. Changes the scans only, not the streets or "
        "images",
    )
    p.add_argument(
        "--traffic",
        choices=TRAFFIC,
        help="light: cars only, 18-90 m apart (default); heavy: denser, 30 %% of the vehicles lorries and buses "
        "(parked lorries too) and always one 8-28 m ahead, so that the LiDAR's rings meet tall sides close by",
    )
    p.add_argument(
        "--lidar-height",
        dest="lidar_height_m",
        type=float,
        metavar="METRES",
        help="with --rig calib.yaml: the LiDAR's height above the road (default KITTI's 1.73 m); the camera keeps "
        "its place relative to the LiDAR",
    )
    p.add_argument("--preset", help="YAML preset: a name in conf/synthetic/ (e.g. tiny, demo) or a path")
    p.add_argument("--workers", type=int, help="parallel processes (default 1); does not change the output")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def load_preset(name: str) -> dict:
    """The options of preset ``name`` (a path, or a name looked up in ``PRESET_DIRS``)."""
    candidates = (
        [Path(name)]
        if name.endswith((".yaml", ".yml")) or "/" in name
        else [d / f"{name}.yaml" for d in PRESET_DIRS]
    )
    path = next((c for c in candidates if c.is_file()), None)
    if path is None:
        known = sorted({f.stem for d in PRESET_DIRS if d.is_dir() for f in d.glob("*.yaml")})
        raise ValueError(
            f"preset {name!r} not found (looked at {', '.join(map(str, candidates))}); "
            f"known presets: {', '.join(known) or 'none'}"
        )
    data = load_yaml(path) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a preset must be a mapping of options, got {type(data).__name__}")
    for key, value in data.items():
        if key not in _TYPES:
            raise ValueError(f"{path}: unknown key {key!r}; expected some of {sorted(_TYPES)}")
        types = _TYPES[key] if isinstance(_TYPES[key], tuple) else (_TYPES[key],)
        if not isinstance(value, types) or isinstance(value, bool):
            raise ValueError(f"{path}: key {key!r} must be {' or '.join(t.__name__ for t in types)}, got {value!r}")
    return data


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        options = dict(DEFAULTS)
        if args.preset:
            options.update(load_preset(args.preset))
        options.update({k: v for k, v in vars(args).items() if k in DEFAULTS and v is not None})
        folders = generate(args.out, progress=not args.quiet, **options)
    except ValueError as err:
        say_error("synth", err)
        return 2
    print(f"{program()} synth: {len(folders)} drive(s) of {options['frames']} frames in {args.out}")
    for folder in folders:
        print(f"  {folder}")
    if is_rig_file(options["rig"]) and read_rig_calib(options["rig"]).distortion is not None:
        print(f"{program()} synth: note: the lens distortion in {options['rig']} is not rendered; the images are "
              "those of its pinhole K, as the rig's recordings are after undistortion")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
