"""Frames of an own rig whose camera and LiDAR files are named by their time stamps: ``regnet pair DIR`` pairs
each scan with the image nearest in time and writes the pairs as ``frames.csv``, which the own-rig folder then
reads instead of pairing files by stem.

``frames.csv``: a header ``image,points[,offset_s]`` and one row per frame, the file names in ``images/`` and
``points/``; ``offset_s`` (image time − scan time, seconds) is for reading, not read. Files not listed are not
frames (a 30 Hz camera beside a 10 Hz LiDAR leaves two images of three out).
"""

from __future__ import annotations

import argparse
import csv
import io
import re
import sys
from collections.abc import Sequence
from decimal import Decimal, InvalidOperation
from pathlib import Path

from regnet_pl.data.files import IMAGE_SUFFIXES, POINT_SUFFIXES, atomic_write_text, list_by_stem
from regnet_pl.data.frame import DataError

FRAMES_CSV = "frames.csv"
STAMP_FORMATS = ("seconds", "nanoseconds", "sec.nsec")
# the stamp is the stem's last number: "1317384506.123456789", "frame_000123", "cam0-1629212345123456789"
_STAMP = re.compile(r"(\d+(?:\.\d+)?)$")


def stamp_of(stem: str, stamp_format: str, where: Path) -> Decimal:
    """The time (seconds, exact) a file's stem names. ``seconds``: a decimal number of seconds
    (``1317384506.123456``; ROS 1's ``bag_to_pcd`` names); ``nanoseconds``: an integer of nanoseconds;
    ``sec.nsec``: seconds, a dot and the nanoseconds, not zero-padded (ROS 2's ``pointcloud_to_pcd``)."""
    match = _STAMP.search(stem)
    if match is None:
        raise DataError(f"{where}: the file name {stem!r} ends in no time stamp (a number of {stamp_format})")
    text = match.group(1)
    try:
        if stamp_format == "seconds":
            return Decimal(text)
        if stamp_format == "nanoseconds":
            if "." in text:
                raise InvalidOperation
            return Decimal(text) / Decimal(10**9)
        sec, _, nsec = text.partition(".")
        if not nsec or len(nsec) > 9:
            raise InvalidOperation
        return Decimal(sec) + Decimal(nsec) / Decimal(10**9)
    except InvalidOperation:
        raise DataError(f"{where}: the file name {stem!r} is not a time stamp in {stamp_format}") from None


def pair_by_time(folder: Path, max_offset_s: float, stamp_format: str = "seconds") -> list[tuple[Path, Path, float]]:
    """(image, scan, image time − scan time in s) per frame, in scan order: each scan with the image nearest in
    time if within ``max_offset_s``; an image nearest to two scans goes with the nearer one."""
    if stamp_format not in STAMP_FORMATS:
        raise ValueError(f"--stamps must be one of {', '.join(STAMP_FORMATS)}, got {stamp_format!r}")
    if not max_offset_s > 0:
        raise ValueError(f"--max-offset must be a positive number of seconds, got {max_offset_s}")
    image_dir, point_dir = folder / "images", folder / "points"
    images = sorted((stamp_of(s, stamp_format, p), p) for s, p in list_by_stem(image_dir, IMAGE_SUFFIXES).items())
    scans = sorted((stamp_of(s, stamp_format, p), p) for s, p in list_by_stem(point_dir, POINT_SUFFIXES).items())
    if not images or not scans:
        raise DataError(f"{folder}: {len(images)} images and {len(scans)} scans: nothing to pair")
    times = [t for t, _ in images]
    best: dict[Path, tuple[Decimal, int, Path, Decimal]] = {}  # image -> (|offset|, scan's place, scan, offset)
    limit, closest = Decimal(repr(max_offset_s)), None
    j = 0
    for place, (t, scan) in enumerate(scans):
        while j + 1 < len(times) and times[j + 1] <= t:
            j += 1
        k = min((c for c in (j, j + 1) if c < len(times)), key=lambda c: abs(times[c] - t))
        offset = times[k] - t
        closest = abs(offset) if closest is None else min(closest, abs(offset))
        image = images[k][1]
        if abs(offset) <= limit and (image not in best or abs(offset) < best[image][0]):
            best[image] = (abs(offset), place, scan, offset)
    if not best:
        raise DataError(f"{folder}: no scan has an image within {max_offset_s:g} s (the nearest pair is "
                        f"{float(closest):.3f} s apart): is --stamps right, or do the two clocks differ?")
    return [(image, scan, float(offset)) for image, (_, _, scan, offset) in sorted(best.items(), key=lambda b: b[1][1])]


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
        rows = list(csv.reader(io.StringIO(path.read_text())))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DataError(f"{path}: unreadable frames file ({err})") from err
    if not rows or [c.strip() for c in rows[0][:2]] != ["image", "points"]:
        raise DataError(f"{path}: the first line must be the header image,points[,offset_s]")
    frames, seen = [], set()
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) < 2:
            raise DataError(f"{path}: line {n}: expected an image and a points file name, got {row!r}")
        image, scan = image_dir / row[0].strip(), point_dir / row[1].strip()
        for file, suffixes in ((image, IMAGE_SUFFIXES), (scan, POINT_SUFFIXES)):
            if file.suffix.lower() not in suffixes or not file.is_file():
                raise DataError(f"{path}: line {n}: {file} is not a file of {', '.join(suffixes)}")
        if image in seen:
            raise DataError(f"{path}: line {n}: {image.name} is listed twice")
        seen.add(image)
        frames.append((image, scan))
    if not frames:
        raise DataError(f"{path}: lists no frames")
    return frames


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet pair DIR``: pair an own rig's time-stamped images and scans, write DIR/frames.csv."""
    parser = argparse.ArgumentParser(
        prog="regnet pair",
        description="Pair each scan of an own-rig folder with the image nearest in time (file names are time "
                    f"stamps) and write {FRAMES_CSV}, which the folder's readers then use.")
    parser.add_argument("path", type=Path, help="the own-rig folder (images/, points/)")
    parser.add_argument("--max-offset", type=float, default=0.05,
                        help="seconds between an image and its scan at most (default: 0.05, half a 10 Hz sweep)")
    parser.add_argument("--stamps", choices=STAMP_FORMATS, default="seconds",
                        help="how file names give the time: seconds (1317384506.123456, ROS 1's bag_to_pcd), "
                             "nanoseconds (1317384506123456789) or sec.nsec (ROS 2's pointcloud_to_pcd)")
    parser.add_argument("--force", action="store_true", help=f"replace an existing {FRAMES_CSV}")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    out = args.path / FRAMES_CSV
    if out.exists() and not args.force:
        raise DataError(f"{out}: exists; pass --force to pair again")
    frames = pair_by_time(args.path, args.max_offset, args.stamps)
    write_frames_csv(out, frames)
    offsets = sorted(abs(o) for _, _, o in frames)
    scans = len(list_by_stem(args.path / "points", POINT_SUFFIXES))
    images = len(list_by_stem(args.path / "images", IMAGE_SUFFIXES))
    print(f"wrote {out}: {len(frames)} frames of {scans} scans and {images} images; image − scan time "
          f"|offset| median {1000 * offsets[len(offsets) // 2]:.1f} ms, max {1000 * offsets[-1]:.1f} ms "
          f"(at most {1000 * args.max_offset:g} ms)")
    return 0
