"""Reading and writing the files every source shares: RGB images, LiDAR point files, YAML, atomic text writes.

Every reader raises :class:`~regnet_pl.data.frame.DataError` naming the file and the fault, so a bad
file never surfaces as a numpy or PIL traceback.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import os
import re
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pykitti.utils
import yaml
from PIL import Image, UnidentifiedImageError

from regnet_pl.data.frame import DataError
from regnet_pl.data.pcd import check_pcd_size, load_pcd

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
POINT_SUFFIXES = (".bin", ".npy", ".pcd")
_BYTES_PER_POINT = 16  # KITTI .bin: float32 x, y, z, reflectance


def check_image_size(path: Path, size: tuple[int, int], expected_size: tuple[int, int], size_source: str) -> None:
    """A DataError unless image ``path``'s (height, width) ``size`` is the ``expected_size`` that ``size_source``
    states."""
    if tuple(size) != tuple(expected_size):
        raise DataError(f"{path}: image is {size[0]}x{size[1]} (height x width) but {size_source} says "
                        f"{expected_size[0]}x{expected_size[1]}")


def load_rgb(path: Path, expected_size: tuple[int, int], size_source: str) -> np.ndarray:
    """H×W×3 uint8 RGB image; its (height, width) must equal ``expected_size`` (stated by ``size_source``)."""
    try:
        with Image.open(path) as im:
            # The size is in the header: compare it before paying for the decode.
            check_image_size(path, (im.size[1], im.size[0]), expected_size, size_source)
            sixteen_bit = _sixteen_bit(im)  # from the header's tiles, which decoding (and PNG's EXIF) empties
            _check_upright(im, path)
            if im.mode.startswith("I"):
                return _grey_to_rgb8(np.asarray(im), im.mode, path)
            # As pykitti.utils.load_image (Image.open(...).convert("RGB")), header checked first; np.array
            # (not asarray) so the frame is writable, which torch.from_numpy wants.
            rgb = np.array(im if im.mode == "RGB" else im.convert("RGB"))
            if sixteen_bit and rgb.size and rgb.max() < 4096 >> 8:  # PIL keeps a 16-bit colour PNG's top 8 bits
                _warn_twelve_bit(path)
            return rgb
    except (UnidentifiedImageError, OSError, SyntaxError, Image.DecompressionBombError) as err:
        raise DataError(f"{path}: unreadable image ({err})") from err


_EXIF_ORIENTATION = 0x0112
_ORIENTATIONS = {2: "mirrored", 3: "rotated 180°", 4: "flipped", 5: "transposed", 6: "rotated 90°",
                 7: "transversed", 8: "rotated 270°"}


def _check_upright(im: Image.Image, path: Path) -> None:
    """Refuse an EXIF orientation tag: PIL reads the stored pixels, while cv2.imread and most viewers and
    calibration tools show them turned, so K from such a tool would not fit the image read here."""
    orientation = im.getexif().get(_EXIF_ORIENTATION, 1)
    if orientation != 1:
        raise DataError(
            f"{path}: the image's EXIF orientation tag says {_ORIENTATIONS.get(orientation, orientation)}: "
            f"viewers and cv2.imread show it turned, regnet reads the stored pixels, and K must fit one of "
            f"them; save the images upright without the tag (e.g. PIL.ImageOps.exif_transpose, then save)"
        )


def _grey_to_rgb8(grey: np.ndarray, mode: str, path: Path) -> np.ndarray:
    """H×W×3 uint8 from an integer grey image: 16-bit ("I;16", or "I" in older Pillow) by its top 8 bits, as
    PIL reads 16-bit colour PNGs; convert("RGB") would clip every value above 255 to white."""
    top = int(grey.max()) if grey.size else 0
    if grey.min() < 0 or top > 65535:
        raise DataError(f"{path}: integer image with values outside 0..65535 (mode {mode!r})")
    if mode.startswith("I;16") or top > 255:
        if top < 4096:
            _warn_twelve_bit(path)
        grey = grey.astype(np.uint16) >> 8
    return np.repeat(grey.astype(np.uint8)[..., None], 3, axis=2)


def _sixteen_bit(im: Image.Image) -> bool:
    """Whether the file stores 16 bits per channel (PNG's rawmode "RGB;16B", TIFF's "RGB;16N", ...)."""
    rawmodes = [t[3] if isinstance(t[3], str) else (t[3] or ("",))[0] for t in im.tile]
    return any(isinstance(r, str) and ";16" in r for r in rawmodes)


def _warn_twelve_bit(path: Path) -> None:
    warnings.warn(f"{path}: 16-bit image whose values stay below 4096 (12-bit data?) reads almost black by its top "
                  "8 bits; save it scaled to the full 16 bits or as 8-bit", stacklevel=4)


def image_header_size(path: Path) -> tuple[int, int]:
    """(height, width) of an image from its header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as err:
        raise DataError(f"{path}: unreadable image ({err})") from err


def load_points(path: Path) -> np.ndarray:
    """N×4 float32 (x, y, z, reflectance) in the LiDAR frame, metres, from a KITTI ``.bin``, a ``.npy`` or a
    PCL ``.pcd`` (:mod:`regnet_pl.data.pcd`).

    ``.npy`` may be N×3 (reflectance set to 0) or N×4. Points with non-finite coordinates are dropped with a
    warning naming the file and the count (an organized ``.pcd``'s pixels without a return silently), a non-finite
    reflectance is read as 0 with one; an empty scan (before or after dropping) is a DataError.
    """
    suffix = path.suffix.lower()
    if suffix == ".bin":
        points = _load_bin(path)
    elif suffix == ".npy":
        points = _load_npy(path)
    elif suffix == ".pcd":
        points, returns = load_pcd(path)
        if not returns.all():
            points = points[returns]
    else:
        raise DataError(f"{path}: unknown point file type {path.suffix!r} (expected one of {POINT_SUFFIXES})")
    if not np.isfinite(points).all():  # the per-point mask costs 25x more: only build it when needed
        finite = np.isfinite(points[:, :3]).all(axis=1)
        if not finite.all():
            bad = int((~finite).sum())
            warnings.warn(f"{path}: dropped {bad} of {len(points)} points with NaN/inf coordinates", stacklevel=2)
            points = points[finite]
        reflectance = ~np.isfinite(points[:, 3])
        if reflectance.any():
            # a point's place is all the projection needs: a sensor without reflectance was "no finite points"
            warnings.warn(f"{path}: the reflectance of {int(reflectance.sum())} of {len(points)} points is NaN/inf, "
                          "read as 0", stacklevel=2)
            points = points.copy() if not points.flags.writeable else points
            points[reflectance, 3] = 0.0
    if len(points) == 0:
        raise DataError(f"{path}: empty scan (no finite points)")
    check_point_layout(points, path, reflectance=suffix == ".bin")
    return points


# No LiDAR returns from 10 km; a scan with such points is another layout read as float32 x, y, z, reflectance.
_MAX_RANGE_M = 1e4
# A few stray values are a sensor's glitches; more than this share is the wrong layout.
_LAYOUT_FRACTION = 0.01
# No LiDAR's typical return is this far: the KITTI sample's median point is 4.8 m away, in centimetres 481 m.
_MAX_MEDIAN_RANGE_M = 200.0
_MEDIAN_SAMPLE = 1000  # points the median is taken over: within a few % at ~40 µs per load


def check_point_layout(points: np.ndarray, path: Path | str, reflectance: bool = False) -> None:
    """Refuse a scan whose numbers cannot be x, y, z (metres) and, in a .bin, a reflectance >= 0: float64 values,
    N×3 floats, millimetres or centimetres pass the size checks and would calibrate to nonsense. ``points``
    are finite (load_points drops the others first)."""
    # every scan is read for every training sample: two whole-array reductions decide for nearly all of them
    if points.min() < -_MAX_RANGE_M or points.max() > _MAX_RANGE_M:
        far = float(np.mean(np.abs(points[:, :3]).max(axis=1) > _MAX_RANGE_M))
        if far > _LAYOUT_FRACTION:
            raise DataError(f"{path}: {100 * far:.0f} % of the points lie beyond {_MAX_RANGE_M:g} m; expected "
                            "float32 metres (is it float64, or millimetres?)")
    sample = points[::max(1, len(points) // _MEDIAN_SAMPLE), :3]
    squared = np.einsum("ij,ij->i", sample, sample)
    median = math.sqrt(float(np.partition(squared, len(squared) // 2)[len(squared) // 2]))
    if median > _MAX_MEDIAN_RANGE_M:
        # passes the 10 km test above, and the translation would come out 100× too large
        raise DataError(f"{path}: the median point lies {median:.0f} m from the LiDAR; expected metres (is the scan in "
                        f"centimetres?)")
    if reflectance and points[:, 3].min() < 0 and (negative := float(np.mean(points[:, 3] < 0))) > _LAYOUT_FRACTION:
        raise DataError(f"{path}: {100 * negative:.0f} % of the points have a negative reflectance; a KITTI .bin "
                        "holds float32 x, y, z, reflectance >= 0 per point (is it N×3, or float64?)")


def _check_bin_size(path: Path) -> None:
    try:
        size = path.stat().st_size
    except OSError as err:
        raise DataError(f"{path}: cannot read point file ({err})") from err
    if size % _BYTES_PER_POINT:
        raise DataError(
            f"{path}: size {size} bytes is not a multiple of {_BYTES_PER_POINT} "
            "(expected float32 x, y, z, reflectance per point); the file is truncated or not a KITTI scan"
        )


def check_point_file_sizes(paths: Sequence[Path]) -> None:
    """Refuse the first truncated KITTI ``.bin`` or binary ``.pcd`` among ``paths`` by its size (and a PCD's header)
    alone: training checks its drives so before the first step instead of meeting the file in a DataLoader worker
    hours later. Warns once when scans are LZF-compressed PCDs, which unpack in Python at ~0.2 s a scan."""
    compressed, error = [], None
    for path in paths:
        try:
            suffix = path.suffix.lower()
            if suffix == ".bin":
                _check_bin_size(path)
            elif suffix == ".pcd" and check_pcd_size(path) == "binary_compressed":
                compressed.append(path)
        except DataError as err:  # the first one is raised, after the warning about the others
            error = error or err
    if compressed:
        warnings.warn(f"{len(compressed)} of {len(paths)} scans (e.g. {compressed[0]}) are binary_compressed PCD "
                      "files, which regnet-pl unpacks in Python, about 0.2 s per 100k points: write them as binary "
                      "PCD (pcl_convert_pcd_ascii_binary IN OUT 1) for fast reading",
                      stacklevel=2)
    if error is not None:
        raise error


def _load_bin(path: Path) -> np.ndarray:
    _check_bin_size(path)
    try:
        return pykitti.utils.load_velo_scan(str(path))
    except OSError as err:
        raise DataError(f"{path}: cannot read point file ({err})") from err


def _load_npy(path: Path) -> np.ndarray:
    try:
        with path.open("rb") as fh:
            is_npy = fh.read(6) == b"\x93NUMPY"
        # np.load takes any other bytes for a pickle and says to allow_pickle: wrong advice for a scan
        array = np.load(path, allow_pickle=False) if is_npy else None
    except (OSError, ValueError) as err:
        if "Object arrays" in str(err):
            raise DataError(f"{path}: holds Python objects, not a float array of points") from None
        raise DataError(f"{path}: unreadable .npy point file ({err})") from err
    if array is None:
        raise DataError(f"{path}: not a .npy file (no NumPy header); save points with np.save")
    if array.ndim != 2 or array.shape[1] not in (3, 4):
        raise DataError(f"{path}: points have shape {array.shape}, expected N×3 (x,y,z) or N×4 (x,y,z,r)")
    if not np.issubdtype(array.dtype, np.floating):
        # Integer points would be in unknown units (mm? cm?): refuse rather than guess.
        raise DataError(f"{path}: points have dtype {array.dtype}, expected float32/float64 metres")
    points = np.zeros((len(array), 4), dtype=np.float32)
    points[:, : array.shape[1]] = array
    return points


def pair_by_stem(
    first: dict[str, Path], second: dict[str, Path], first_dir: Path, second_dir: Path, dropped_ok: bool = False
) -> list[str]:
    """Sorted stems present in both; a stem in only one folder is a DataError naming both folders. With
    ``dropped_ok`` (a recording known to have lost frames, e.g. KITTI raw's 2011_09_26 drive 0009), stems in one
    folder only are left out with a warning, unless they are more than a tenth of the frames."""
    only_first = sorted(set(first) - set(second))
    only_second = sorted(set(second) - set(first))
    common = sorted(set(first) & set(second))
    if (only_first or only_second) and dropped_ok and len(common) >= 0.9 * max(len(first), len(second)):
        root = Path(os.path.commonpath([first_dir, second_dir]))
        warnings.warn(f"{root}: {len(only_first)} frame(s) of {first_dir.relative_to(root)}/ have no file in "
                      f"{second_dir.relative_to(root)}/ and {len(only_second)} the other way round (e.g. "
                      f"{(only_first or only_second)[0]}); the {len(common)} frames with both are read",
                      stacklevel=2)
        return common
    if only_first or only_second:

        def _some(stems: list[str]) -> str:
            return ", ".join(stems[:5]) + (f" ... (+{len(stems) - 5})" if len(stems) > 5 else "")

        def _ignored(folder: Path, taken: dict[str, Path]) -> str:
            # a .bmp or .tif is no frame: "0 files" beside a folder full of them read as a wrong path
            others = sorted(p.name for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                            and p not in taken.values()) if folder.is_dir() else []
            return f" (and {len(others)} of a type it does not read, e.g. {others[0]})" if others else ""

        parts = [f"{first_dir} has {len(first)} files{_ignored(first_dir, first)}, {second_dir} has "
                 f"{len(second)}{_ignored(second_dir, second)}"]
        if only_first:
            parts.append(f"only in {first_dir.parent.name}/{first_dir.name}/: {_some(only_first)}")
        if only_second:
            parts.append(f"only in {second_dir.parent.name}/{second_dir.name}/: {_some(only_second)}")
        raise DataError("images and scans do not pair up: " + "; ".join(parts))
    if not first:
        raise DataError(f"{first_dir} and {second_dir} hold no frames")
    return sorted(first)


def frame_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """The files in ``folder`` with one of ``suffixes`` that can be frames, sorted; the folder must exist."""
    if not folder.is_dir():
        raise DataError(f"{folder}: missing folder")
    # dot files are not frames: macOS writes "._<name>" beside every file it copies to a foreign disk
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes and not p.name.startswith("."))


def list_by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """stem -> file for the files in ``folder`` with one of ``suffixes``; the folder must exist."""
    files: dict[str, Path] = {}
    for path in frame_files(folder, suffixes):
        if path.stem in files:
            raise DataError(
                f"{folder}: two files for frame {path.stem!r}: {files[path.stem].name}, {path.name}"
            )
        files[path.stem] = path
    return files


class _RepeatedKey(Exception):
    pass


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key that a mapping repeats (PyYAML keeps the last one: an appended
    ``T_cam_velo`` block would silently replace the calibration above it)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[object, int] = {}
        end = -1  # where the previous entry's value ends: a key node that starts before it is an alias
        for key_node, value_node in node.value:
            alias, end = key_node.start_mark.index < end, max(end, value_node.end_mark.index)
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # `<<: *base` keys may be overridden: that is what merging is for
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:
                continue  # an unhashable key: the base class says so
            line = key_node.start_mark.line + 1
            if first is not None:
                # an alias's node is its anchor's, and so is its line
                where = (f"line {first}, and again through an alias of the anchor on line {line}" if alias
                         else f"line {line}" if first == line else f"lines {first} and {line}")
                raise _RepeatedKey(f"key {key!r} appears more than once in one mapping ({where})")
            seen[key] = line
        return super().construct_mapping(node, deep)


def load_yaml(path: Path | str) -> object:
    """The YAML (or JSON) document in ``path``; a DataError naming the file when it cannot be read, is not
    UTF-8, is not valid YAML or repeats a key in a mapping. An empty file is ``None``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise DataError(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}); "
                        f"save it as UTF-8") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except _RepeatedKey as err:
        raise DataError(f"{path}: {err}") from None
    except yaml.MarkedYAMLError as err:
        # one line: PyYAML's own message quotes the text around the fault over several
        mark = err.problem_mark or err.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise DataError(f"{path}: not valid YAML{where}: {'; '.join(filter(None, (err.problem, err.context)))}") \
            from None
    except (yaml.YAMLError, ValueError, OverflowError) as err:
        # PyYAML's constructors raise a bare ValueError for a date like 2024-02-30
        raise DataError(f"{path}: not valid YAML ({err})") from None


def sha256_file(path: Path | str, chunk_bytes: int = 1 << 20) -> str:
    """The SHA-256 of the file ``path`` (hex), read in chunks: a checkpoint need not fit in memory twice."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename: never half-written."""
    return atomic_write_bytes(path, text.encode())


def _new_file_mode() -> int:
    """The mode ``open()`` gives a new file under this process's umask (mkstemp's own 0600 would make every
    result unreadable to the rest of a team)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


_NEW_FILE_MODE = _new_file_mode()


def atomic_write_bytes(path: Path, data: bytes | memoryview, follow_symlinks: bool = True) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename: never half-written.
    The file gets the permissions of a plainly created one (umask applied). A symlink is written through (its
    target replaced, the link kept) unless ``follow_symlinks`` is False (the link replaced); a path that is not a
    regular file (a device, a pipe) is refused."""
    path = Path(path)
    # the rename replaced a symlink by a file, and /dev/full (as root) by the results
    target = Path(os.path.realpath(path)) if follow_symlinks else path
    if target.exists() and not target.is_file():
        raise ValueError(f"{path}: is not a regular file (a device or a pipe?); results go to a file")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _NEW_FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.filename is None:  # a full disk said "[Errno 28]" and nothing of where
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    return path


def byte_size(n: float) -> str:
    """``n`` bytes for a message: in GiB from 1 GiB up, else in MiB."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def path_str(value: Any) -> Any:
    """A path-like ``value`` as its str, anything else as it is: hparams keep a str, since a PosixPath in them
    leaves a checkpoint that no weights-only load reads."""
    return os.fspath(value) if isinstance(value, os.PathLike) else value


def written_path(path: Path | str) -> Path:
    """The file a write to ``path`` lands in: the file a symlink names (atomic writes replace the target, not the
    link), else ``path``."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def check_output_path(path: Path | str, option: str, *, folder: bool) -> Path:
    """``path`` as a Path, refused (ValueError naming ``option``) before any work when it cannot be written:
    a folder where a file goes, a file where a folder goes, a parent that is a file or a read-only folder."""
    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        raise ValueError(f"{option} {path}: exists and is {'not ' if folder else ''}a folder")
    if not folder and path.exists() and not path.is_file():
        # written whole at the end, by a rename that would replace a device (/dev/full as root) by a file
        raise ValueError(f"{option} {path}: exists and is not a regular file (a device or a pipe?); give a file "
                         "path")
    # a file is written through a symlink (atomic_write_bytes), beside the file the link names: that folder, not the
    # link's, must be writable, or the results were lost at the end of the work
    target = path if folder else written_path(path)
    via = f" (the folder of {target}, which the link names)" if target != path else ""
    parent = next(p for p in target.parents if p.exists())  # the filesystem root always exists
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is a file, not a folder{via}")
    # files are written beside their final name and renamed, so it is the folder that must be writable
    where = path if folder and path.exists() else parent
    if not os.access(where, os.W_OK):
        raise ValueError(f"{option} {path}: {where} is not writable{via}")
    return path


def check_not_input(path: Path | str, option: str, *, files: Sequence[Path | str] = (),
                    folders: Sequence[Path | str] = ()) -> None:
    """Refuse (ValueError naming ``option``, before any work) an output ``path`` that is one of the input
    ``files`` or lies in one of the input ``folders``: results never replace what they were computed from, and
    never land among a recording's frames (an extra file in ``images/`` breaks the pairing)."""
    real = Path(os.path.realpath(path))
    for f in files:
        if real == Path(os.path.realpath(f)):
            raise ValueError(f"{option} {path}: is the input file {f}; choose another path")
    for d in folders:
        d_real = Path(os.path.realpath(d))
        if real == d_real or d_real in real.parents:
            raise ValueError(f"{option} {path}: lies in the input folder {d}; write results outside the recording")


def not_found(path: Path | str, what: str = "config") -> str:
    """``<path>: <what> not found``, and for a path relative to the working folder where regnet-pl's own ``conf/``
    would be: that it is looked for there (a default such as conf/cpu_small.yaml, run from another folder)."""
    path = Path(path)
    where = ""
    if not path.is_absolute() and path.parts[:1] == ("conf",):
        where = (f" in {Path.cwd()} (conf/ is regnet-pl's own: run the command in its checkout, or give the "
                 "file's path)")
    return f"{path}: {what} not found{where}"


def did_you_mean(name: object, known: Sequence[str], prefix: str = "") -> str:
    """`` (did you mean <prefix><closest>?)`` for a misspelt key or option close to one of ``known``, else ``""``."""
    near = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    return f" (did you mean {prefix}{near[0]}?)" if near else ""


def check_numbers(value: object, where: str) -> None:
    """Refuse YAML/JSON values that NumPy would turn into numbers but a person did not mean as one: ``true``,
    ``"0.05"`` or ``null`` inside a matrix (nested lists; arrays pass)."""
    if isinstance(value, list | tuple):
        for v in value:
            check_numbers(v, where)
    elif isinstance(value, bool) or not isinstance(value, int | float | np.ndarray | np.number):
        hint = ""
        if isinstance(value, str) and _SCIENTIFIC.fullmatch(value.strip()):
            # YAML 1.1 (PyYAML) takes a float only with a dot and a signed exponent
            hint = f"; YAML reads {value} as text: write it as {yaml_float(float(value))}"
        raise DataError(f"{where}: expected numbers, got {value!r} ({type(value).__name__}){hint}")
    elif isinstance(value, int) and not -_LARGEST_FLOAT <= value <= _LARGEST_FLOAT:
        # NumPy's float conversion would raise a bare OverflowError
        raise DataError(f"{where}: the integer {str(value)[:12]}… ({len(str(value))} digits) is too large for a number")


_LARGEST_FLOAT = int(np.finfo(np.float64).max)


_SCIENTIFIC = re.compile(r"[-+]?\d*\.?\d+[eE][-+]?\d+")


def yaml_float(value: float) -> str:
    """``value`` as Python's shortest round-tripping text, in a form YAML 1.1 (PyYAML) reads as a float:
    ``1e-05`` → ``1.0e-05``."""
    text = repr(float(value))
    mantissa, e, exponent = text.partition("e")
    if e and "." not in mantissa:
        text = f"{mantissa}.0e{exponent}"
    return text


def check_intrinsics(K: object, where: str) -> np.ndarray:
    """``K`` as a 3×3 float64 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels, fx, fy > 0."""
    check_numbers(K, f"{where}: K")
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as err:  # NumPy's words ("inhomogeneous shape after 1 dimensions") are not a user's
        raise DataError(f"{where}: K must be a 3x3 matrix of numbers, three rows of three; got {K!r}") from err
    if K.shape != (3, 3):
        raise DataError(f"{where}: K must be a finite 3x3 matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise DataError(f"{where}: K must be a finite 3x3 matrix, got {K.tolist()}")
    # a tolerance: calibration tools write 1e-13 for a zero and 0.9999999999999999 for a one
    if max(abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1])) > 1e-9 * max(1.0, abs(K[0, 0])) or abs(K[2, 2] - 1) > 1e-9:
        raise DataError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{where}: K's focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


# how far (a fraction of the image's width or height) a principal point may lie from the image's centre before a
# warning: a few percent for most cameras, ~15 % for an off-centre region of interest. Not a quarter: the K of the
# camera's half-size stream puts a centred principal point half a pixel less than a quarter from the centre
MAX_PRINCIPAL_POINT_OFFSET = 0.2


# a camera image's smallest side: below it an image_size is a slip (a size in hundreds of pixels, a crop's offset),
# and the network would see a few pixels blown up to its input size
MIN_IMAGE_SIDE_PX = 32
# beyond it no pinhole image (an undistorted fisheye's included) is of any use: its corners are stretched without end
MAX_FIELD_OF_VIEW_DEG = 170.0


def check_camera(K: np.ndarray, image_size: tuple[int, int], where: str, size_source: str,
                 K_source: str | None = None) -> None:
    """A DataError unless the (height, width) image that ``size_source`` states is at least
    :data:`MIN_IMAGE_SIDE_PX` a side and K's principal point lies in it: outside it, every point projects far from
    where the camera saw it (a K for another image size). ``K_source``: the file K was read from, for the
    message when ``where`` does not name it."""
    (cx, cy), (height, width) = K[:2, 2], image_size
    if min(height, width) < MIN_IMAGE_SIDE_PX:
        raise DataError(f"{where}: {size_source} states a {height}x{width} (height x width) image; a camera image is "
                        f"at least {MIN_IMAGE_SIDE_PX} px a side")
    for axis, focal, side in (("fx", K[0, 0], width), ("fy", K[1, 1], height)):
        view = float(np.degrees(2 * np.arctan2(side / 2, focal)))
        if view > MAX_FIELD_OF_VIEW_DEG:
            # a focal length in mm squeezes the whole scan into a few pixels, and every check of points in view passed
            of = f" ({K_source})" if K_source else ""
            raise DataError(f"{where}: K's {axis} = {focal:g} px{of} gives the {side}-px image a field of view of "
                            f"{view:.1f}°, more than a pinhole camera's {MAX_FIELD_OF_VIEW_DEG:g}°: is K in "
                            "millimetres? (in pixels: the focal length in mm × pixels per mm of the sensor)")
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        raise DataError(f"{where}: K's principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the "
                        f"{height}x{width} (height x width) image that {size_source} states"
                        + (": is the size given as width x height?" if 0 <= cx < height and 0 <= cy < width
                           else ""))
    off = max(abs(cx - (width - 1) / 2) / width, abs(cy - (height - 1) / 2) / height)
    if off > MAX_PRINCIPAL_POINT_OFFSET:
        # inside the image, yet where no lens puts it: the K of a larger image, or a size given the wrong way
        warnings.warn(f"{where}: K's principal point (cx, cy) = ({cx:g}, {cy:g}) lies {off:.0%} of the image's "
                      f"size from the centre of the {height}x{width} (height x width) image that {size_source} "
                      "states: is K for another image size, or the size given as width x height?", stacklevel=3)


def check_rigid(T: np.ndarray, what: str, tol: float = 1e-4) -> np.ndarray:
    """``T`` as a 4×4 float64 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"{what}: expected a 4x4 transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise DataError(f"{what}: transform has NaN/inf entries")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise DataError(f"{what}: last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol:
        # a rotation copied with 3 decimals is off by ~1e-3: say what to do, not only that it is no rotation
        rounded = (f"; its entries look rounded: write them with 6 or more decimals (the limit is {tol:g})"
                   if err < 1e-2 else "")
        raise DataError(f"{what}: rotation part is not a proper rotation (|R R^T - I| = {err:.2e}){rounded}")
    if np.linalg.det(R) < 0:  # orthonormal, yet no rotation: |R R^T - I| alone read as a rounding error
        raise DataError(f"{what}: rotation part is a reflection (det = {np.linalg.det(R):.4f}): one axis is mirrored, "
                        "e.g. a left-handed frame or one sign flipped")
    return T
