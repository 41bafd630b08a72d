"""PCL's ``.pcd`` point files (what ``pcl_ros``' ``bag_to_pcd`` and most LiDAR tools write), read with NumPy.

All three encodings of the PCD v0.5–v0.7 format are read as PCL 1.13 reads them: ``ascii``, ``binary``
(packed records, one per point) and ``binary_compressed`` (LZF-compressed, one block per field). ``x``, ``y``,
``z`` must be float fields (metres, the LiDAR frame); the reflectance is the first of ``intensity``,
``reflectance``, ``i`` that the file has, as stored (0 when none). Other fields (``ring``, ``time``, PCL's ``_``
padding) are skipped. In an organized cloud (``HEIGHT`` > 1) a NaN or all-zero point is a pixel without a
return and is left out without a warning. The points are taken as stored, which must be the LiDAR's frame;
``VIEWPOINT`` is not applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regnet_pl.data.frame import DataError

REFLECTANCE_FIELDS = ("intensity", "reflectance", "i")
_REQUIRED = ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA")
_ENCODINGS = ("ascii", "binary", "binary_compressed")
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
          ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
# a header is a dozen short lines; a file without a DATA line in this many bytes is not a PCD
_MAX_HEADER_BYTES = 1 << 16


@dataclass(frozen=True)
class PcdHeader:
    """A parsed header: per-field names, dtypes and counts; ``data_offset`` is where the data start (bytes)."""

    fields: tuple[str, ...]
    dtypes: tuple[np.dtype, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    encoding: str
    data_offset: int

    @property
    def record_size(self) -> int:
        """Bytes per point in the binary encodings."""
        return sum(d.itemsize * c for d, c in zip(self.dtypes, self.counts, strict=True))

    def field_offset(self, index: int) -> int:
        """Bytes from a record's start to field ``index`` (binary) or values before it in a line (ascii)."""
        return sum(d.itemsize * c for d, c in zip(self.dtypes[:index], self.counts[:index], strict=True))


def read_header(path: Path, head: bytes) -> PcdHeader:
    """Parse the header at the start of ``head`` (the file's first bytes); DataError naming ``path`` if bad."""
    values: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = head.find(b"\n", offset)
        if end < 0:
            raise DataError(f"{path}: empty file, not a PCD file" if not head else
                            f"{path}: not a PCD file (no DATA line in its first {len(head)} bytes)")
        try:
            line = head[offset:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataError(f"{path}: not a PCD file (its header holds non-text bytes)") from None
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        values[key.upper()] = rest
        if key.upper() == "DATA":
            break
    # v0.5 files (PCL reads them) name the fields COLUMNS and may lack SIZE, TYPE (float32 then), COUNT, WIDTH and
    # HEIGHT (one row of POINTS)
    if "FIELDS" not in values and "COLUMNS" in values:
        values["FIELDS"] = values["COLUMNS"]
    n = len(values.get("FIELDS", []))
    values.setdefault("SIZE", ["4"] * n)
    values.setdefault("TYPE", ["F"] * n)
    if "WIDTH" not in values and "HEIGHT" not in values and "POINTS" in values:
        values["WIDTH"], values["HEIGHT"] = values["POINTS"], ["1"]
    missing = [k for k in _REQUIRED if k not in values]
    if missing:
        raise DataError(f"{path}: PCD header lacks {', '.join(missing)}")
    fields = tuple(values["FIELDS"])
    counts = values.get("COUNT", ["1"] * n)
    for key, items in (("SIZE", values["SIZE"]), ("TYPE", values["TYPE"]), ("COUNT", counts)):
        if len(items) != n:
            raise DataError(f"{path}: PCD header has {n} FIELDS but {len(items)} {key} values")
    width, height = _integer(path, "WIDTH", values["WIDTH"]), _integer(path, "HEIGHT", values["HEIGHT"])
    points = _integer(path, "POINTS", values.get("POINTS", [str(width * height)]))
    if points != width * height:
        raise DataError(f"{path}: PCD header says POINTS {points} but WIDTH × HEIGHT = {width * height}")
    dtypes = []
    for name, size, kind in zip(fields, values["SIZE"], values["TYPE"], strict=True):
        code = _TYPES.get((kind.upper(), int(size) if size.isdigit() else -1))
        if code is None:
            raise DataError(f"{path}: field {name!r} has TYPE {kind} SIZE {size}, which PCD does not define "
                            "(TYPE F with SIZE 4 or 8, I or U with SIZE 1, 2, 4 or 8)")
        dtypes.append(np.dtype(code))
    count_values = tuple(_integer(path, f"COUNT of {name!r}", [c], positive=True)
                         for name, c in zip(fields, counts, strict=True))
    # read, never applied, as PCL's readers do: tools disagree on it (ROS 1's pointcloud_to_pcd keeps the points
    # in the sensor's frame and writes its pose here; bag_to_pcd and ROS 2's move the points and write identity)
    viewpoint = values.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
    try:
        vp = [float(v) for v in viewpoint]
    except ValueError:
        vp = []
    if len(vp) != 7:
        raise DataError(f"{path}: VIEWPOINT must be 7 numbers (tx ty tz qw qx qy qz), got {' '.join(viewpoint)}")
    encoding = values["DATA"][0].lower() if values["DATA"] else ""
    if encoding not in _ENCODINGS:
        raise DataError(f"{path}: unknown PCD DATA encoding {encoding!r} (expected one of {_ENCODINGS})")
    return PcdHeader(fields, tuple(dtypes), count_values, width, height, points, encoding, offset)


def _integer(path: Path, key: str, items: list[str], positive: bool = False) -> int:
    if len(items) != 1 or not items[0].isdigit() or (positive and int(items[0]) == 0):
        what = "positive" if positive else "non-negative"
        raise DataError(f"{path}: PCD header's {key} must be one {what} integer, got {' '.join(items)!r}")
    return int(items[0])


def _read_header(path: Path) -> PcdHeader:
    """The header of the file ``path``, from its first 4 KiB (a header is a few hundred bytes, and training
    reads every scan's before it starts), else its first 64 KiB."""
    try:
        with path.open("rb") as fh:
            head = fh.read(4096)
            try:
                return read_header(path, head)
            except DataError:
                if len(head) < 4096:
                    raise
                return read_header(path, head + fh.read(_MAX_HEADER_BYTES - len(head)))
    except OSError as err:
        raise DataError(f"{path}: cannot read point file ({err})") from err


def check_pcd_size(path: Path) -> str:
    """Refuse a ``.pcd`` whose binary data are shorter than its header says, from the header and a stat (what
    training runs on every scan before its first step); its DATA encoding."""
    header = _read_header(path)
    if header.encoding == "ascii":
        return header.encoding
    try:
        size = path.stat().st_size - header.data_offset
    except OSError as err:
        raise DataError(f"{path}: cannot read point file ({err})") from err
    if header.encoding == "binary":
        need = header.points * header.record_size
    else:
        with path.open("rb") as fh:
            fh.seek(header.data_offset)
            sizes = fh.read(8)
        need = 8 + (int(np.frombuffer(sizes, "<u4")[0]) if len(sizes) == 8 else 0)
    if size < need:
        raise DataError(f"{path}: truncated PCD file: {header.encoding} data of {header.points} points need "
                        f"{need} bytes after the header, the file has {size}")
    return header.encoding


def load_pcd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N×4 float32 x, y, z, reflectance in the LiDAR frame, metres; N bool: the points that are returns)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DataError(f"{path}: cannot read point file ({err})") from err
    header = read_header(path, data[:_MAX_HEADER_BYTES])
    for axis in "xyz":
        if axis not in header.fields:
            raise DataError(f"{path}: PCD file has no {axis!r} field (it has {' '.join(header.fields)})")
    wanted = ["x", "y", "z"]
    reflectance = next((f for f in REFLECTANCE_FIELDS if f in header.fields), None)
    if reflectance is not None:
        wanted.append(reflectance)
    for name in wanted:
        i = header.fields.index(name)
        if header.counts[i] != 1:
            raise DataError(f"{path}: field {name!r} has COUNT {header.counts[i]}, expected 1")
        if name in ("x", "y", "z") and header.dtypes[i].kind != "f":
            # integer coordinates are in unknown units (mm? cm?): refuse rather than guess, as for .npy
            raise DataError(f"{path}: field {name!r} is {header.dtypes[i].name}, expected float metres (TYPE F)")
    if header.points == 0:
        return np.zeros((0, 4), dtype=np.float32), np.zeros(0, dtype=bool)
    columns = {"ascii": _ascii_columns, "binary": _binary_columns,
               "binary_compressed": _compressed_columns}[header.encoding](path, data, header, wanted)
    points = np.zeros((header.points, 4), dtype=np.float32)
    for j, column in enumerate(columns):
        points[:, j] = column
    returns = np.ones(header.points, dtype=bool)
    if header.height > 1:
        xyz = points[:, :3]
        returns = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    return points, returns


def _ascii_columns(path: Path, data: bytes, header: PcdHeader, wanted: list[str]) -> list[np.ndarray]:
    per_point = sum(header.counts)
    # one point per line, as PCL reads them: its first POINTS lines (what follows is not points)
    lines = [line for line in data[header.data_offset:].splitlines() if line.strip()]
    if len(lines) < header.points:
        raise DataError(f"{path}: ascii PCD data hold {len(lines)} lines, the header says {header.points} points; "
                        "the file is truncated or its header wrong")
    lines = lines[:header.points]
    # loadtxt refuses a line whose value count differs from the first's (a short line and a long one would
    # otherwise shift every point between them by a column), in C: 1.5× faster than splitting in Python
    reason: object = "its values do not split as the header's fields"  # loadtxt's white space is not bytes.split's
    try:
        table = np.loadtxt(lines, dtype=np.float64, ndmin=2, comments=None)
    except ValueError as err:
        table, reason = None, err
    if table is None or table.shape[1] != per_point:
        bad = next((i for i, line in enumerate(lines) if len(line.split()) != per_point), None)
        if bad is not None:
            raise DataError(f"{path}: ascii PCD point {bad} (data line {bad + 1}) holds {len(lines[bad].split())} "
                            f"values, the header says {per_point} per point")
        raise DataError(f"{path}: ascii PCD data hold a value that is not a number ({reason})")
    # in a line, values follow field by field, COUNT values each
    starts = np.cumsum((0, *header.counts))
    return [table[:, starts[header.fields.index(name)]] for name in wanted]


def _binary_columns(path: Path, data: bytes, header: PcdHeader, wanted: list[str]) -> list[np.ndarray]:
    step = header.record_size
    need = header.points * step
    if len(data) - header.data_offset < need:
        raise DataError(f"{path}: truncated PCD file: binary data of {header.points} points need {need} bytes "
                        f"after the header, the file has {len(data) - header.data_offset}")
    # PCL pads its files to whole pages: bytes after the last record are not points
    columns = []
    for name in wanted:
        i = header.fields.index(name)
        columns.append(np.ndarray((header.points,), dtype=header.dtypes[i], buffer=data,
                                  offset=header.data_offset + header.field_offset(i), strides=(step,)))
    return columns


def _compressed_columns(path: Path, data: bytes, header: PcdHeader, wanted: list[str]) -> list[np.ndarray]:
    start = header.data_offset
    if len(data) < start + 8:
        raise DataError(f"{path}: truncated PCD file: binary_compressed data lack their two sizes")
    compressed, uncompressed = (int(v) for v in np.frombuffer(data, "<u4", count=2, offset=start))
    need = header.points * header.record_size
    if uncompressed != need:
        raise DataError(f"{path}: binary_compressed data unpack to {uncompressed} bytes, the header's {header.points} "
                        f"points of {header.record_size} bytes are {need}")
    if len(data) < start + 8 + compressed:
        raise DataError(f"{path}: truncated PCD file: {compressed} compressed bytes announced, "
                        f"{len(data) - start - 8} present")
    raw = lzf_decompress(data[start + 8:start + 8 + compressed], uncompressed, path)
    # unpacked, the data are one block per field (all points' x, then all y, ...), not one record per point
    columns = []
    for name in wanted:
        i = header.fields.index(name)
        columns.append(np.frombuffer(raw, dtype=header.dtypes[i], count=header.points,
                                     offset=header.points * header.field_offset(i)))
    return columns


def lzf_decompress(src: bytes, size: int, path: Path | str = "<bytes>") -> bytes:
    """Unpack liblzf's format (what PCL's binary_compressed holds) into exactly ``size`` bytes.

    Pure Python: about 0.2 s for a 114k-point scan (1.8 MB). Bounds are checked once at the end, not per
    run (a fifth of the time): a run past either end changes the output's length, which that check sees.
    """
    out = bytearray(size)
    ip = op = 0
    n = len(src)
    try:
        while ip < n:
            ctrl = src[ip]
            ip += 1
            if ctrl < 32:  # a literal run of ctrl + 1 bytes
                end = op + ctrl + 1
                out[op:end] = src[ip:ip + ctrl + 1]
                ip += ctrl + 1
            else:  # a back reference: a length and a distance back into what is unpacked
                length = ctrl >> 5
                if length == 7:
                    length += src[ip]
                    ip += 1
                ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
                ip += 1
                if ref < 0:
                    raise DataError(f"{path}: corrupt binary_compressed PCD data (a back reference before the "
                                    f"start at byte {ip})")
                length += 2
                end = op + length
                if op - ref >= length:
                    out[op:end] = out[ref:ref + length]
                else:  # an overlapping copy repeats the last op - ref bytes
                    out[op:end] = (out[ref:op] * (length // (op - ref) + 1))[:length]
            op = end
    except IndexError:
        raise DataError(f"{path}: corrupt binary_compressed PCD data (cut off in a back reference)") from None
    if op != size or len(out) != size:
        raise DataError(f"{path}: corrupt binary_compressed PCD data (it unpacks to {min(op, len(out))} bytes, "
                        f"its header says {size})")
    return bytes(out)
