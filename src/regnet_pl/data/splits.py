"""Train/val/test splits of KITTI raw drives, read from a small YAML file (conf/splits/*.yaml).

Format::

    root: data/kitti_raw          # folder holding <date>/<date>_drive_<drive>_sync/
    train: [{date: "2011_09_26", drives: ["0001", "0002"]}]
    val:   [{date: "2011_09_26", drives: ["0005", "0070"]}]
    test:  [{date: "2011_09_30", drives: ["0028"]}]

Dates and drives must be quoted strings: YAML reads ``2011_09_26`` as the integer 20110926 and
``0070`` as the octal integer 56, which would silently name another drive.
"""

from __future__ import annotations

import re
from pathlib import Path

from regnet_pl.data.files import load_yaml

SPLITS = ("train", "val", "test")
_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_DRIVE = re.compile(r"^\w+$")


def _read(path: Path | str) -> dict:
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping with keys root, {', '.join(SPLITS)}")
    unknown = set(data) - {"root", *SPLITS}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)} (expected root, {', '.join(SPLITS)})")
    return data


def load_split(path: Path | str) -> dict[str, list[tuple[str, str]]]:
    """``{"train": [(date, drive), ...], "val": [...], "test": [...]}`` from a split file.

    A missing split is an empty list; a drive listed in two splits is a ValueError (a leak).
    """
    data = _read(path)
    result: dict[str, list[tuple[str, str]]] = {}
    seen: dict[tuple[str, str], str] = {}
    for split in SPLITS:
        entries = data.get(split) or []
        if not isinstance(entries, list):
            raise ValueError(f"{path}: {split} must be a list of {{date, drives}} entries")
        pairs: list[tuple[str, str]] = []
        for n, entry in enumerate(entries):
            where = f"{path}: {split}[{n}]"
            if not isinstance(entry, dict) or set(entry) != {"date", "drives"}:
                raise ValueError(f"{where}: expected {{date: ..., drives: [...]}}, got {entry!r}")
            date, drives = entry["date"], entry["drives"]
            if not isinstance(date, str) or not _DATE.match(date):
                raise ValueError(f"{where}.date: expected a quoted YYYY_MM_DD string, got {date!r}")
            if not isinstance(drives, list) or not drives:
                raise ValueError(f"{where}.drives: expected a non-empty list of quoted drive numbers")
            for drive in drives:
                if not isinstance(drive, str) or not _DRIVE.match(drive):
                    raise ValueError(
                        f'{where}.drives: drive {drive!r} must be a quoted string such as "0070" '
                        "(unquoted, YAML reads 0070 as the octal number 56)"
                    )
                key = (date, drive)
                if key in seen:
                    raise ValueError(f"{where}.drives: {date} drive {drive} is already in {seen[key]}")
                seen[key] = split
                pairs.append(key)
        result[split] = pairs
    return result


def split_root(path: Path | str) -> Path | None:
    """The split file's ``root`` (KITTI raw folder), or None if it names none."""
    root = _read(path).get("root")
    if root is not None and not isinstance(root, str):
        raise ValueError(f"{path}: root must be a path string, got {root!r}")
    return None if root is None else Path(root)


def drive_folder(date: str, drive: str) -> str:
    """A raw drive's folder relative to the KITTI raw root: ``<date>/<date>_drive_<drive>_sync``."""
    return f"{date}/{date}_drive_{drive}_sync"


def load_split_folders(path: Path | str) -> dict[str, list[str]]:
    """:func:`load_split` as drive folders relative to the root (the DataModule's train/val/test entries)."""
    return {split: [drive_folder(d, n) for d, n in pairs] for split, pairs in load_split(path).items()}
