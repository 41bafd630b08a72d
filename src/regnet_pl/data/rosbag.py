"""``regnet bag BAG --out DIR``: a ROS 1 bag (``.bag``) or ROS 2 bag (a folder with ``metadata.yaml`` and ``.db3``
or ``.mcap`` files) converted into an own-rig folder (docs/own_rig.md), without ROS: read with the pure-Python
``rosbags`` package (``pip install 'regnet-pl[ros]'``), imported only when a bag is read.

* ``images/<sec>.<nsec 9 digits>.png``: ``sensor_msgs/msg/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16,
  bayer_*8/16, demosaiced with OpenCV) or ``sensor_msgs/msg/CompressedImage`` (decoded with ``cv2.imdecode``),
  named by the header stamp (``--stamps record``: the bag's record time) in the decimal seconds that ``regnet pair``
  reads by default.
* ``points/<sec>.<nsec>.npy``: N×4 float32 x, y, z, reflectance (the first of intensity, reflectance, i; else 0)
  from ``sensor_msgs/msg/PointCloud2``, as stored (the LiDAR's frame); NaN points, and an organized cloud's
  all-zero ones, are left out as the ``.pcd`` reader leaves them out.
* ``frames.csv``: each scan with the image nearest in time (:func:`regnet_pl.data.pairing.pair_by_time`); only the
  paired messages are written.
* ``calib.yaml``: K, the image size and the distortion from ``sensor_msgs/msg/CameraInfo`` (or a camera_info YAML
  file, ``--camera-info``), ``T_cam_velo`` from
  the chain of ``/tf_static`` (else ``/tf``) transforms between the cloud's and the image's ``header.frame_id``,
  or from ``--T-cam-velo``.

The bag is read twice: once for the stamps, the calibration and the transforms (every check runs before a file is
written), once for the paired messages. Everything is written into a hidden sibling of ``--out`` that is renamed
into place at the end, so an interrupted conversion leaves no half-written rig folder.
"""

from __future__ import annotations

import argparse
import errno
import os
import shutil
import sys
import tempfile
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from tqdm import tqdm

from regnet_pl.data.distortion import MODELS, Distortion
from regnet_pl.data.files import (
    check_camera,
    check_intrinsics,
    check_not_input,
    check_output_path,
    check_rigid,
    load_yaml,
)
from regnet_pl.data.frame import DataError
from regnet_pl.data.pairing import FRAMES_CSV, pair_by_time, pair_stamps, write_frames_csv
from regnet_pl.data.pcd import REFLECTANCE_FIELDS
from regnet_pl.data.rig import RIG_CALIB, write_rig_calib
from regnet_pl.exits import program

INSTALL_HINT = "pip install 'regnet-pl[ros]'"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POINTS_TYPE = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf_static", "/tf")  # in this order: a static transform wins over a /tf one of the same two frames
STAMPS = ("header", "record")  # what pairs and names the messages: their header stamps, or the bag's record times
CLOCKS_APART_NS = 10**9  # a nearest image this far from a scan: the clocks differ, no tolerance mends it
T_OPTION_HINT = ("give --T-cam-velo FILE (a 4×4 matrix as 16 numbers, or a calib.yaml) or --T-cam-velo and 16 "
                 "numbers, row by row: LiDAR → camera optical frame (z forward, x right, y down), metres")

# sensor_msgs/msg/Image encoding -> (channels, dtype, conversion to what cv2.imwrite takes: BGR or grey)
_BAYER = {"rggb": cv2.COLOR_BayerBG2BGR, "bggr": cv2.COLOR_BayerRG2BGR,  # cv_bridge's mapping: OpenCV names
          "gbrg": cv2.COLOR_BayerGR2BGR, "grbg": cv2.COLOR_BayerGB2BGR}  # a pattern by its second row
ENCODINGS: dict[str, tuple[int, str, int | None]] = {
    "rgb8": (3, "u1", cv2.COLOR_RGB2BGR), "bgr8": (3, "u1", None),
    "rgba8": (4, "u1", cv2.COLOR_RGBA2BGR), "bgra8": (4, "u1", cv2.COLOR_BGRA2BGR),
    "mono8": (1, "u1", None), "mono16": (1, "u2", None),
    **{f"bayer_{p}{bits}": (1, dtype, code) for p, code in _BAYER.items()
       for bits, dtype in (("8", "u1"), ("16", "u2"))},
}
# sensor_msgs/msg/PointField datatypes
_FIELD_TYPES = {1: ("i1", "INT8"), 2: ("u1", "UINT8"), 3: ("i2", "INT16"), 4: ("u2", "UINT16"), 5: ("i4", "INT32"),
                6: ("u4", "UINT32"), 7: ("f4", "FLOAT32"), 8: ("f8", "FLOAT64")}


def _rosbags():
    """rosbags' AnyReader and the errors its readers raise for a bad bag, imported here: regnet-pl runs without."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Reader1Error
        from rosbags.rosbag2 import ReaderError as Reader2Error
        from rosbags.serde import SerdeError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise DataError(f"regnet bag reads bags with the rosbags package, which is not installed: {INSTALL_HINT}") \
            from None

    def reader(paths: list[Path]) -> object:
        # ROS 2 bags before Iron (Foxy, Galactic, Humble's .db3) hold no message definitions: take Humble's
        return AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    return reader, (AnyReaderError, Reader1Error, Reader2Error, SerdeError)


def bag_paths(paths: Sequence[Path]) -> list[Path]:
    """What rosbags opens for ``paths``: ROS 1 ``.bag`` files (a split recording's parts), or one ROS 2 bag folder
    (given as the folder, its metadata.yaml or one of its .db3/.mcap files)."""
    if not paths:
        raise ValueError("give a bag: a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml and .db3/.mcap files)")
    out = []
    for path in paths:
        if not path.exists():
            raise DataError(f"{path}: no such bag file or folder")
        if path.is_file() and path.suffix in (".db3", ".mcap") or path.name == "metadata.yaml":
            if (path.parent / "metadata.yaml").is_file():
                path = path.parent  # rosbags opens a ROS 2 bag by its folder
            else:
                raise DataError(f"{path}: a ROS 2 bag file without its folder's metadata.yaml (ros2 bag reindex "
                                f"{path.parent} writes it)")
        elif path.is_dir():
            if not (path / "metadata.yaml").is_file():
                inside = sorted(p.name for p in path.glob("*.bag"))
                hint = f"; it holds ROS 1 bags: pass {', '.join(inside[:3])}" if inside else ""
                if not inside and (any(path.glob("*.db3")) or any(path.glob("*.mcap"))):
                    hint = f" (a recording that was cut: ros2 bag reindex {path} writes it)"
                raise DataError(f"{path}: not a ROS 2 bag folder (no metadata.yaml){hint}")
        elif path.name.endswith(".bag.active"):
            raise DataError(f"{path}: a recording that was cut (rosbag's .active file): rosbag reindex {path}, then "
                            f"pass the {path.name.removesuffix('.active')} it writes")
        elif path.suffix != ".bag":
            raise DataError(f"{path}: not a bag (expected a ROS 1 .bag file or a ROS 2 bag folder)")
        out.append(path)
    if len(out) > 1 and any(p.is_dir() for p in out):
        raise ValueError("several bags are the parts of one ROS 1 recording (.bag files); give a ROS 2 bag folder "
                         "alone")
    return out


@contextmanager
def open_bag(paths: Sequence[Path]) -> Iterator[object]:
    """An open rosbags AnyReader; a bag that rosbags cannot open is a DataError naming it."""
    AnyReader, errors = _rosbags()
    where = ", ".join(map(str, paths))
    try:
        reader = AnyReader(list(paths))
        reader.open()
    except Exception as err:  # rosbags' own errors, and its storages' (sqlite, apsw, mcap, lz4, zstd) on a bad file
        hint = "" if isinstance(err, errors) else ", truncated or corrupt"
        if any(p.suffix == ".bag" for p in paths) and "index" in str(err).lower():
            hint += "; rosbag reindex repairs a bag whose recording was cut"
        raise DataError(f"{where}: not a readable bag{hint} ({_reason(err)})") from None
    try:
        yield reader
    finally:
        reader.close()


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:200] + "…"


def _messages(reader, connections, where: str) -> Iterator[tuple[object, int, object]]:
    """(connection, bag time ns, message) of ``connections``; a message that cannot be read is a DataError."""
    try:
        for connection, timestamp, raw in reader.messages(connections=connections):
            yield connection, timestamp, reader.deserialize(raw, connection.msgtype)
    except Exception as err:  # what rosbags and its storages raise on a cut or damaged file (apsw.CorruptError, ...)
        raise DataError(f"{where}: truncated or corrupt bag: a message cannot be read ({_reason(err)})") from None


def _describe(topics: dict, types: Sequence[str] | None = None) -> str:
    rows = [f"{name} ({info.msgtype}, {info.msgcount} messages)" for name, info in sorted(topics.items())
            if types is None or info.msgtype in types]
    return ", ".join(rows) or "none"


def pick_topic(topics: dict, given: str | None, types: Sequence[str], option: str, where: str) -> str:
    """The topic ``given`` (it must exist with one of ``types``), or the bag's only topic of ``types``."""
    kinds = " or ".join(types)
    if given is not None:
        if given not in topics:
            raise DataError(f"{where}: no topic {given} ({option}); its {kinds} topics: {_describe(topics, types)}")
        if topics[given].msgtype not in types:
            raise DataError(f"{where}: {given} holds {topics[given].msgtype}, {option} takes {kinds}; those topics: "
                            f"{_describe(topics, types)}")
        chosen = given
    else:
        candidates = sorted(name for name, info in topics.items() if info.msgtype in types)
        if len(candidates) != 1:
            what = "no" if not candidates else f"{len(candidates)}"
            listed = _describe(topics, types) if candidates else _describe(topics)
            raise DataError(f"{where}: {what} {kinds} topics, pass {option} one of: {listed}" if candidates else
                            f"{where}: no {kinds} topic (its topics: {listed})")
        chosen = candidates[0]
    if topics[chosen].msgcount == 0:
        raise DataError(f"{where}: {chosen} holds no messages")
    return chosen


def camera_info_topic(topics: dict, given: str | None, image_topic: str, where: str) -> str:
    """``given``, else the CameraInfo topic beside the image topic (``/cam/image_raw`` → ``/cam/camera_info``)."""
    if given is None:
        namespace = image_topic.removesuffix("/compressed").rsplit("/", 1)[0]
        beside = f"{namespace}/camera_info"
        if beside in topics and topics[beside].msgtype == CAMERA_INFO_TYPE:
            given = beside
        elif not any(info.msgtype == CAMERA_INFO_TYPE for info in topics.values()):
            raise DataError(f"{where}: no {CAMERA_INFO_TYPE} topic, which gives K, the image size and the distortion "
                            "(record the camera's camera_info topic with its images, or give --camera-info with its "
                            "ost.yaml)")
        else:
            # the bag's only CameraInfo may be another camera's: its K would be taken without a word
            raise DataError(f"{where}: no {beside} beside {image_topic}; pass --camera-info-topic with this "
                            f"camera's: {_describe(topics, (CAMERA_INFO_TYPE,))}")
    return pick_topic(topics, given, (CAMERA_INFO_TYPE,), "--camera-info-topic", where)


def stamp_ns(msg: object) -> int:
    """A message's header stamp, integer nanoseconds."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def message_stamp(msg: object, bag_ns: int, stamps: str) -> int:
    """What pairs and names a message (ns): its header stamp, or under ``stamps`` "record" the bag's record time."""
    return bag_ns if stamps == "record" else stamp_ns(msg)


def stamp_name(ns: int) -> str:
    """The file stem of a stamp: decimal seconds with all 9 digits of nanoseconds (``regnet pair``'s seconds)."""
    return f"{ns // 10**9}.{ns % 10**9:09d}"


def decode_image(msg: object, msgtype: str, topic: str) -> np.ndarray:
    """What ``cv2.imwrite`` writes for an Image or CompressedImage message: H×W×3 BGR or H×W grey, 8 or 16 bit."""
    when = f"{topic} at {stamp_name(stamp_ns(msg))}"
    if msgtype == "sensor_msgs/msg/CompressedImage":
        fmt = str(msg.format)
        if "compressedDepth" in fmt:
            raise DataError(f"{topic}: a depth image (format {fmt!r}), not a camera's; pass the camera's image topic")
        image = cv2.imdecode(np.frombuffer(np.asarray(msg.data, dtype=np.uint8), np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype not in (np.uint8, np.uint16):
            raise DataError(f"{when}: the compressed image (format {fmt!r}) does not decode")
        if image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        # compressed_image_transport's format is "<encoding>; <png|jpeg> compressed [<its encoding>]": a Bayer
        # image is compressed as its mosaic, which would be written as a grey checkerboard
        encoding = fmt.split(";", 1)[0].strip()
        if encoding.startswith("bayer_") and image.ndim == 2:
            if encoding not in ENCODINGS:
                raise DataError(f"{topic}: unsupported image encoding {encoding!r} (format {fmt!r}; supported: "
                                f"{', '.join(e for e in ENCODINGS if e.startswith('bayer_'))})")
            image = cv2.cvtColor(image, ENCODINGS[encoding][2])
        return image
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise DataError(f"{topic}: unsupported image encoding {encoding!r} (supported: {', '.join(ENCODINGS)})")
    channels, dtype, conversion = ENCODINGS[encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    row = width * channels * dtype.itemsize
    if step < row:  # rows would overlap: read, each would repeat the one before's pixels
        raise DataError(f"{when}: a {height}x{width} {encoding} image of step {step} bytes, shorter than a row of "
                        f"{row} bytes")
    if height == 0 or width == 0 or data.size < (height - 1) * step + row:
        raise DataError(f"{when}: a {height}x{width} {encoding} image of step {step} needs "
                        f"{(height - 1) * step + row if height else 0} bytes, the message holds {data.size}")
    rows = np.ndarray((height, width * channels), dtype=dtype, buffer=data, strides=(step, dtype.itemsize))
    image = rows.astype(dtype.newbyteorder("="), copy=True).reshape((height, width, channels)[:2 + (channels > 1)])
    return image if conversion is None else cv2.cvtColor(image, conversion)


def cloud_points(msg: object, topic: str) -> np.ndarray:
    """N×4 float32 x, y, z, reflectance of a PointCloud2, as stored: NaN points, and an organized cloud's all-zero
    ones (pixels without a return), left out."""
    fields = {f.name: f for f in msg.fields}
    names = " ".join(f.name for f in msg.fields) or "none"
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise DataError(f"{topic}: the PointCloud2 has no {', '.join(missing)} field (its fields: {names})")
    reflectance = next((f for f in REFLECTANCE_FIELDS if f in fields), None)
    wanted = ["x", "y", "z"] + ([reflectance] if reflectance else [])
    order = ">" if msg.is_bigendian else "<"
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    columns = []
    for name in wanted:
        f = fields[name]
        if f.datatype not in _FIELD_TYPES or int(f.count) != 1:
            raise DataError(f"{topic}: field {name!r} has datatype {f.datatype} and count {f.count}, expected one "
                            f"value of a PointField type (fields: {names})")
        code, label = _FIELD_TYPES[f.datatype]
        if name in ("x", "y", "z") and code[0] != "f":
            raise DataError(f"{topic}: field {name!r} is {label}, expected FLOAT32 or FLOAT64 metres (fields: {names})")
        if int(f.offset) + int(code[1]) > point_step:
            raise DataError(f"{topic}: field {name!r} at byte {f.offset} lies outside the point_step of {point_step}")
        columns.append((int(f.offset), np.dtype(order + code)))
    n = height * width
    if n == 0:
        return np.zeros((0, 4), np.float32)
    need = (height - 1) * row_step + width * point_step
    if row_step < width * point_step:  # rows would overlap, each repeating points of the one before
        raise DataError(f"{topic} at {stamp_name(stamp_ns(msg))}: a {height}x{width} cloud of point_step {point_step} "
                        f"and row_step {row_step}, shorter than a row of {width * point_step} bytes")
    if data.size < need:
        raise DataError(f"{topic} at {stamp_name(stamp_ns(msg))}: a {height}x{width} cloud of point_step {point_step} "
                        f"and row_step {row_step} needs {need} bytes, the message holds {data.size}")
    points = np.zeros((n, 4), np.float32)
    for j, (offset, dtype) in enumerate(columns):
        points[:, j] = np.ndarray((height, width), dtype=dtype, buffer=data, offset=offset,
                                  strides=(row_step, point_step)).reshape(-1)
    xyz = points[:, :3]
    keep = np.isfinite(xyz).all(axis=1)
    if height > 1:
        keep &= (xyz != 0).any(axis=1)
    return points if keep.all() else points[keep]


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """3×3 float64 rotation of a (normalised) quaternion, ROS's x, y, z, w order."""
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-6:
        raise DataError(f"quaternion (x, y, z, w) = ({x}, {y}, {z}, {w}) is not a rotation")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def transform_matrix(transform: object) -> np.ndarray:
    """4×4 float64 of a geometry_msgs/msg/Transform: parent ← child."""
    t, q = transform.translation, transform.rotation
    T = np.eye(4)
    T[:3, :3] = quaternion_matrix(q.x, q.y, q.z, q.w)
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def _frame(name: str) -> str:
    return str(name).lstrip("/")  # ROS 1's tf_prefix era wrote "/velodyne"


def resolve_transform(edges: dict[tuple[str, str], np.ndarray], target: str, source: str
                      ) -> tuple[np.ndarray, list[str]] | None:
    """T_target_source (maps ``source`` coordinates into ``target``'s) along the chain of ``edges`` (parent, child)
    → T_parent_child, and the frames on the way; None when no chain joins them."""
    neighbours: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), T in edges.items():
        neighbours.setdefault(parent, []).append((child, T))
        inverse = np.eye(4)
        inverse[:3, :3] = T[:3, :3].T
        inverse[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        neighbours.setdefault(child, []).append((parent, inverse))
    queue, seen = deque([(target, np.eye(4), [target])]), {target}
    while queue:
        frame, T, way = queue.popleft()
        if frame == source:
            return T, way
        for other, step in neighbours.get(frame, []):
            if other not in seen:
                seen.add(other)
                queue.append((other, T @ step, [*way, other]))
    return None


def _field(msg: object, name: str) -> object:
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())  # ROS 1: K, D, R, P


def read_camera_info(path: Path) -> tuple[object, str]:
    """A camera_info YAML file (``camera_calibration``'s ost.yaml, camera_info_manager's format: image_width,
    image_height, camera_matrix, distortion_model, distortion_coefficients, optionally rectification_matrix and
    projection_matrix) as a CameraInfo for :func:`camera_calibration`, and its name."""
    if not path.is_file():
        raise DataError(f"--camera-info {path}: no such file")
    data = load_yaml(path)
    keys = ("image_width", "image_height", "camera_matrix", "distortion_model", "distortion_coefficients")
    if not isinstance(data, dict) or any(k not in data for k in keys):
        have = f" (it has {', '.join(map(str, data))})" if isinstance(data, dict) else ""
        raise DataError(f"{path}: a camera_info YAML holds {', '.join(keys)} (camera_calibration's ost.yaml){have}")

    def matrix(key: str, size: int, default: list[float] | None = None) -> list[float]:
        entry = data.get(key)
        values = entry.get("data") if isinstance(entry, dict) else None
        if entry is None and default is not None:
            return default
        try:
            values = [float(v) for v in values]
        except (TypeError, ValueError):
            values = None
        if values is None or (size and len(values) != size):
            raise DataError(f"{path}: {key} must be a mapping with data: {size or 'the'} numbers, got {entry!r}")
        return values

    size = [data["image_height"], data["image_width"]]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise DataError(f"{path}: image_width and image_height must be positive integers, got {size[1]!r}, {size[0]!r}")
    k = matrix("camera_matrix", 9)
    info = SimpleNamespace(k=k, d=matrix("distortion_coefficients", 0), distortion_model=str(data["distortion_model"]),
                           r=matrix("rectification_matrix", 9, [1.0, 0, 0, 0, 1, 0, 0, 0, 1]),
                           p=matrix("projection_matrix", 12, [*k[:3], 0.0, *k[3:6], 0.0, *k[6:], 0.0]),
                           height=size[0], width=size[1])
    return info, str(path)


def camera_calibration(info: object, image_topic: str, where: str) -> tuple[np.ndarray, tuple[int, int],
                                                                             Distortion | None, str]:
    """K, (height, width), the distortion (None: none) and what they were taken from, of a CameraInfo."""
    K = np.asarray(_field(info, "k"), dtype=np.float64).reshape(3, 3)
    if not K.any():
        raise DataError(f"{where}: K is all zeros: the camera was not calibrated when the bag was recorded")
    size = (int(info.height), int(info.width))
    leaf = image_topic.removesuffix("/compressed").rsplit("/", 1)[-1]
    if leaf.startswith("image_rect"):  # image_proc's rectified images: P's camera, no distortion
        P = np.asarray(_field(info, "p"), dtype=np.float64).reshape(3, 4)
        R = np.asarray(_field(info, "r"), dtype=np.float64).reshape(3, 3)
        if np.abs(P[:, 3]).max() > 0 or (R.any() and np.abs(R - np.eye(3)).max() > 1e-9):
            raise DataError(f"{where}: {image_topic} holds a stereo pair's rectified images, whose frame is not the "
                            "camera's optical frame (R ≠ I, P's Tx); convert the raw image topic instead")
        return check_intrinsics(P[:, :3], where), size, None, "P (rectified images)"
    D = [float(v) for v in _field(info, "d")]
    model = str(info.distortion_model)
    if not any(D):
        return check_intrinsics(K, where), size, None, "K"
    if model in MODELS:
        most = max(MODELS[model])
        while len(D) > most and D[-1] == 0:  # drivers pad D with zeros
            D.pop()
        if model == "rational_polynomial" and len(D) < most:
            D += [0.0] * (most - len(D))  # k4..k6 = 0 is the same lens
    return check_intrinsics(K, where), size, Distortion.parse(model, D, f"{where} (D, distortion_model)"), "K, D"


def parse_T_option(values: Sequence[str]) -> np.ndarray:
    """--T-cam-velo: one file (16 numbers, or a YAML file whose T_cam_velo is the matrix) or 16 numbers."""
    option = "--T-cam-velo"
    if len(values) == 1:
        path = Path(values[0])
        if not path.is_file():
            raise DataError(f"{option} {path}: no such file (give a file or 16 numbers)")
        if path.suffix.lower() in (".yaml", ".yml", ".json"):
            data = load_yaml(path)
            matrix = data.get("T_cam_velo") if isinstance(data, dict) else data
            where = f"{path}: T_cam_velo"
        else:
            matrix, where = path.read_text(encoding="utf-8", errors="replace").replace(",", " ").split(), str(path)
    elif len(values) == 16:
        matrix, where = list(values), option
    else:
        raise ValueError(f"{option} takes a file or 16 numbers (a 4×4 matrix row by row), got {len(values)} values")
    try:
        T = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError) as err:
        raise DataError(f"{where}: expected a 4×4 matrix of 16 numbers ({_reason(err)})") from None
    return check_rigid(T, f"{where} (T_cam_velo)")


@dataclass
class BagConversion:
    """What :func:`convert_bag` wrote and dropped."""

    out: Path
    image_topic: str
    points_topic: str
    camera_info_topic: str
    frames: list[tuple[Path, Path, float]]
    image_size: tuple[int, int]
    distortion: Distortion | None
    calibration_from: str
    T_from: str
    images: int
    scans: int
    paired: int
    thinned: int = 0  # paired frames left out by --every / --max-frames
    read_s: float | None = None  # how much of the bag pass 1 read (s), where --max-frames stopped it early
    bag_s: float = 0.0  # the bag's length (s)
    repeated: int = 0  # messages whose stamp an earlier one of the topic has
    empty: int = 0  # clouds of no point
    notes: list[str] = field(default_factory=list)


@dataclass
class _Topic:
    """A topic's stamps (ns, first occurrence), repeats and the first message."""

    name: str
    stamps: set[int] = field(default_factory=set)
    repeated: int = 0
    empty: int = 0
    frame_ids: set[str] = field(default_factory=set)
    first: object = None
    lags: list[int] = field(default_factory=list)  # bag record time − header stamp (ns) of each message


def _new_folder_mode() -> int:
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o777 & ~umask


def convert_bag(bags: Sequence[Path | str], out: Path | str, image_topic: str | None = None,
                points_topic: str | None = None, info_topic: str | None = None, max_offset: float = 0.05,
                every: int = 1, max_frames: int | None = None, T_cam_velo: np.ndarray | None = None,
                progress: bool = False, camera_info: Path | str | None = None, stamps: str = "header"
                ) -> BagConversion:
    """Convert a bag (ROS 1 ``.bag`` files or a ROS 2 bag folder) into the own-rig folder ``out`` (module
    docstring); ``T_cam_velo`` (4×4, LiDAR → camera optical frame, metres) replaces the bag's transforms,
    ``camera_info`` (a camera_info YAML file, :func:`read_camera_info`) the bag's CameraInfo. ``stamps``: what
    pairs and names the messages, their ``header`` stamps or the bag's ``record`` times."""
    if not 0 < max_offset < float("inf"):
        raise ValueError(f"--max-offset must be a positive number of seconds, got {max_offset}")
    if stamps not in STAMPS:
        raise ValueError(f"--stamps must be one of {', '.join(STAMPS)}, got {stamps!r}")
    info_file = None if camera_info is None else read_camera_info(Path(camera_info))
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1 (leave it out for every frame), got {max_frames}")
    paths = bag_paths([Path(b) for b in bags])
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out}: exists and is {'not empty' if out.is_dir() else 'not a folder'}; "
                         "give a new folder")
    check_output_path(out, "--out", folder=True)
    check_not_input(out, "--out", files=[p for p in paths if p.is_file()], folders=[p for p in paths if p.is_dir()])
    where = ", ".join(map(str, paths))
    # the folder is made before the bag is read, so a parent that cannot take it fails now, not after pass 1
    created = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial"))
    except OSError as err:
        _remove_empty(created)
        raise ValueError(f"--out {out}: cannot create a folder in {out.parent}: {err.strerror}") from None
    try:
        os.chmod(tmp, _new_folder_mode())
        result = _convert(paths, where, out, tmp, image_topic, points_topic, info_topic, max_offset, every,
                          max_frames, T_cam_velo, progress, info_file, stamps)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise
    return result


def _convert(paths: list[Path], where: str, out: Path, tmp: Path, image_topic: str | None, points_topic: str | None,
             info_topic: str | None, max_offset: float, every: int, max_frames: int | None,
             T_cam_velo: np.ndarray | None, progress: bool, info_file: tuple[object, str] | None,
             stamps: str) -> BagConversion:
    """:func:`convert_bag` once its arguments are checked: reads the bag and writes the rig into ``tmp``, then
    renames it to ``out``."""
    with open_bag(paths) as reader:
        topics = reader.topics
        image_topic = pick_topic(topics, image_topic, IMAGE_TYPES, "--image-topic", where)
        points_topic = pick_topic(topics, points_topic, (POINTS_TYPE,), "--points-topic", where)
        if info_file is not None:
            if info_topic is not None:
                raise ValueError("--camera-info FILE and --camera-info-topic: give one of them")
            info, info_topic = info_file
        else:
            info, info_topic = None, camera_info_topic(topics, info_topic, image_topic, where)
        bag_info = [] if info_file is not None else [info_topic]
        image_type = topics[image_topic].msgtype
        tf_topics = [t for t in TF_TOPICS if t in topics and topics[t].msgtype == TF_TYPE]
        seen = {image_topic: _Topic(image_topic), points_topic: _Topic(points_topic)}
        images, scans = seen[image_topic], seen[points_topic]
        limit = Decimal(repr(max_offset)) * 10**9
        # --max-frames: pass 1 stops once the bag's first frames are settled (a 1 h bag for 50 frames is read
        # for a few seconds); pairs are looked for again whenever the stamps have grown by a tenth
        need = None if max_frames is None else (max_frames - 1) * every + 1
        next_check, read_until = need, None
        edges: dict[str, dict] = {t: {} for t in tf_topics}
        first_static: dict[tuple[str, str], np.ndarray] = {}  # each /tf_static edge as first given
        wanted = [c for t in (image_topic, points_topic, *bag_info, *tf_topics) for c in topics[t].connections]
        total = sum(topics[t].msgcount for t in (image_topic, points_topic, *bag_info, *tf_topics))
        # pass 1: stamps, frames, calibration and transforms; the first image and cloud decoded (their faults now)
        for connection, bag_ns, msg in tqdm(_messages(reader, wanted, where), total=total, unit="msg",
                                            desc="reading stamps", disable=not progress):
            topic = connection.topic
            if topic in tf_topics:
                for tf in msg.transforms:
                    key = (_frame(tf.header.frame_id), _frame(tf.child_frame_id))
                    # a static transform published again replaces the one before (tf2 keeps the latest); /tf's
                    # first one stands for a transform that may move
                    if key not in edges[topic] or topic == "/tf_static":
                        try:
                            T = transform_matrix(tf.transform)
                        except DataError as err:
                            raise DataError(f"{where}: {topic}: {key[0]} → {key[1]}: {err}") from None
                        if topic == "/tf_static":
                            first_static.setdefault(key, T)
                        edges[topic][key] = T
                continue
            if topic == info_topic:
                info = info if info is not None else msg
                continue
            record = seen[topic]
            stamp = message_stamp(msg, bag_ns, stamps)
            record.lags.append(bag_ns - stamp_ns(msg))
            if topic == points_topic and int(msg.width) * int(msg.height) == 0:
                record.empty += 1
                continue
            if stamp in record.stamps:
                record.repeated += 1
                continue
            record.stamps.add(stamp)
            record.frame_ids.add(_frame(msg.header.frame_id))
            if record.first is None:
                record.first = decode_image(msg, image_type, topic) if topic == image_topic \
                    else cloud_points(msg, topic)
            if need is not None and info is not None and min(len(images.stamps), len(scans.stamps)) >= next_check:
                # and the transform chain is there: a /tf_static recorded late (a state publisher started after
                # the sensors) would otherwise be "no chain of transforms"
                if (_settled_pairs(images.stamps, scans.stamps, limit) >= need
                        and (T_cam_velo is not None or _has_chain(edges, images, scans, image_topic, points_topic))):
                    read_until = bag_ns
                    break
                next_check = int(1.1 * min(len(images.stamps), len(scans.stamps))) + 1
        for record, kind in ((images, "image"), (scans, "scan")):
            if not record.stamps:
                raise DataError(f"{where}: {record.name} holds no {kind} with points" if kind == "scan" else
                                f"{where}: {record.name} holds no images")
            if record.stamps == {0} and record.repeated:
                raise DataError(f"{where}: every header stamp of {record.name} is 0: its driver did not stamp its "
                                "messages, and the images and scans cannot be paired by them: --stamps record pairs "
                                "by the bag's record times")
        if info is None:
            raise DataError(f"{where}: no message of {info_topic} could be read")
        info_where = info_topic if info_file is not None else f"{where}: {info_topic}"
        K, image_size, distortion, calibration_from = camera_calibration(info, image_topic, info_where)
        first_size = tuple(images.first.shape[:2])
        if first_size != image_size:
            raise DataError(f"{where}: the images of {image_topic} are {first_size[0]}x{first_size[1]} (height x "
                            f"width) but {info_topic} says {image_size[0]}x{image_size[1]} (binning or a region of "
                            "interest?)")
        # what every reader of the folder refuses (a K in mm, an image of a few pixels, a K for another size): now,
        # not after the whole bag was written into a folder no command opens
        check_camera(K, image_size, info_where, "the CameraInfo" if info_file is None else "the file")
        notes = [f"/tf_static gives {parent} → {child} again, {metres:.3f} m and {degrees:.2f}° from its first "
                 "transform: the last is taken, as tf2 takes it"
                 for (parent, child), first in sorted(first_static.items())
                 for metres, degrees in [_transform_distance(first, edges["/tf_static"][parent, child])]
                 if metres > 1e-6 or degrees > 1e-4]
        if stamps == "header":
            notes += _clock_notes(images, scans, max_offset)
        if T_cam_velo is not None:
            T, T_from = check_rigid(T_cam_velo, "--T-cam-velo"), "--T-cam-velo"
            try:
                bag_T, bag_from = _bag_transform(edges, images.frame_ids, scans.frame_ids, image_topic, points_topic,
                                                 where, [])
            except DataError:
                pass  # the bag has none: that is what the option is for
            else:
                metres, degrees = _transform_distance(bag_T, T)
                notes.append(f"--T-cam-velo replaces the bag's T_cam_velo from {bag_from}, {metres:.3f} m and "
                             f"{degrees:.2f}° away")
        else:
            T, T_from = _bag_transform(edges, images.frame_ids, scans.frame_ids, image_topic, points_topic, where,
                                       notes)
        frames = _pair(tmp, images.stamps, scans.stamps, limit, max_offset, image_topic, points_topic, where, stamps)
        kept = frames[::every][:max_frames]
        write = {image_topic: {p.stem for p, _, _ in kept}, points_topic: {p.stem for _, p, _ in kept}}
        for path in {*tmp.glob("images/*"), *tmp.glob("points/*")} - {p for f in kept for p in f[:2]}:
            path.unlink()  # placeholders of messages that are not frames
        # pass 2: the frames' messages
        todo = sum(map(len, write.values()))
        connections = [c for t in (image_topic, points_topic) for c in topics[t].connections]
        with tqdm(total=todo, unit="file", desc=f"writing {out.name}", disable=not progress) as bar:
            for connection, bag_ns, msg in _messages(reader, connections, where):
                topic = connection.topic
                name = stamp_name(message_stamp(msg, bag_ns, stamps))
                if name not in write[topic] or (topic == points_topic and int(msg.width) * int(msg.height) == 0):
                    continue
                write[topic].discard(name)  # a repeated stamp: its first message only
                if topic == image_topic:
                    _write_image(tmp / "images" / f"{name}.png", decode_image(msg, image_type, topic), image_size,
                                 f"{topic} at {name}")
                else:
                    _write_points(tmp / "points" / f"{name}.npy", cloud_points(msg, topic), f"{topic} at {name}")
                bar.update()
                if not any(write.values()):
                    break
        if any(write.values()):
            raise DataError(f"{where}: reading the bag again found {todo - sum(map(len, write.values()))} of the "
                            f"{todo} paired messages: did the bag change while it was read?")
        read_s = None if read_until is None else (read_until - reader.start_time) / 1e9
        bag_s = reader.duration / 1e9
        write_frames_csv(tmp / FRAMES_CSV, kept)
        write_rig_calib(tmp / RIG_CALIB, K, T, image_size, distortion)
        if out.exists():
            out.rmdir()  # empty, checked above
        os.rename(tmp, out)
    return BagConversion(
        out=out, image_topic=image_topic, points_topic=points_topic, camera_info_topic=info_topic,
        frames=[(out / "images" / i.name, out / "points" / p.name, o) for i, p, o in kept], image_size=image_size,
        distortion=distortion, calibration_from=calibration_from, T_from=T_from, images=len(images.stamps),
        scans=len(scans.stamps), paired=len(frames), thinned=len(frames) - len(kept),
        read_s=read_s, bag_s=bag_s,
        repeated=images.repeated + scans.repeated, empty=scans.empty, notes=notes)


def _transform_distance(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """How far apart two 4×4 rigid transforms are: their translations (m) and rotations (degrees)."""
    cos = np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(np.degrees(np.arccos(cos)))


def _clock_notes(images: _Topic, scans: _Topic, max_offset: float) -> list[str]:
    """A note when the images' and the scans' header stamps lag their record times by amounts a sweep or more apart:
    one sensor's clock is off, and each scan pairs, within --max-offset, with an image of another moment."""
    lag_images, lag_scans = (float(np.median(t.lags)) / 1e9 for t in (images, scans))
    # a LiDAR stamped at its sweep's start is written a sweep later than a camera's image: up to a period is usual
    period = float(np.median(np.diff(sorted(scans.stamps)))) / 1e9 if len(scans.stamps) > 1 else 0.0
    if abs(lag_images - lag_scans) <= max(max_offset, period):
        return []
    return [f"the bag recorded {images.name} {1000 * lag_images:.0f} ms and {scans.name} {1000 * lag_scans:.0f} ms "
            "after their header stamps (medians): are the two clocks the same? Pairs by header stamps are then "
            "moments apart; --stamps record pairs by the bag's record times"]


def _remove_empty(folders: list[Path]) -> None:
    """Remove the folders a failed conversion made (deepest first), where nothing else was put in them."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


def _bag_transform(edges: dict[str, dict], image_frames: set[str], scan_frames: set[str], image_topic: str,
                   points_topic: str, where: str, notes: list[str]) -> tuple[np.ndarray, str]:
    """T_cam_velo from the bag's transforms between the clouds' and the images' header.frame_id."""
    for frames, topic in ((image_frames, image_topic), (scan_frames, points_topic)):
        if len(frames) > 1:
            raise DataError(f"{where}: the messages of {topic} name {len(frames)} frames "
                            f"({', '.join(sorted(frames))}); {T_OPTION_HINT}")
        if frames == {""}:
            raise DataError(f"{where}: the messages of {topic} name no header.frame_id; {T_OPTION_HINT}")
    camera, lidar = next(iter(image_frames)), next(iter(scan_frames))
    merged: dict[tuple[str, str], np.ndarray] = {}
    used = []
    for topic, found in edges.items():  # /tf_static first; /tf adds the pairs of frames it lacks
        new = {k: v for k, v in found.items() if k not in merged and k[::-1] not in merged}
        merged.update(new)
        used.append(topic)
        chain = resolve_transform(merged, camera, lidar)
        if chain is not None:
            T, way = chain
            if topic == "/tf":
                notes.append("T_cam_velo from the first transforms on /tf (no /tf_static chain): right for sensors "
                             "fixed to the vehicle")
            if "optical" not in camera:
                notes.append(f"the images' frame {camera!r} is not named as an optical frame (z forward, x right, "
                             "y down); if it is a camera body frame (x forward), T_cam_velo is wrong: "
                             "regnet check says so")
            return T, f"{' and '.join(used)} ({' → '.join(reversed(way))})"
    frames = sorted({f for k in merged for f in k})
    known = f"they hold the frames {', '.join(frames)}" if frames else "the bag has no /tf_static or /tf transforms"
    raise DataError(f"{where}: no chain of transforms from the LiDAR's frame {lidar!r} ({points_topic}) to the "
                    f"camera's {camera!r} ({image_topic}) in /tf_static or /tf ({known}); {T_OPTION_HINT}")


def _has_chain(edges: dict[str, dict], images: _Topic, scans: _Topic, image_topic: str, points_topic: str) -> bool:
    try:
        _bag_transform(edges, images.frame_ids, scans.frame_ids, image_topic, points_topic, "", [])
    except DataError:
        return False
    return True


def _settled_pairs(image_stamps: set[int], scan_stamps: set[int], limit: Decimal) -> int:
    """How many of the first pairs (in scan order) of the stamps read so far no later message can change: those
    whose scan is older than both topics' newest stamps by ``limit`` (ns) and a second (a message is written some
    time after its header stamp; LiDAR drivers stamp a sweep's start)."""
    images, scans = sorted(image_stamps), sorted(scan_stamps)
    cut = min(images[-1], scans[-1]) - limit - 10**9
    return sum(1 for place in pair_stamps(images, scans, limit) if scans[place] <= cut)


def _pair(tmp: Path, image_stamps: set[int], scan_stamps: set[int], limit: Decimal, max_offset: float,
          image_topic: str, points_topic: str, where: str, stamps: str) -> list[tuple[Path, Path, float]]:
    """``regnet pair``'s pairs of the stamps, from empty files of their names (written over by the frames)."""
    times = np.array(sorted(image_stamps), dtype=np.int64)
    nearest = None
    for t in scan_stamps:
        j = int(np.searchsorted(times, t))
        for k in (j - 1, j):
            if 0 <= k < len(times) and (nearest is None or abs(int(times[k]) - t) < nearest):
                nearest = abs(int(times[k]) - t)
    if nearest is None or nearest > limit:
        # seconds apart is no tolerance's business: one clock counts from the boot, or the two are not synchronised
        advice = ("--stamps record pairs by the bag's record times" if stamps == "header" and nearest > CLOCKS_APART_NS
                  else "a larger --max-offset pairs them")
        raise DataError(f"{where}: no scan of {points_topic} has an image of {image_topic} within {max_offset:g} s "
                        f"(the nearest pair is {nearest / 1e9:.3f} s apart): are the two clocks the same? {advice}")
    for folder, stamps, suffix in (("images", image_stamps, ".png"), ("points", scan_stamps, ".npy")):
        (tmp / folder).mkdir()
        for stamp in stamps:
            (tmp / folder / f"{stamp_name(stamp)}{suffix}").touch()
    return pair_by_time(tmp, max_offset)


def _write_image(path: Path, image: np.ndarray, size: tuple[int, int], what: str) -> None:
    if image.shape[:2] != size:
        raise DataError(f"{what}: the image is {image.shape[0]}x{image.shape[1]} (height x width), the camera_info "
                        f"says {size[0]}x{size[1]}")
    if not cv2.imwrite(str(path), image):
        raise OSError(errno.EIO, "cv2.imwrite could not write the PNG", str(path))


def _write_points(path: Path, points: np.ndarray, what: str) -> None:
    if len(points) == 0:
        raise DataError(f"{what}: the cloud holds no point with finite coordinates")
    np.save(path, points)


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet bag BAG --out DIR``: a ROS 1 or ROS 2 bag → an own-rig folder."""
    parser = argparse.ArgumentParser(
        prog=f"{program()} bag",
        usage="regnet bag BAG [BAG ...] --out DIR [--image-topic TOPIC] [--points-topic TOPIC]\n"
              "                  [--camera-info-topic TOPIC] [--max-offset S] [--every N] [--max-frames N]\n"
              "                  [--T-cam-velo FILE | --T-cam-velo 16 NUMBERS] [--camera-info FILE]\n"
              "                  [--stamps {header,record}]",
        description="Convert a ROS 1 bag or ROS 2 bag folder into an own-rig folder (calib.yaml, images/, points/, "
                    "frames.csv; docs/own_rig.md), without ROS. Each scan is paired with the image nearest in time "
                    "(regnet pair); only paired messages are written.")
    parser.add_argument("bag", type=Path, nargs="+", metavar="BAG",
                        help="a ROS 1 .bag file (or the parts of a split recording) or a ROS 2 bag folder")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="the own-rig folder to write (new or empty)")
    parser.add_argument("--image-topic", metavar="TOPIC",
                        help="sensor_msgs/Image or CompressedImage topic (default: the bag's only one)")
    parser.add_argument("--points-topic", metavar="TOPIC",
                        help="sensor_msgs/PointCloud2 topic (default: the bag's only one)")
    parser.add_argument("--camera-info-topic", metavar="TOPIC",
                        help="sensor_msgs/CameraInfo topic giving K, the image size and the distortion (default: "
                             "camera_info beside the image topic)")
    parser.add_argument("--camera-info", type=Path, metavar="FILE",
                        help="a camera_info YAML (camera_calibration's ost.yaml) giving K, the image size and the "
                             "distortion, for a bag without CameraInfo (replaces --camera-info-topic)")
    parser.add_argument("--stamps", choices=STAMPS, default="header",
                        help="pair and name the messages by their header stamps (default) or by the bag's record "
                             "times: for sensors whose clocks differ (one counting from its boot); record times "
                             "carry each message's transport delay")
    parser.add_argument("--max-offset", type=float, default=0.05, metavar="S",
                        help="seconds between an image and its scan at most (default: 0.05, half a 10 Hz sweep)")
    parser.add_argument("--every", type=int, default=1, metavar="N", help="keep every N-th frame (default: 1)")
    parser.add_argument("--max-frames", type=int, metavar="N", help="write at most N frames (default: all)")
    parser.add_argument("--T-cam-velo", nargs="+", metavar="FILE|16_NUMBERS", dest="T_cam_velo",
                        help="LiDAR → camera optical frame, metres: a file of 16 numbers or a YAML with T_cam_velo, "
                             "or 16 numbers row by row (default: the bag's /tf_static chain between the frames of "
                             "the scans and the images)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    T = parse_T_option(args.T_cam_velo) if args.T_cam_velo is not None else None
    result = convert_bag(args.bag, args.out, args.image_topic, args.points_topic, args.camera_info_topic,
                         args.max_offset, args.every, args.max_frames, T, progress=sys.stderr.isatty(),
                         camera_info=args.camera_info, stamps=args.stamps)
    offsets = sorted(abs(o) for _, _, o in result.frames)
    height, width = result.image_size
    lens = "no distortion" if result.distortion is None else f"the {result.distortion.model} distortion (D)"
    K_from = "K from P (rectified images)" if result.calibration_from.startswith("P") else "K"
    of = f" (of {result.paired} pairs)" if result.paired != len(result.frames) else ""
    print(f"wrote {result.out}: {len(result.frames)} frames{of} from {result.scans} scans of {result.points_topic} and "
          f"{result.images} images of {result.image_topic}, {height}x{width} (height x width)")
    print(f"  {RIG_CALIB}: {K_from}, the image size and {lens} from {result.camera_info_topic}; T_cam_velo from "
          f"{result.T_from}")
    median = offsets[len(offsets) // 2]
    print(f"  {FRAMES_CSV}: image − scan time |offset| median {1000 * median:.1f} ms, max "
          f"{1000 * offsets[-1]:.1f} ms (at most {1000 * args.max_offset:g} ms)")
    if median * 1e9 > CLOCKS_APART_NS and args.stamps == "header":
        result.notes.append(f"images and scans are paired {median:.1f} s apart (median): are the two clocks the "
                            "same? --stamps record pairs by the bag's record times")
    elif median * 1e9 > CLOCKS_APART_NS:
        # by record times already: one clock, so no other stamps mend it (it advised the option in use)
        result.notes.append(f"images and scans are paired {median:.1f} s apart (median) by the bag's record times: "
                            "the bag did not record them together; a smaller --max-offset leaves such pairs out")
    elif median > args.max_offset / 2:
        # a LiDAR stamped at its sweep's start and a camera triggered mid-sweep sit near ±max-offset: some scans
        # then take the sweep before's image
        result.notes.append(f"the median offset is over half of --max-offset: is the LiDAR stamped at the start of "
                            f"its sweep? Pairs near ±{1000 * args.max_offset:g} ms may be a sweep apart; look at "
                            f"offset_s in {FRAMES_CSV}")
    if result.read_s is not None:
        print(f"  read: the first {result.read_s:.1f} s of the bag's {result.bag_s:.1f} s (enough for --max-frames "
              f"{args.max_frames}); the counts are of that part")
    print(f"  dropped, no partner within {args.max_offset:g} s: {result.images - result.paired} of {result.images} "
          f"images, {result.scans - result.paired} of {result.scans} scans")
    left_out = [f"{n} {what}" for n, what in ((result.thinned, "frames by --every / --max-frames"),
                                              (result.repeated, "messages repeating an earlier stamp"),
                                              (result.empty, "empty clouds")) if n]
    if left_out:
        print(f"  left out: {', '.join(left_out)}")
    for note in result.notes:
        print(f"  note: {note}")
    print(f"next: regnet check {result.out} --overlays {Path(tempfile.gettempdir()) / (result.out.name + '_overlays')}")
    return 0
