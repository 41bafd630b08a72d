"""Frames of an own rig whose camera and LiDAR files are named by their time stamps: ``regnet pair DIR`` pairs
each scan with the image nearest in time and writes the pairs as ``frames.csv``, which the own-rig folder then
reads instead of pairing files by stem.

``frames.csv``: a header ``image,points[,offset_s]`` and one row per frame, the file names in ``images/`` and
``points/``; ``offset_s`` (image time − scan time, seconds) is for reading, not read. Files not listed are not
frames (a 30 Hz camera beside a 10 Hz LiDAR leaves two images of three out).
"""

from __future__ import annotations

import argparse
import bisect
import csv
import io
import re
import sys
import warnings
from collections.abc import Sequence
from decimal import Decimal
from pathlib import Path
from typing import Any

from regnet_pl.data.files import IMAGE_SUFFIXES, POINT_SUFFIXES, atomic_write_text, list_by_stem
from regnet_pl.data.frame import DataError
from regnet_pl.exits import program

FRAMES_CSV = "frames.csv"
# what takes a recording's frames in their order: out of time order, each works on frames of other moments
IN_ORDER = ("regnet monitor, evaluate's --window and calibrate's --max-frames and --frames-step take the frames in "
            "this order")
STAMP_FORMATS = ("seconds", "nanoseconds", "sec.nsec")
# the stamp is the stem's last number: "1317384506.123456789", "frame_000123", "cam0-1629212345123456789"
_STAMP = re.compile(r"(\d+(?:\.\d+)?)$")
_SEC_NSEC = re.compile(r"(\d+)[._-](\d{1,9})$")
# a long number and a separator before the stamp: "1700000002_002000000" is seconds and nanoseconds
_TWO_NUMBERS = re.compile(r"\d{6,}[_-]$")
# a prefix and a number (a time stamp or frame number): "1317384506.123456789", "frame_000123"; or sec.nsec
_NUMBERED = re.compile(r"(.*?)(\d+(?:\.\d+)?)")
_NUMBERED_SEC_NSEC = re.compile(r"(.*?)(\d+)[._-](\d{1,9})")


def stamp_of(stem: str, stamp_format: str, where: Path) -> Decimal:
    """The time (seconds, exact) a file's stem names. ``seconds``: a decimal number of seconds
    (``1317384506.123456``; ROS 1's ``bag_to_pcd`` names); ``nanoseconds``: an integer of nanoseconds;
    ``sec.nsec``: seconds, a dot (or ``_``, ``-``) and the nanoseconds, not zero-padded (ROS 2's
    ``pointcloud_to_pcd``)."""
    if stamp_format == "sec.nsec":
        match = _SEC_NSEC.search(stem)
        if match is None:
            raise DataError(f"{where}: the file name {stem!r} is not a time stamp in sec.nsec (seconds, a dot and "
                            "up to 9 digits of nanoseconds)")
        return Decimal(match.group(1)) + Decimal(match.group(2)) / Decimal(10**9)
    match = _STAMP.search(stem)
    if match is None:
        raise DataError(f"{where}: the file name {stem!r} ends in no time stamp (a number of {stamp_format})")
    if _TWO_NUMBERS.search(stem[:match.start()]):
        raise DataError(f"{where}: the file name {stem!r} ends in two numbers: if they are seconds and "
                        "nanoseconds, pass --stamps sec.nsec")
    text = match.group(1)
    if stamp_format == "nanoseconds":
        if "." in text:
            raise DataError(f"{where}: the file name {stem!r} is not a time stamp in nanoseconds (an integer)")
        return Decimal(text) / Decimal(10**9)
    return Decimal(text)


def first_step_back(stems: Sequence[str]) -> int | None:
    """The place of the first of ``stems`` whose number is not later than the one before it, when all are one
    prefix and a number (time stamps, frame numbers), else None. A number is read as seconds and, for ROS 2's
    unpadded names, as sec.nsec: stems in order under either reading are in order."""
    found = []
    for pattern in (_NUMBERED, _NUMBERED_SEC_NSEC):
        matches = [pattern.fullmatch(stem) for stem in stems]
        if any(m is None for m in matches) or len({m[1] for m in matches if m is not None}) > 1:
            continue  # not all one prefix and a number: nothing to say of their order
        times = [Decimal(m[2]) + (Decimal(m[3]) / 10**9 if pattern is _NUMBERED_SEC_NSEC else 0)
                 for m in matches if m is not None]
        back = next((i for i in range(1, len(times)) if times[i] <= times[i - 1]), None)
        if back is None:
            return None
        found.append(back)
    return found[0] if found else None


def _stamps(folder: Path, suffixes: tuple[str, ...], stamp_format: str) -> list[tuple[Decimal, Path]]:
    """(time, file) of the files in ``folder``, by time; two files of one time are a DataError."""
    stamped = sorted((stamp_of(stem, stamp_format, p), p) for stem, p in list_by_stem(folder, suffixes).items())
    for (t0, a), (t1, b) in zip(stamped, stamped[1:], strict=False):
        if t0 == t1:
            raise DataError(f"{folder}: {a.name} and {b.name} name the same time {t0} s")
    # ROS 2 writes sec.nanosec without padding: mostly 9 digits, a tenth of the time fewer (a float's text never
    # holds 9 digits of a stamp's fraction, so this does not fire on names written from floats)
    digits = {len(p.stem.rpartition(".")[2]) for _, p in stamped if "." in p.stem}
    if stamp_format == "seconds" and max(digits, default=0) == 9 and min(digits) < 9:
        warnings.warn(f"{folder}: the fractions of the file names' seconds have different lengths; if these are "
                      "ROS 2's sec.nanosec names (nanoseconds not zero-padded), pass --stamps sec.nsec, or "
                      "the pairs are wrong", stacklevel=3)
    return stamped


def pair_by_time(folder: Path, max_offset_s: float, stamp_format: str = "seconds",
                 point_stamps: str | None = None) -> list[tuple[Path, Path, float]]:
    """(image, scan, image time − scan time in s) per frame, in scan order. Pairs are taken nearest first
    among those within ``max_offset_s``, each image and scan in one pair at most: an image nearest to two
    scans goes with the nearer, and the other takes its next-nearest free image. ``stamp_format`` reads the
    image names and ``point_stamps`` (default: the same) the scans'."""
    point_stamps = stamp_format if point_stamps is None else point_stamps
    for option, value in (("--stamps", stamp_format), ("--point-stamps", point_stamps)):
        if value not in STAMP_FORMATS:
            raise ValueError(f"{option} must be one of {', '.join(STAMP_FORMATS)}, got {value!r}")
    if not 0 < max_offset_s < float("inf"):
        raise ValueError(f"--max-offset must be a positive number of seconds, got {max_offset_s}")
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder; pass an own-rig folder (images/, points/)")
    images = _stamps(folder / "images", IMAGE_SUFFIXES, stamp_format)
    scans = _stamps(folder / "points", POINT_SUFFIXES, point_stamps)
    if not images or not scans:
        raise DataError(f"{folder}: {len(images)} images and {len(scans)} scans: nothing to pair")
    times = [t for t, _ in images]
    limit = Decimal(repr(max_offset_s))
    candidates = []
    for place, (t, _) in enumerate(scans):
        lo, hi = bisect.bisect_left(times, t - limit), bisect.bisect_right(times, t + limit)
        candidates += [(abs(times[k] - t), place, k) for k in range(lo, hi)]
    if not candidates:
        closest = min(abs(times[k] - t) for t, _ in scans
                      for j in [bisect.bisect_left(times, t)] for k in (j - 1, j) if 0 <= k < len(times))
        ratio = float(scans[0][0]) / float(times[0]) if times[0] else 0.0
        if 1e8 < ratio < 1e10:  # nanoseconds read as seconds
            hint = "the scans' stamps are ~10⁹ times the images': are they nanoseconds (--point-stamps nanoseconds)?"
        elif 1e-10 < ratio < 1e-8:
            hint = ("the images' stamps are ~10⁹ times the scans': are they nanoseconds (--stamps nanoseconds, "
                    "with --point-stamps for the scans' own)?")
        else:
            hint = "are --stamps and --point-stamps right, or do the two clocks differ?"
        raise DataError(f"{folder}: no scan has an image within {max_offset_s:g} s (the nearest pair is "
                        f"{float(closest):.3f} s apart): {hint}")
    pairs = _nearest_first(candidates)
    return [(images[k][1], scans[place][1], float(times[k] - scans[place][0])) for place, k in sorted(pairs.items())]


def _nearest_first(candidates: list[tuple[Any, int, int]]) -> dict[int, int]:
    """Scan's place → image's from (|offset|, scan place, image place) candidates, nearest first, one pair each."""
    pairs: dict[int, int] = {}
    taken: set[int] = set()
    for _, place, k in sorted(candidates):
        if place not in pairs and k not in taken:
            pairs[place] = k
            taken.add(k)
    return pairs


def pair_stamps(image_times: Sequence[int], scan_times: Sequence[int], limit: int) -> dict[int, int]:
    """:func:`pair_by_time`'s pairs of sorted integer stamps (e.g. ns) at most ``limit`` apart: scan's place →
    image's."""
    candidates = []
    for place, t in enumerate(scan_times):
        lo, hi = bisect.bisect_left(image_times, t - limit), bisect.bisect_right(image_times, t + limit)
        candidates += [(abs(image_times[k] - t), place, k) for k in range(lo, hi)]
    return _nearest_first(candidates)


def write_frames_csv(path: Path, frames: Sequence[tuple[Path, Path, float]]) -> Path:
    """``frames.csv`` of (image, scan, offset_s) rows, written atomically."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["image", "points", "offset_s"])
    for image, scan, offset in frames:
        writer.writerow([image.name, scan.name, f"{offset:.6f}"])
    return atomic_write_text(path, out.getvalue())


def read_frames_csv(path: Path, image_dir: Path, point_dir: Path) -> list[tuple[Path, Path]]:
    """The (image, scan) files of the frames ``path`` lists; a DataError names the row of a missing file."""
    try:
        # utf-8-sig: a spreadsheet's save begins with a byte-order mark
        rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8-sig"))))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DataError(f"{path}: unreadable frames file ({err})") from err
    if not rows or [c.strip() for c in rows[0][:2]] != ["image", "points"]:
        hint = " (separated by commas, not semicolons)" if rows and ";" in ",".join(rows[0]) else ""
        raise DataError(f"{path}: the first line must be the header image,points[,offset_s]{hint}")
    frames, lines, seen = [], [], set()
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) < 2:
            raise DataError(f"{path}: line {n}: expected an image and a points file name, got {row!r}")
        for name, folder, suffixes in ((row[0].strip(), image_dir, IMAGE_SUFFIXES),
                                       (row[1].strip(), point_dir, POINT_SUFFIXES)):
            if Path(name).name != name or name in ("", ".", ".."):
                raise DataError(f"{path}: line {n}: {name!r} must be a file name in {folder.name}/, not a path")
            if Path(name).suffix.lower() not in suffixes:
                raise DataError(f"{path}: line {n}: {name} is not a {', '.join(suffixes)} file")
            if not (folder / name).is_file():
                raise DataError(f"{path}: line {n}: {folder / name} is missing; if files changed since "
                                f"{path.name} was written, pair again with `regnet pair {path.parent} --force`")
            if (folder, name) in seen:
                raise DataError(f"{path}: line {n}: {name} is listed twice")
            seen.add((folder, name))
        frames.append((image_dir / row[0].strip(), point_dir / row[1].strip()))
        lines.append(n)
    if not frames:
        raise DataError(f"{path}: lists no frames")
    # the rows are the frames in their order, which regnet monitor streams and --max-frames / --frames-step take:
    # rows sorted by hand (by name, in a spreadsheet) or merged from two files put them out of time order
    for column, files in (("points", [s for _, s in frames]), ("image", [i for i, _ in frames])):
        back = first_step_back([f.stem for f in files])
        if back is not None:
            warnings.warn(f"{path}: the rows are not in time order: line {lines[back]}'s {column} {files[back].name} "
                          f"is not later than line {lines[back - 1]}'s {files[back - 1].name}; {IN_ORDER}: sort "
                          f"the rows by time, or pair again with `regnet pair {path.parent} --force`", stacklevel=3)
            break
    return frames


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet pair DIR``: pair an own rig's time-stamped images and scans, write DIR/frames.csv."""
    parser = argparse.ArgumentParser(
        prog=f"{program()} pair",
        description="Pair each scan of an own-rig folder with the image nearest in time (file names are time "
                    f"stamps) and write {FRAMES_CSV}, which the folder's readers then use.")
    parser.add_argument("path", type=Path, help="the own-rig folder (images/, points/)")
    parser.add_argument("--max-offset", type=float, default=0.05,
                        help="seconds between an image and its scan at most (default: 0.05, half a 10 Hz sweep)")
    parser.add_argument("--stamps", choices=STAMP_FORMATS, default="seconds",
                        help="how file names give the time: seconds (1317384506.123456, ROS 1's bag_to_pcd; the "
                             "default), nanoseconds (1317384506123456789) or sec.nsec (ROS 2's pointcloud_to_pcd)")
    parser.add_argument("--point-stamps", choices=STAMP_FORMATS,
                        help="the scans' names, when they differ from the images' (default: --stamps)")
    parser.add_argument("--force", action="store_true", help=f"replace an existing {FRAMES_CSV}")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.path.is_dir() and not (args.path / "images").is_dir():
        # a KITTI drive or sequence numbers its frames: nothing to pair
        raise DataError(f"{args.path}: no images/ folder; regnet pair pairs an own-rig folder's time-stamped "
                        "images/ and points/ (docs/own_rig.md), and a KITTI drive or sequence is paired by its "
                        "frame numbers already")
    out = args.path / FRAMES_CSV
    if out.exists() and not out.is_file():
        raise DataError(f"{out}: exists and is not a file")
    if out.exists() and not args.force:
        raise DataError(f"{out}: exists; pass --force to pair again")
    frames = pair_by_time(args.path, args.max_offset, args.stamps, args.point_stamps)
    write_frames_csv(out, frames)
    offsets = sorted(abs(o) for _, _, o in frames)
    scans = len(list_by_stem(args.path / "points", POINT_SUFFIXES))
    images = len(list_by_stem(args.path / "images", IMAGE_SUFFIXES))
    print(f"wrote {out}: {len(frames)} frames of {scans} scans and {images} images; image − scan time "
          f"|offset| median {1000 * offsets[len(offsets) // 2]:.1f} ms, max {1000 * offsets[-1]:.1f} ms "
          f"(at most {1000 * args.max_offset:g} ms)")
    return 0
