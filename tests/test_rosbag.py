"""`regnet bag`: ROS 1 and ROS 2 bags written with rosbags' own writers from a tiny hand-made drive (a 30 Hz camera,
a 10 Hz LiDAR, a /tf_static chain velodyne → base_link → camera optical frame), converted into an own-rig folder
that reads back exactly; the image encodings, the PointCloud2 layouts, the transform chain against a float64
oracle, and one test per bad input."""

from __future__ import annotations

import csv
import sqlite3
import sys
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

# the `ros` extra, which `make install` installs: without it these tests fail rather than skip
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from regnet_pl.cli import main as regnet_main
from regnet_pl.data import rosbag
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import check_folder, open_source

T0 = 1_700_000_000  # seconds of the first stamp
HEIGHT, WIDTH = 48, 64
K = np.array([[40.5, 0.0, 31.25], [0.0, 41.0, 23.75], [0.0, 0.0, 1.0]])
PLUMB_BOB = [-0.05, 0.01, 0.001, -0.0005, 0.002]
RATIONAL = [-0.05, 0.01, 0.001, -0.0005, 0.002, 0.003, -0.001, 0.0004]
# base_link ← velodyne and base_link ← camera optical frame (z forward), as (translation, quaternion x, y, z, w)
BASE_VELO = ([0.31, -0.02, 1.73], Rotation.from_euler("xyz", [0.01, -0.02, 0.03]).as_quat())
BASE_CAM = ([0.52, 0.11, 1.48], (Rotation.from_euler("xyz", [-np.pi / 2, 0, -np.pi / 2])
                                 * Rotation.from_euler("xyz", [0.02, 0.01, -0.015])).as_quat())


def _matrix(translation, quaternion) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion).as_matrix()  # the float64 oracle: scipy's, not the module's
    T[:3, 3] = translation
    return T


T_CAM_VELO = np.linalg.inv(_matrix(*BASE_CAM)) @ _matrix(*BASE_VELO)


@dataclass
class Drive:
    """What a bag is written from: stamps (ns), RGB images, float64 x, y, z and reflectance per scan."""

    image_stamps: list[int]
    scan_stamps: list[int]
    images: list[np.ndarray]
    scans: list[np.ndarray]
    D: list[float] = field(default_factory=lambda: list(PLUMB_BOB))
    model: str = "plumb_bob"


def _drive(images: int = 9, scans: int = 3, seed: int = 0) -> Drive:
    rng = np.random.default_rng(seed)
    image_stamps = [T0 * 10**9 + k * 33_333_333 + int(rng.integers(-2_000_000, 2_000_000)) for k in range(images)]
    scan_stamps = [T0 * 10**9 + 12_345_678 + j * 100_000_000 for j in range(scans)]
    frames = [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(images)]
    clouds = []
    for _ in range(scans):
        # points in front of the camera (in the image, 2-20 m), a few elsewhere, into the LiDAR frame
        n = 1500
        uv1 = np.stack([rng.uniform(0, WIDTH - 1, n), rng.uniform(0, HEIGHT - 1, n), np.ones(n)])
        cam = (np.linalg.inv(K) @ uv1) * rng.uniform(2, 20, n)
        cam = np.concatenate([cam, rng.uniform(-10, 10, (3, 300))], axis=1)
        velo = (np.linalg.inv(T_CAM_VELO) @ np.vstack([cam, np.ones(cam.shape[1])]))[:3].T
        clouds.append(np.column_stack([velo, rng.uniform(0, 100, len(velo)).round()]))
    return Drive(image_stamps, scan_stamps, frames, clouds)


def _store(ros: int):
    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.types:  # rosbags' ROS 1 store lacks tf2_msgs
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return store


def _header(ts, stamp: int, frame: str):
    types = ts.types
    time = types["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
    Header = types["std_msgs/msg/Header"]
    extra = {"seq": 0} if "seq" in Header.__dataclass_fields__ else {}
    return Header(stamp=time, frame_id=frame, **extra)


def _image(ts, stamp: int, rgb: np.ndarray, kind: str, frame: str):
    types = ts.types
    if kind in ("png", "jpeg", "bayer_png"):
        if kind == "bayer_png":  # compressed_image_transport's way: the RGGB mosaic as a grey PNG
            mosaic = np.zeros(rgb.shape[:2], np.uint8)
            for channel, (dy, dx) in ((0, (0, 0)), (1, (0, 1)), (1, (1, 0)), (2, (1, 1))):
                mosaic[dy::2, dx::2] = rgb[dy::2, dx::2, channel]
            ok, data = cv2.imencode(".png", mosaic)
            kind = "bayer_rggb8; png compressed "
        else:
            ok, data = cv2.imencode(f".{kind}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return types["sensor_msgs/msg/CompressedImage"](header=_header(ts, stamp, frame), format=kind,
                                                        data=data.reshape(-1))
    pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "bgra8": np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7)]),
              "yuv422": rgb[..., :2]}[kind].astype(np.uint8)
    pad = 4  # bytes after each row: step honoured
    rows = np.zeros((HEIGHT, WIDTH * pixels.shape[2] + pad), np.uint8)
    rows[:, :-pad] = pixels.reshape(HEIGHT, -1)
    return types["sensor_msgs/msg/Image"](header=_header(ts, stamp, frame), height=HEIGHT, width=WIDTH, encoding=kind,
                                          is_bigendian=0, step=rows.shape[1], data=rows.reshape(-1))


def _cloud(ts, stamp: int, scan: np.ndarray, layout: str, frame: str):
    """``velodyne``: unorganized, float32 x y z intensity and a uint16 ring, 32-byte points; ``ouster`` / ``ouster-be``:
    organized 2 rows, float64 x y z and a uint16 reflectance at unaligned 26-byte points, padded rows, NaN and zero
    points, little / big endian. ``no-xyz``: a cloud of x and y only."""
    types = ts.types
    PointField = types["sensor_msgs/msg/PointField"]
    if layout == "velodyne":
        dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4"] * 4 + ["<u2"],
                          "offsets": [0, 4, 8, 16, 20], "itemsize": 32})
        fields = [PointField(name=n, offset=o, datatype=7, count=1) for n, o in zip("xyz", (0, 4, 8), strict=True)]
        fields += [PointField(name="intensity", offset=16, datatype=7, count=1),
                   PointField(name="ring", offset=20, datatype=4, count=1)]
        record = np.zeros(len(scan), dtype)
        for j, name in enumerate(["x", "y", "z", "intensity"]):
            record[name] = scan[:, j]
        height, width, data, big = 1, len(scan), record.tobytes(), False
        row_step = width * 32
    elif layout.startswith("ouster"):
        big = layout.endswith("-be")
        e = ">" if big else "<"
        dtype = np.dtype({"names": ["x", "y", "z", "reflectance"], "formats": [e + "f8"] * 3 + [e + "u2"],
                          "offsets": [0, 8, 16, 24], "itemsize": 26})
        fields = [PointField(name=n, offset=o, datatype=8, count=1) for n, o in zip("xyz", (0, 8, 16), strict=True)]
        fields.append(PointField(name="reflectance", offset=24, datatype=4, count=1))
        height, width = 2, len(scan) // 2
        record = np.zeros((height, width), dtype)
        for j, name in enumerate(["x", "y", "z", "reflectance"]):
            record[name] = scan[: height * width, j].reshape(height, width)
        row_step = width * 26 + 6
        rows = np.zeros((height, row_step), np.uint8)
        rows[:, : width * 26] = record.view(np.uint8).reshape(height, -1)
        data = rows.tobytes()
    else:  # no-xyz
        fields = [PointField(name=n, offset=o, datatype=7, count=1) for n, o in (("x", 0), ("y", 4))]
        height, width, big, row_step = 1, len(scan), False, len(scan) * 8
        data = scan[:, :2].astype("<f4").tobytes()
    point_step = 32 if layout == "velodyne" else 26 if layout.startswith("ouster") else 8
    return types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, stamp, frame), height=height, width=width, fields=fields, is_bigendian=big,
        point_step=point_step, row_step=row_step, data=np.frombuffer(data, np.uint8).copy(), is_dense=False)


def _expected_points(scan: np.ndarray, layout: str) -> np.ndarray:
    """The float64 oracle's points as float32, with what the converter leaves out."""
    points = scan[: len(scan) // 2 * 2] if layout.startswith("ouster") else scan
    expected = points.astype(np.float32)
    keep = np.isfinite(points[:, :3]).all(axis=1)
    if layout.startswith("ouster"):
        keep &= (points[:, :3] != 0).any(axis=1)
    return expected[keep]


def _camera_info(ts, stamp: int, drive: Drive, frame: str, P: np.ndarray | None = None):
    types = ts.types
    Info = types["sensor_msgs/msg/CameraInfo"]
    upper = "K" in Info.__dataclass_fields__  # ROS 1: D, K, R, P
    P = np.hstack([K, np.zeros((3, 1))]) if P is None else P
    values = {"d": np.array(drive.D, np.float64), "k": K.reshape(-1), "r": np.eye(3).reshape(-1), "p": P.reshape(-1)}
    roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return Info(header=_header(ts, stamp, frame), height=HEIGHT, width=WIDTH, distortion_model=drive.model,
                binning_x=0, binning_y=0, roi=roi, **{(k.upper() if upper else k): v for k, v in values.items()})


def _tf(ts, stamp: int, edges):
    types = ts.types
    transforms = []
    for parent, child, (t, q) in edges:
        transforms.append(types["geometry_msgs/msg/TransformStamped"](
            header=_header(ts, stamp, parent), child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))))
    return types["tf2_msgs/msg/TFMessage"](transforms=transforms)


CAM_FRAME, VELO_FRAME = "camera_optical_frame", "velodyne"


def write_bag(path: Path, drive: Drive, ros: int = 1, storage: str = "sqlite3", image: str = "rgb8",
              cloud: str = "velodyne", tf_topic: str | None = "/tf_static", image_topic: str = "/camera/image_raw",
              extra_image_topic: str | None = None, P: np.ndarray | None = None, tf_at: int = 0,
              camera_info: bool = True, image_clock_ns: int = 0, tf_again: tuple | None = None,
              tf_moving: tuple | None = None) -> Path:
    """A bag of ``drive``: images (+ camera_info beside them), scans on /velodyne_points, the tf chain once (at
    the time of image ``tf_at``; ``tf_again``: base_link → velodyne as (translation, quaternion) once more at the
    last image; ``tf_moving``: (parent, child, (translation, quaternion)) on /tf as well, at the first image).
    ``image_clock_ns``: the camera's clock that much ahead of the bag's and the LiDAR's."""
    ts = _store(ros)
    msgs = []  # (bag time, topic, message)
    for stamp, rgb in zip(drive.image_stamps, drive.images, strict=True):
        for topic in filter(None, (image_topic, extra_image_topic)):
            msgs.append((stamp + 1_000_000, topic, _image(ts, stamp + image_clock_ns, rgb, image, CAM_FRAME)))
        namespace = image_topic.removesuffix("/compressed").rsplit("/", 1)[0]
        if camera_info:
            msgs.append((stamp + 1_000_000, f"{namespace}/camera_info",
                         _camera_info(ts, stamp + image_clock_ns, drive, CAM_FRAME, P)))
    for stamp, scan in zip(drive.scan_stamps, drive.scans, strict=True):
        msgs.append((stamp + 2_000_000, "/velodyne_points", _cloud(ts, stamp, scan, cloud, VELO_FRAME)))
    if tf_topic is not None:  # velodyne → base_link → camera: the walk must invert one of the two
        edges = [("base_link", VELO_FRAME, BASE_VELO), ("/base_link", CAM_FRAME, BASE_CAM)]
        msgs.append((drive.image_stamps[tf_at], tf_topic, _tf(ts, drive.image_stamps[tf_at], edges)))
        if tf_again is not None:
            msgs.append((drive.image_stamps[-1], tf_topic,
                         _tf(ts, drive.image_stamps[-1], [("base_link", VELO_FRAME, tf_again)])))
    if tf_moving is not None:
        msgs.append((drive.image_stamps[0], "/tf", _tf(ts, drive.image_stamps[0], [tf_moving])))
    msgs.sort(key=lambda m: m[0])
    if ros == 1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    with writer:
        connections = {}
        for _, topic, msg in msgs:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
        for t, topic, msg in msgs:
            data = ts.serialize_ros1(msg, msg.__msgtype__) if ros == 1 else ts.serialize_cdr(msg, msg.__msgtype__)
            writer.write(connections[topic], t, data)
    return path


def _nearest_pairs(drive: Drive) -> list[tuple[int, int]]:
    """(image index, scan index): each scan's nearest image (the camera is 3× faster, so no image is nearest twice)."""
    images = np.array(drive.image_stamps)
    return [(int(np.abs(images - s).argmin()), j) for j, s in enumerate(drive.scan_stamps)]


def _name(stamp: int) -> str:
    return f"{stamp // 10**9}.{stamp % 10**9:09d}"


def _check_rig(out: Path, drive: Drive, cloud: str, distortion: tuple[str, list[float]] | None) -> None:
    pairs = _nearest_pairs(drive)
    with (out / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["image"], r["points"]) for r in rows] == [
        (f"{_name(drive.image_stamps[i])}.png", f"{_name(drive.scan_stamps[j])}.npy") for i, j in pairs]
    # only the frames' messages are written
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(r["image"] for r in rows)
    assert sorted(p.name for p in (out / "points").iterdir()) == sorted(r["points"] for r in rows)
    source = open_source(out)
    assert len(source) == len(pairs)
    np.testing.assert_array_equal(source.K, K)
    assert source.image_size == (HEIGHT, WIDTH)
    np.testing.assert_allclose(source.T_cam_velo, T_CAM_VELO, rtol=0, atol=1e-12)
    if distortion is None:
        assert source.distortion is None
    else:
        assert (source.distortion.model, list(source.distortion.coefficients)) == distortion
    for k, (i, j) in enumerate(pairs):
        frame = source[k]
        np.testing.assert_array_equal(frame.points, _expected_points(drive.scans[j], cloud))
        on_disk = cv2.imread(str(source.image_files[k]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(on_disk[..., ::-1], drive.images[i])  # as recorded, before any undistortion
        if distortion is None:
            np.testing.assert_array_equal(frame.image, drive.images[i])
    assert check_folder(out) == []


def _no_leftovers(out: Path) -> None:
    assert not out.exists()
    assert not [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def test_a_ros1_bag_converts_to_a_rig_folder_that_reads_back_exactly(tmp_path, capsys) -> None:
    drive = _drive()
    bag = write_bag(tmp_path / "rec.bag", drive)
    out = tmp_path / "my_rig"
    assert regnet_main(["bag", str(bag), "--out", str(out)]) == 0  # the bag's only topic of each kind
    stdout = capsys.readouterr().out
    assert f"wrote {out}: 3 frames from 3 scans of /velodyne_points and 9 images of /camera/image_raw, 48x64" in stdout
    assert "T_cam_velo from /tf_static (velodyne → base_link → camera_optical_frame)" in stdout
    assert "dropped, no partner within 0.05 s: 6 of 9 images, 0 of 3 scans" in stdout
    assert f"next: regnet check {out}" in stdout
    _check_rig(out, drive, "velodyne", ("plumb_bob", PLUMB_BOB))


@pytest.mark.parametrize(("storage", "image", "cloud", "D", "model"), [
    ("sqlite3", "png", "ouster-be", RATIONAL, "rational_polynomial"),
    ("mcap", "bgra8", "ouster", [0.0] * 5, "plumb_bob"),
])
def test_a_ros2_bag_converts_alike(tmp_path, storage, image, cloud, D, model) -> None:
    drive = _drive(seed=1)
    drive.D, drive.model = list(D), model
    for scan in drive.scans:  # pixels of an organized cloud without a return
        scan[5, :3] = np.nan
        scan[7, :3] = 0.0
    bag = write_bag(tmp_path / "rec2", drive, ros=2, storage=storage, image=image, cloud=cloud)
    out = tmp_path / "my_rig"
    given = bag / "metadata.yaml" if storage == "mcap" else next(bag.glob("*.db3"))  # a bag folder's files name it
    rosbag.convert_bag([given], out, "/camera/image_raw", "/velodyne_points", "/camera/camera_info")
    _check_rig(out, drive, cloud, (model, D) if any(D) else None)


def test_a_ros2_bag_without_message_definitions_reads_with_humble_types_regression(tmp_path) -> None:
    # Foxy / Galactic / Humble record no message definitions; rosbags needs a typestore for them
    drive = _drive(seed=2)
    bag = write_bag(tmp_path / "rec2", drive, ros=2, cloud="ouster")
    with sqlite3.connect(next(bag.glob("*.db3"))) as db:
        db.execute("DELETE FROM message_definitions")
    rosbag.convert_bag([bag], tmp_path / "rig")
    _check_rig(tmp_path / "rig", drive, "ouster", ("plumb_bob", PLUMB_BOB))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "mono16-be"])
def test_image_encodings_decode_to_the_recorded_pixels(encoding: str) -> None:
    rng = np.random.default_rng(2)
    name, big = encoding.removesuffix("-be"), encoding.endswith("-be")
    channels, dtype = {"rgb8": (3, "u1"), "bgr8": (3, "u1"), "rgba8": (4, "u1"), "bgra8": (4, "u1"),
                       "mono8": (1, "u1"), "mono16": (1, "u2")}[name]
    pixels = rng.integers(0, np.iinfo(dtype).max, (5, 7, channels), dtype=dtype)
    stored = pixels.astype((">" if big else "<") + dtype).view(np.uint8).reshape(5, -1)
    step = stored.shape[1] + 3
    data = np.zeros((5, step), np.uint8)
    data[:, : stored.shape[1]] = stored
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2)), height=5, width=7,
                          encoding=name, is_bigendian=int(big), step=step, data=data.reshape(-1))
    decoded = rosbag.decode_image(msg, "sensor_msgs/msg/Image", "/cam")
    bgr = {"rgb8": pixels[..., ::-1], "rgba8": pixels[..., 2::-1], "bgra8": pixels[..., :3]}.get(name, pixels)
    np.testing.assert_array_equal(decoded, bgr[..., 0] if channels == 1 else bgr)


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_images_are_demosaiced_by_ros_pattern_names_regression(pattern: str) -> None:
    # OpenCV names a Bayer pattern by its second row's colours: bayer_rggb8 is COLOR_BayerBG2BGR, not RG
    colour = {"r": 200, "g": 120, "b": 30}
    mosaic = np.zeros((8, 10), np.uint8)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        mosaic[dy::2, dx::2] = colour[pattern[k]]
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)), height=8, width=10,
                          encoding=f"bayer_{pattern}8", is_bigendian=0, step=10, data=mosaic.reshape(-1))
    bgr = rosbag.decode_image(msg, "sensor_msgs/msg/Image", "/cam")
    np.testing.assert_array_equal(bgr[2:-2, 2:-2], np.broadcast_to([30, 120, 200], (4, 6, 3)))


def _cloud_msg(fields, data: np.ndarray, point_step: int, width: int, height: int = 1, row_step=None):
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)), height=height, width=width,
        fields=[SimpleNamespace(name=n, offset=o, datatype=t, count=1) for n, o, t in fields], is_bigendian=False,
        point_step=point_step, row_step=row_step or width * point_step, data=data.view(np.uint8).reshape(-1))


def test_point_clouds_take_the_first_reflectance_field_and_refuse_what_is_not_metres() -> None:
    values = np.arange(15, dtype="<f4").reshape(3, 5)  # x y z i intensity
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("i", 12, 7), ("intensity", 16, 7)]
    points = rosbag.cloud_points(_cloud_msg(fields, values, 20, 3), "/lidar")
    np.testing.assert_array_equal(points, values[:, [0, 1, 2, 4]])  # intensity before i, as in a .pcd
    points = rosbag.cloud_points(_cloud_msg(fields[:3], values, 20, 3), "/lidar")
    np.testing.assert_array_equal(points, np.column_stack([values[:, :3], np.zeros(3)]))  # no reflectance: 0
    with pytest.raises(DataError, match=r"^/lidar: the PointCloud2 has no z field \(its fields: x y i\)$"):
        rosbag.cloud_points(_cloud_msg([fields[0], fields[1], fields[3]], values, 20, 3), "/lidar")
    with pytest.raises(DataError, match=r"^/lidar: field 'x' is INT32, expected FLOAT32 or FLOAT64 metres"):
        rosbag.cloud_points(_cloud_msg([("x", 0, 5), *fields[1:3]], values, 20, 3), "/lidar")
    with pytest.raises(DataError, match=r"^/lidar at 1.000000000: a 1x4 cloud .* needs 80 bytes, the message holds "
                                        r"60$"):
        rosbag.cloud_points(_cloud_msg(fields, values, 20, 4), "/lidar")


def test_the_transform_chain_matches_a_float64_oracle() -> None:
    rng = np.random.default_rng(3)
    quats = Rotation.random(4, random_state=4).as_quat()
    for q in quats:
        np.testing.assert_allclose(rosbag.quaternion_matrix(*(2.5 * q)), Rotation.from_quat(q).as_matrix(),
                                   rtol=0, atol=1e-15)  # normalised first
    T = [_matrix(rng.normal(size=3), q) for q in quats]
    # a ← b, c ← b, c → d, and an unrelated e ← a: d to a goes up, across and down
    edges = {("a", "b"): T[0], ("c", "b"): T[1], ("c", "d"): T[2], ("e", "a"): T[3]}
    got, way = rosbag.resolve_transform(edges, "a", "d")
    assert way == ["a", "b", "c", "d"]
    np.testing.assert_allclose(got, T[0] @ np.linalg.inv(T[1]) @ T[2], rtol=0, atol=1e-12)
    assert rosbag.resolve_transform(edges, "a", "nowhere") is None


def test_a_rectified_image_topic_takes_p_and_no_distortion(tmp_path) -> None:
    drive = _drive()
    P = np.hstack([K * [[0.9], [0.9], [1]], np.zeros((3, 1))])
    bag = write_bag(tmp_path / "rec.bag", drive, image_topic="/camera/image_rect_color", P=P)
    out = tmp_path / "rig"
    result = rosbag.convert_bag([bag], out)
    assert result.calibration_from == "P (rectified images)" and result.distortion is None
    np.testing.assert_array_equal(open_source(out).K, P[:, :3])


def test_T_cam_velo_from_the_option_or_from_tf_when_the_bag_has_no_tf_static(tmp_path, capsys) -> None:
    drive = _drive(scans=2)
    bag = write_bag(tmp_path / "rec.bag", drive, tf_topic=None)
    given = T_CAM_VELO.copy()
    given[:3, 3] += [0.01, -0.02, 0.03]
    out = tmp_path / "from_numbers"
    numbers = [repr(float(v)) for v in given.reshape(-1)]
    assert regnet_main(["bag", str(bag), "--out", str(out), "--T-cam-velo", *numbers]) == 0
    assert "T_cam_velo from --T-cam-velo" in capsys.readouterr().out
    np.testing.assert_array_equal(open_source(out).T_cam_velo, given)
    np.savetxt(tmp_path / "T.txt", given)
    out = tmp_path / "from_file"
    assert regnet_main(["bag", str(bag), "--out", str(out), "--T-cam-velo", str(tmp_path / "T.txt")]) == 0
    np.testing.assert_allclose(open_source(out).T_cam_velo, given, rtol=0, atol=1e-15)  # savetxt's 18 digits
    bag = write_bag(tmp_path / "dynamic.bag", drive, tf_topic="/tf")
    result = rosbag.convert_bag([bag], tmp_path / "from_tf")
    assert result.T_from.startswith("/tf_static and /tf") or result.T_from.startswith("/tf (")
    assert any("the first transforms on /tf" in n for n in result.notes)
    np.testing.assert_allclose(open_source(tmp_path / "from_tf").T_cam_velo, T_CAM_VELO, rtol=0, atol=1e-12)
    result = rosbag.convert_bag([bag], tmp_path / "option_over_tf", T_cam_velo=given)  # the option wins, and says so
    assert result.notes == ["--T-cam-velo replaces the bag's T_cam_velo from /tf (velodyne → base_link → "
                            "camera_optical_frame), 0.037 m and 0.00° away"]
    np.testing.assert_array_equal(open_source(tmp_path / "option_over_tf").T_cam_velo, given)


def test_every_and_max_frames_thin_the_paired_frames(tmp_path) -> None:
    drive = _drive(images=15, scans=5)
    bag = write_bag(tmp_path / "rec.bag", drive)
    result = rosbag.convert_bag([bag], tmp_path / "rig", every=2, max_frames=2)
    pairs = _nearest_pairs(drive)
    assert [p.name for _, p, _ in result.frames] == [f"{_name(drive.scan_stamps[j])}.npy" for _, j in pairs[::2][:2]]
    assert result.thinned == 3
    assert len(list((tmp_path / "rig" / "images").iterdir())) == 2
    assert len(open_source(tmp_path / "rig")) == 2


def test_an_interrupted_conversion_leaves_no_rig_folder_regression(tmp_path, monkeypatch) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive())
    calls = []

    def interrupt(*args) -> None:
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(rosbag, "_write_points", interrupt)
    out = tmp_path / "rig"
    with pytest.raises(KeyboardInterrupt):
        rosbag.convert_bag([bag], out)
    _no_leftovers(out)


def test_a_failed_conversion_removes_the_folders_it_made_for_out_regression(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive(), image="yuv422")
    (tmp_path / "runs").mkdir()
    out = tmp_path / "runs" / "2026" / "rig"
    assert _bad([str(bag), "--out", str(out)], capsys).startswith("/camera/image_raw: unsupported image encoding")
    assert [p.name for p in (tmp_path / "runs").iterdir()] == []  # runs/ was there before: it stays


def test_an_out_whose_parent_cannot_take_a_folder_fails_before_the_bag_is_read(tmp_path, capsys,
                                                                               monkeypatch) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive())

    def refuse(*args, **kwargs) -> str:
        raise PermissionError(13, "Permission denied")  # what a root-squashed NFS share says to mkdir

    monkeypatch.setattr(rosbag.tempfile, "mkdtemp", refuse)
    monkeypatch.setattr(rosbag, "open_bag", lambda paths: pytest.fail("the bag was read"))
    out = tmp_path / "new" / "rig"
    assert _bad([str(bag), "--out", str(out)], capsys) == \
        f"--out {out}: cannot create a folder in {out.parent}: Permission denied"
    assert not (tmp_path / "new").exists()


def _bad(argv: list[str], capsys) -> str:
    """The one line `regnet bag` says about bad input (exit code 2, no traceback)."""
    assert regnet_main(["bag", *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("regnet bag: error: "), captured.err
    return lines[0].removeprefix("regnet bag: error: ")


def test_a_missing_bag_is_one_line(tmp_path, capsys) -> None:
    out = tmp_path / "rig"
    assert _bad([str(tmp_path / "nope.bag"), "--out", str(out)], capsys) == f"{tmp_path / 'nope.bag'}: no such bag " \
                                                                             "file or folder"
    _no_leftovers(out)


def test_what_is_not_a_bag_is_one_line(tmp_path, capsys) -> None:
    (tmp_path / "notes.bag").write_text("not a bag\n")
    assert _bad([str(tmp_path / "notes.bag"), "--out", str(tmp_path / "rig")], capsys).startswith(
        f"{tmp_path / 'notes.bag'}: not a readable bag (")
    (tmp_path / "folder").mkdir()
    assert _bad([str(tmp_path / "folder"), "--out", str(tmp_path / "rig")], capsys) == \
        f"{tmp_path / 'folder'}: not a ROS 2 bag folder (no metadata.yaml)"
    _no_leftovers(tmp_path / "rig")


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("kept", [0.5, 0.99])  # sqlite opens a .db3 cut near its end and fails on reading it
def test_a_truncated_bag_is_one_line(tmp_path, capsys, kind: str, kept: float) -> None:
    drive = _drive()
    if kind == "ros1":
        bag = write_bag(tmp_path / "rec.bag", drive)
        data_file = bag
    else:
        bag = write_bag(tmp_path / "rec2", drive, ros=2, storage=kind)
        data_file = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    data = data_file.read_bytes()
    data_file.write_bytes(data[: int(len(data) * kept)])
    message = _bad([str(bag), "--out", str(tmp_path / "rig")], capsys)
    assert message.startswith(f"{bag}: ") and ("truncated or corrupt" in message or "not a readable bag" in message)
    _no_leftovers(tmp_path / "rig")


def test_a_topic_that_is_not_in_the_bag_lists_the_candidates(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive(), extra_image_topic="/camera/image_raw/compressed", image="rgb8")
    assert _bad([str(bag), "--out", str(tmp_path / "rig"), "--image-topic", "/camera/image_raw", "--points-topic",
                 "/points"], capsys) == (
        f"{bag}: no topic /points (--points-topic); its sensor_msgs/msg/PointCloud2 topics: /velodyne_points "
        "(sensor_msgs/msg/PointCloud2, 3 messages)")
    # two image topics and no --image-topic: both listed with their types and counts
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        f"{bag}: 2 sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage topics, pass --image-topic one of: "
        "/camera/image_raw (sensor_msgs/msg/Image, 9 messages), /camera/image_raw/compressed (sensor_msgs/msg/Image, "
        "9 messages)")
    _no_leftovers(tmp_path / "rig")
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig"), "--image-topic", "/camera/image_raw"]) == 0


def test_another_cameras_camera_info_is_never_taken_regression(tmp_path, capsys) -> None:
    """With no camera_info beside the chosen image topic, the bag's only one (another camera's) gave K and D."""
    bag = write_bag(tmp_path / "rec.bag", _drive(), image_topic="/cam_left/image_raw",
                    extra_image_topic="/cam_front/image_raw")
    assert _bad([str(bag), "--out", str(tmp_path / "rig"), "--image-topic", "/cam_front/image_raw"], capsys) == (
        f"{bag}: no /cam_front/camera_info beside /cam_front/image_raw; pass --camera-info-topic with this camera's: "
        "/cam_left/camera_info (sensor_msgs/msg/CameraInfo, 9 messages)")
    _no_leftovers(tmp_path / "rig")


def test_offsets_near_max_offset_are_pointed_out_regression(tmp_path, capsys) -> None:
    """A LiDAR stamped at its sweep's start and a camera mid-sweep: some scans took the sweep before's image, and
    the summary read as healthy."""
    drive = _drive(images=6, scans=6)
    drive.scan_stamps = [T0 * 10**9 + j * 100_000_000 for j in range(6)]
    drive.image_stamps = [s + 49_000_000 for s in drive.scan_stamps]
    bag = write_bag(tmp_path / "rec.bag", drive)
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig")]) == 0
    assert "note: the median offset is over half of --max-offset: is the LiDAR stamped at the start of its sweep?" \
        in capsys.readouterr().out


def test_no_pair_within_max_offset_is_one_line(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive())
    message = _bad([str(bag), "--out", str(tmp_path / "rig"), "--max-offset", "0.001"], capsys)
    assert message.startswith(f"{bag}: no scan of /velodyne_points has an image of /camera/image_raw within 0.001 s "
                              "(the nearest pair is 0.0")
    _no_leftovers(tmp_path / "rig")


def test_an_unsupported_encoding_names_the_topic_and_encoding(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive(), image="yuv422")
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys).startswith(
        "/camera/image_raw: unsupported image encoding 'yuv422' (supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16, "
        "bayer_rggb8")
    _no_leftovers(tmp_path / "rig")


def test_a_cloud_without_xyz_names_the_topic_and_its_fields(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive(), cloud="no-xyz")
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == \
        "/velodyne_points: the PointCloud2 has no z field (its fields: x y)"


def test_no_transform_and_no_option_says_what_to_give(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive(), tf_topic=None)
    message = _bad([str(bag), "--out", str(tmp_path / "rig")], capsys)
    assert message.startswith(f"{bag}: no chain of transforms from the LiDAR's frame 'velodyne' (/velodyne_points) to "
                              "the camera's 'camera_optical_frame' (/camera/image_raw) in /tf_static or /tf (the bag "
                              "has no /tf_static or /tf transforms); give --T-cam-velo FILE")
    _no_leftovers(tmp_path / "rig")


def test_an_out_folder_that_is_not_empty_is_refused(tmp_path, capsys) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive())
    out = tmp_path / "rig"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert _bad([str(bag), "--out", str(out)], capsys) == f"--out {out}: exists and is not empty; give a new folder"
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    (out / "keep.txt").unlink()  # an empty one is taken
    assert regnet_main(["bag", str(bag), "--out", str(out)]) == 0


def test_without_rosbags_it_says_what_to_install(tmp_path, capsys, monkeypatch) -> None:
    bag = write_bag(tmp_path / "rec.bag", _drive())
    for name in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.setitem(sys.modules, name, None)  # import rosbags.* raises ImportError
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        "regnet bag reads bags with the rosbags package, which is not installed: pip install 'regnet-pl[ros]'")
    _no_leftovers(tmp_path / "rig")


def test_the_cli_lists_bag_and_its_usage(capsys) -> None:
    assert regnet_main([]) == 0
    assert "bag" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        regnet_main(["bag", "--help"])
    usage = capsys.readouterr().out
    assert "--image-topic" in usage and "--T-cam-velo" in usage


def test_max_frames_reads_only_the_start_of_a_long_bag_and_keeps_the_same_frames(tmp_path, monkeypatch) -> None:
    """`--max-frames 2` of a long bag read the whole bag once to pair its stamps (pass 1) before writing two
    frames; it now stops once the first frames are settled, and keeps the frames a full read keeps."""
    drive = _drive(images=90, scans=30)  # 3 s at 10 Hz
    bag = write_bag(tmp_path / "rec.bag", drive)
    full = rosbag.convert_bag([bag], tmp_path / "full", every=2)
    read = []
    messages = rosbag._messages

    def counted(reader, connections, where):
        for item in messages(reader, connections, where):
            read.append(item[0].topic)
            yield item

    monkeypatch.setattr(rosbag, "_messages", counted)
    short = rosbag.convert_bag([bag], tmp_path / "short", every=2, max_frames=2)
    assert [(i.name, p.name) for i, p, _ in short.frames] == [(i.name, p.name) for i, p, _ in full.frames[:2]]
    assert short.read_s is not None and short.read_s < 0.5 * short.bag_s
    assert read.count("/velodyne_points") < 30  # pass 1 stopped early (pass 2 reads up to the second frame)
    assert full.read_s is None  # no --max-frames: the whole bag
    # enough pairs only at the end: the whole bag, and the same frames
    whole = rosbag.convert_bag([bag], tmp_path / "whole", max_frames=30)
    assert whole.read_s is None and len(whole.frames) == 30
    # a /tf_static recorded late (a state publisher started after the sensors): read on until it came
    late = rosbag.convert_bag([write_bag(tmp_path / "late.bag", drive, tf_at=60)], tmp_path / "late", max_frames=2)
    assert late.T_from.startswith("/tf_static") and 0.5 * late.bag_s < late.read_s < late.bag_s


def test_a_compressed_bayer_image_is_demosaiced_not_written_as_its_mosaic_regression(tmp_path) -> None:
    """compressed_image_transport's "bayer_rggb8; png compressed " was written as a grey checkerboard."""
    drive = _drive(scans=2)
    flat = np.zeros((HEIGHT, WIDTH, 3), np.uint8) + np.array([200, 120, 30], np.uint8)  # RGB
    drive.images = [flat.copy() for _ in drive.images]
    bag = write_bag(tmp_path / "rec.bag", drive, image="bayer_png", image_topic="/camera/image_raw/compressed")
    rosbag.convert_bag([bag], tmp_path / "rig")
    image = cv2.imread(str(next((tmp_path / "rig" / "images").iterdir())), cv2.IMREAD_UNCHANGED)
    assert image.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_array_equal(image[2:-2, 2:-2], np.broadcast_to([30, 120, 200], (HEIGHT - 4, WIDTH - 4, 3)))


def test_a_static_transform_published_again_takes_the_last_and_says_so_regression(tmp_path) -> None:
    """A second /tf_static message moving base_link → velodyne by 30 cm was ignored without a word (tf2 takes it)."""
    drive = _drive(scans=2)
    moved = ([BASE_VELO[0][0] + 0.3, *BASE_VELO[0][1:]], BASE_VELO[1])
    bag = write_bag(tmp_path / "rec.bag", drive, tf_again=moved)
    result = rosbag.convert_bag([bag], tmp_path / "rig")
    assert result.notes == ["/tf_static gives base_link → velodyne again, 0.300 m and 0.00° from its first transform: "
                            "the last is taken, as tf2 takes it"]
    expected = np.linalg.inv(_matrix(*BASE_CAM)) @ _matrix(*moved)
    np.testing.assert_allclose(open_source(tmp_path / "rig").T_cam_velo, expected, rtol=0, atol=1e-12)


def test_a_camera_clock_a_sweep_ahead_is_pointed_out_regression(tmp_path, capsys) -> None:
    """Header stamps 0.2 s ahead on the camera paired each scan with the image of two sweeps before, and the summary
    read as healthy; the record times show it."""
    drive = _drive(images=18, scans=6)
    bag = write_bag(tmp_path / "rec.bag", drive, image_clock_ns=200_000_000)
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig")]) == 0
    out = capsys.readouterr().out
    assert "note: the bag recorded /camera/image_raw -199 ms and /velodyne_points 2 ms after their header stamps " \
           "(medians): are the two clocks the same?" in out
    # by record times the pairs are the true ones
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "by_record"), "--stamps", "record"]) == 0
    assert "are the two clocks the same" not in capsys.readouterr().out
    with (tmp_path / "by_record" / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["points"] for r in rows] == [f"{_name(s + 2_000_000)}.npy" for s in drive.scan_stamps]
    assert [r["image"] for r in rows] == [f"{_name(drive.image_stamps[i] + 1_000_000)}.png"
                                          for i, _ in _nearest_pairs(drive)]


def test_clocks_seconds_apart_point_to_record_times_not_a_larger_max_offset_regression(tmp_path, capsys) -> None:
    """A camera stamping from its boot: the error's "a larger --max-offset pairs them" paired every scan with a
    wrong image."""
    drive = _drive(scans=3)
    bag = write_bag(tmp_path / "rec.bag", drive, image_clock_ns=-(T0 - 500) * 10**9)
    message = _bad([str(bag), "--out", str(tmp_path / "rig")], capsys)
    assert message.endswith("are the two clocks the same? --stamps record pairs by the bag's record times")
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig"), "--stamps", "record"]) == 0
    capsys.readouterr()
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "wide"), "--max-offset", "1e10"]) == 0
    assert "note: images and scans are paired 1699999499.9 s apart (median): are the two clocks the same?" \
        in capsys.readouterr().out


def test_a_bag_without_camera_info_takes_an_ost_yaml_regression(tmp_path, capsys) -> None:
    """Without a CameraInfo topic the bag could not be converted at all."""
    drive = _drive(scans=2)
    bag = write_bag(tmp_path / "rec.bag", drive, camera_info=False)
    assert "or give --camera-info with its ost.yaml" in _bad([str(bag), "--out", str(tmp_path / "rig")], capsys)
    ost = tmp_path / "ost.yaml"
    ost.write_text(f"""image_width: {WIDTH}
image_height: {HEIGHT}
camera_name: narrow_stereo
camera_matrix: {{rows: 3, cols: 3, data: {K.reshape(-1).tolist()}}}
distortion_model: plumb_bob
distortion_coefficients: {{rows: 1, cols: 5, data: {PLUMB_BOB}}}
rectification_matrix: {{rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}}
projection_matrix: {{rows: 3, cols: 4, data: [40.5, 0, 31.25, 0, 0, 41, 23.75, 0, 0, 0, 1, 0]}}
""")
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig"), "--camera-info", str(ost)]) == 0
    assert f"the image size and the plumb_bob distortion (D) from {ost}" in capsys.readouterr().out
    source = open_source(tmp_path / "rig")
    np.testing.assert_array_equal(source.K, K)
    assert (source.distortion.model, list(source.distortion.coefficients)) == ("plumb_bob", PLUMB_BOB)
    ost.write_text(ost.read_text().replace("data: [1, 0, 0, 0, 1, 0, 0, 0, 1]", "data: [1, 0]"))
    assert _bad([str(bag), "--out", str(tmp_path / "rig2"), "--camera-info", str(ost)], capsys) == (
        f"{ost}: rectification_matrix must be a mapping with data: 9 numbers, got {{'rows': 3, 'cols': 3, "
        "'data': [1, 0]}")
    _no_leftovers(tmp_path / "rig2")


def test_a_cut_recording_gets_the_reindex_hint(tmp_path, capsys) -> None:
    active = tmp_path / "rec.bag.active"
    active.write_bytes(b"#ROSBAG V2.0\n")
    assert _bad([str(active), "--out", str(tmp_path / "rig")], capsys) == (
        f"{active}: a recording that was cut (rosbag's .active file): rosbag reindex {active}, then pass the rec.bag "
        "it writes")
    folder = tmp_path / "rec2"
    folder.mkdir()
    (folder / "rec2_0.db3").write_bytes(b"")
    assert _bad([str(folder), "--out", str(tmp_path / "rig")], capsys) == (
        f"{folder}: not a ROS 2 bag folder (no metadata.yaml) (a recording that was cut: ros2 bag reindex {folder} "
        "writes it)")


def test_a_camera_info_every_reader_refuses_is_refused_before_the_bag_is_converted_regression(tmp_path,
                                                                                             capsys) -> None:
    """A CameraInfo (or --camera-info file) whose K is in millimetres converted the whole bag, exit 0, into a folder
    that `regnet check` and every other reader then refused (check_camera: a field of view beyond 170°)."""
    drive = _drive(scans=2)
    bag = write_bag(tmp_path / "rec.bag", drive, camera_info=False)
    mm = K.copy()
    mm[0, 0] = mm[1, 1] = 0.5
    ost = tmp_path / "ost.yaml"
    ost.write_text(f"image_width: {WIDTH}\nimage_height: {HEIGHT}\n"
                   f"camera_matrix: {{rows: 3, cols: 3, data: {mm.reshape(-1).tolist()}}}\n"
                   "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    assert _bad([str(bag), "--out", str(tmp_path / "rig"), "--camera-info", str(ost)], capsys) == (
        f"{ost}: K's fx = 0.5 px gives the 64-px image a field of view of 178.2°, more than a pinhole camera's 170°: "
        "is K in millimetres? (in pixels: the focal length in mm × pixels per mm of the sensor)")
    _no_leftovers(tmp_path / "rig")


def test_pairs_seconds_apart_by_record_times_do_not_advise_record_times_regression(tmp_path, capsys) -> None:
    """`--stamps record --max-offset 10` on topics recorded 3 s apart: the note advised `--stamps record`, the option
    in use."""
    drive = _drive(scans=3)
    drive.scan_stamps = [s + 3 * 10**9 for s in drive.scan_stamps]  # the scans recorded (and stamped) 3 s later
    bag = write_bag(tmp_path / "rec.bag", drive)
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig"), "--stamps", "record",
                        "--max-offset", "10"]) == 0
    out = capsys.readouterr().out
    assert "--stamps record pairs" not in out
    assert "note: images and scans are paired 2.9 s apart (median) by the bag's record times: the bag did not record " \
           "them together; a smaller --max-offset leaves such pairs out" in out


# --- gaps found by mutation testing ------------------------------------------------------------------------


def _hand_cloud(xyz: np.ndarray, height: int, point_step: int = 12, row_step: int | None = None,
           z_offset: int = 8) -> SimpleNamespace:
    """A float32 x, y, z PointCloud2 of ``xyz`` (N×3) as ``height`` rows, hand-laid."""
    width = len(xyz) // height
    row_step = width * point_step if row_step is None else row_step
    data = np.zeros(height * row_step, np.uint8)
    for k, p in enumerate(xyz.astype("<f4")):
        start = (k // width) * row_step + (k % width) * point_step
        data[start:start + 8] = np.frombuffer(p[:2].tobytes(), np.uint8)
        data[start + z_offset:start + z_offset + 4] = np.frombuffer(p[2:].tobytes(), np.uint8)
    fields = [SimpleNamespace(name=n, offset=o, datatype=7, count=1) for n, o in (("x", 0), ("y", 4), ("z", z_offset))]
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2)), fields=fields,
                           is_bigendian=False, height=height, width=width, point_step=point_step, row_step=row_step,
                           data=data)


def test_an_unorganized_cloud_keeps_its_zero_points_and_an_organized_one_drops_them() -> None:
    xyz = np.array([[1, 2, 3], [0, 0, 0], [4, 5, 6], [7, 8, 9]], np.float32)
    np.testing.assert_array_equal(rosbag.cloud_points(_hand_cloud(xyz, 1), "/p"), np.c_[xyz, np.zeros(4)])
    np.testing.assert_array_equal(rosbag.cloud_points(_hand_cloud(xyz, 2), "/p"), np.c_[xyz[[0, 2, 3]], np.zeros(3)])


def test_a_cloud_whose_fields_or_rows_overlap_is_refused() -> None:
    xyz = np.ones((4, 3), np.float32)
    with pytest.raises(DataError, match=r"/p: field 'z' at byte 10 lies outside the point_step of 12"):
        # z's 4 bytes at 10..13 cross the 12-byte point into the next one
        crossing = SimpleNamespace(**{**vars(_hand_cloud(xyz, 1, point_step=14, z_offset=10)), "point_step": 12})
        rosbag.cloud_points(crossing, "/p")
    short = SimpleNamespace(**{**vars(_hand_cloud(xyz, 2)), "row_step": 12})  # rows of 2 points in 12 bytes
    # regression: it said "needs 36 bytes, the message holds 48", as if the message were fine
    with pytest.raises(DataError, match=r"/p at 1.000000002: a 2x2 cloud of point_step 12 and row_step 12, shorter "
                                        r"than a row of 24 bytes$"):
        rosbag.cloud_points(short, "/p")


def _mono8(rows: np.ndarray, width: int, step: int, size: int | None = None) -> SimpleNamespace:
    """A mono8 Image of ``rows`` (each ``step`` bytes, the first ``width`` the pixels), cut to ``size`` bytes."""
    data = np.asarray(rows, np.uint8).reshape(-1)[:size]
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2)), height=len(rows),
                           width=width, encoding="mono8", is_bigendian=0, step=step, data=data)


def test_an_image_whose_step_is_shorter_than_a_row_is_refused_regression() -> None:
    """A step of 2 bytes for rows of 4 mono8 pixels read overlapping rows, or was refused as "needs 6 bytes, the
    message holds 8": the step is what is wrong."""
    rows = np.arange(8, dtype=np.uint8).reshape(2, 4)
    with pytest.raises(DataError, match=r"^/cam at 1.000000002: a 2x4 mono8 image of step 2 bytes, shorter than a "
                                        r"row of 4 bytes$"):
        rosbag.decode_image(_mono8(rows, 4, 2), "sensor_msgs/msg/Image", "/cam")



def test_an_image_whose_last_row_has_no_padding_decodes() -> None:
    rows = np.arange(3 * 6, dtype=np.uint8).reshape(3, 6)  # 4 pixels and 2 bytes of padding a row
    decoded = rosbag.decode_image(_mono8(rows, 4, 6, size=2 * 6 + 4), "sensor_msgs/msg/Image", "/cam")
    np.testing.assert_array_equal(decoded, rows[:, :4])


def test_a_later_image_of_another_size_than_the_camera_info_is_refused(tmp_path, capsys) -> None:
    # pass 1 checks the first image's size only: a paired image of another size must not be written
    drive = _drive(scans=2)
    i = _nearest_pairs(drive)[-1][0]
    assert i != 0
    drive.images[i] = drive.images[i][:40]
    bag = write_bag(tmp_path / "rec.bag", drive, image="png", image_topic="/camera/image_raw/compressed")
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        f"/camera/image_raw/compressed at {_name(drive.image_stamps[i])}: the image is 40x64 (height x width), the "
        "camera_info says 48x64")
    _no_leftovers(tmp_path / "rig")


def test_a_compressed_image_with_alpha_is_written_without_it() -> None:
    bgra = np.random.default_rng(5).integers(0, 256, (6, 8, 4), dtype=np.uint8)
    ok, data = cv2.imencode(".png", bgra)
    assert ok
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2)), format="png",
                          data=data.reshape(-1))
    np.testing.assert_array_equal(rosbag.decode_image(msg, "sensor_msgs/msg/CompressedImage", "/cam"), bgra[..., :3])


def test_a_compressed_depth_image_is_refused_as_not_a_cameras() -> None:
    depth = np.full((6, 8), 1500, np.uint16)
    ok, data = cv2.imencode(".png", depth)
    assert ok
    header = np.zeros(12, np.uint8)  # compressed_depth_image_transport's header before the PNG
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2)),
                          format="16UC1; compressedDepth png", data=np.concatenate([header, data.reshape(-1)]))
    with pytest.raises(DataError, match=r"^/depth: a depth image \(format '16UC1; compressedDepth png'\), not a "
                                        r"camera's; pass the camera's image topic$"):
        rosbag.decode_image(msg, "sensor_msgs/msg/CompressedImage", "/depth")


def test_a_tf_edge_never_overrides_the_static_transform_of_the_same_two_frames() -> None:
    # /tf_static first; /tf adds only the pairs of frames it lacks (here base → cam), whichever way round it states
    # the others
    moved = _matrix([1.0, 2.0, 3.0], BASE_VELO[1])
    edges = {"/tf_static": {("base", "velo"): _matrix(*BASE_VELO)},
             "/tf": {("base", "velo"): moved, ("velo", "base"): np.linalg.inv(moved), ("base", "cam_optical"):
                     _matrix(*BASE_CAM)}}
    notes: list[str] = []
    T, source = rosbag._bag_transform(edges, {"cam_optical"}, {"velo"}, "/i", "/p", "bag", notes)
    np.testing.assert_allclose(T, T_CAM_VELO, rtol=0, atol=1e-12)
    assert source == "/tf_static and /tf (velo → base → cam_optical)"
    assert notes == ["T_cam_velo from the first transforms on /tf (no /tf_static chain): right for sensors fixed to "
                     "the vehicle"]


def test_a_cloud_whose_last_row_has_no_padding_decodes() -> None:
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3) + 1
    padded = _hand_cloud(xyz, 2, row_step=30)  # 2 points of 12 bytes and 6 bytes of padding a row
    cut = SimpleNamespace(**{**vars(padded), "data": padded.data[:30 + 24]})
    np.testing.assert_array_equal(rosbag.cloud_points(cut, "/p"), np.c_[xyz, np.zeros(4)])


def test_a_point_with_any_nan_coordinate_is_left_out() -> None:
    xyz = np.array([[np.nan, 2, 3], [1, np.nan, 3], [1, 2, np.nan], [4, 5, 6]], np.float32)
    np.testing.assert_array_equal(rosbag.cloud_points(_hand_cloud(xyz, 1), "/p"), [[4, 5, 6, 0]])


@pytest.mark.parametrize("x", [np.nan, np.inf])
def test_a_quaternion_of_nan_or_inf_is_not_a_rotation(x: float) -> None:
    with pytest.raises(DataError, match=r"^quaternion \(x, y, z, w\) = \((nan|inf), 0.0, 0.0, 1.0\) is not a "
                                        r"rotation$"):
        rosbag.quaternion_matrix(x, 0.0, 0.0, 1.0)


def test_tf_keeps_the_first_transform_of_two_frames(tmp_path) -> None:
    # /tf's first transform stands for one that may move ("the first transforms on /tf"); a later one is not taken
    drive = _drive(scans=2)
    moved = ([BASE_VELO[0][0] + 0.3, *BASE_VELO[0][1:]], BASE_VELO[1])
    bag = write_bag(tmp_path / "rec.bag", drive, tf_topic="/tf", tf_again=moved)
    rosbag.convert_bag([bag], tmp_path / "rig")
    np.testing.assert_allclose(open_source(tmp_path / "rig").T_cam_velo, T_CAM_VELO, rtol=0, atol=1e-12)


def test_a_tf_transform_stated_against_a_static_one_is_not_taken(tmp_path) -> None:
    # /tf gives velodyne → base_link (the static base_link → velodyne the other way round) 3.7 m off: the static wins
    drive = _drive(scans=2)
    inverse = np.linalg.inv(_matrix([1.0, 2.0, 3.0], BASE_VELO[1]))
    reverse = (VELO_FRAME, "base_link", (inverse[:3, 3], Rotation.from_matrix(inverse[:3, :3]).as_quat()))
    bag = write_bag(tmp_path / "rec.bag", drive, tf_moving=reverse)
    result = rosbag.convert_bag([bag], tmp_path / "rig")
    assert result.T_from == "/tf_static (velodyne → base_link → camera_optical_frame)"
    np.testing.assert_allclose(open_source(tmp_path / "rig").T_cam_velo, T_CAM_VELO, rtol=0, atol=1e-12)


def test_an_empty_cloud_is_left_out_and_counted(tmp_path, capsys) -> None:
    drive = _drive(scans=3)
    drive.scans[1] = np.zeros((0, 4))
    bag = write_bag(tmp_path / "rec.bag", drive)
    assert regnet_main(["bag", str(bag), "--out", str(tmp_path / "rig")]) == 0
    out = capsys.readouterr().out
    assert "2 frames from 2 scans of /velodyne_points" in out and "left out: 1 empty clouds" in out
    assert [p.name for p in sorted((tmp_path / "rig" / "points").iterdir())] == [
        f"{_name(drive.scan_stamps[j])}.npy" for j in (0, 2)]


def test_max_frames_with_a_large_every_reads_on_until_its_every_th_frames_are_settled(tmp_path) -> None:
    # --every 15 --max-frames 2 takes pairs 0 and 15: pass 1 may stop once 16 pairs are settled, not 2
    drive = _drive(images=90, scans=30)
    bag = write_bag(tmp_path / "rec.bag", drive)
    full = rosbag.convert_bag([bag], tmp_path / "full", every=15)
    short = rosbag.convert_bag([bag], tmp_path / "short", every=15, max_frames=2)
    assert len(full.frames) == 2
    assert [(i.name, p.name) for i, p, _ in short.frames] == [(i.name, p.name) for i, p, _ in full.frames]


def _info(D: list[float], model: str) -> SimpleNamespace:
    return SimpleNamespace(k=K.reshape(-1), d=D, distortion_model=model, r=np.eye(3).reshape(-1),
                           p=np.hstack([K, np.zeros((3, 1))]).reshape(-1), height=HEIGHT, width=WIDTH)


def test_a_driver_s_zero_padded_d_is_cut_and_a_short_rational_d_filled_with_zeros() -> None:
    _, _, padded, _ = rosbag.camera_calibration(_info([*PLUMB_BOB, 0.0, 0.0, 0.0], "plumb_bob"), "/cam/image_raw", "c")
    assert (padded.model, padded.coefficients) == ("plumb_bob", tuple(PLUMB_BOB))
    _, _, short, _ = rosbag.camera_calibration(_info(list(PLUMB_BOB), "rational_polynomial"), "/cam/image_raw", "c")
    assert (short.model, short.coefficients) == ("rational_polynomial", (*PLUMB_BOB, 0.0, 0.0, 0.0))


def test_an_all_nan_cloud_among_the_frames_is_refused(tmp_path, capsys) -> None:
    # pass 1 decodes the first cloud only: a later paired one of no finite point must not be written as an empty file
    drive = _drive(scans=2)
    drive.scans[1][:, :3] = np.nan
    bag = write_bag(tmp_path / "rec.bag", drive)
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        f"/velodyne_points at {_name(drive.scan_stamps[1])}: the cloud holds no point with finite coordinates")
    _no_leftovers(tmp_path / "rig")


def test_images_of_another_size_than_the_camera_info_are_refused_before_any_is_written(tmp_path, capsys) -> None:
    drive = _drive(scans=2)
    drive.images = [image[:40] for image in drive.images]
    bag = write_bag(tmp_path / "rec.bag", drive, image="png", image_topic="/camera/image_raw/compressed")
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        f"{bag}: the images of /camera/image_raw/compressed are 40x64 (height x width) but /camera/camera_info says "
        "48x64 (binning or a region of interest?)")
    _no_leftovers(tmp_path / "rig")


def test_a_stereo_pairs_left_rectified_images_are_refused_by_their_r() -> None:
    # the left camera of a stereo pair has P's Tx = 0, but its rectified frame is turned by R from the optical frame
    info = _info(list(PLUMB_BOB), "plumb_bob")
    info.r = Rotation.from_euler("y", 0.02).as_matrix().reshape(-1)
    with pytest.raises(DataError, match=r"^c: /cam/image_rect holds a stereo pair's rectified images"):
        rosbag.camera_calibration(info, "/cam/image_rect", "c")


def test_an_ost_yaml_without_projection_matrix_takes_k_for_rectified_images(tmp_path) -> None:
    path = tmp_path / "ost.yaml"
    path.write_text(f"image_width: {WIDTH}\nimage_height: {HEIGHT}\ncamera_matrix: {{rows: 3, cols: 3, data: "
                    f"{K.reshape(-1).tolist()}}}\ndistortion_model: plumb_bob\ndistortion_coefficients: {{rows: 1, "
                    f"cols: 5, data: {PLUMB_BOB}}}\n")
    info, _ = rosbag.read_camera_info(path)
    got, size, distortion, source = rosbag.camera_calibration(info, "/cam/image_rect", str(path))
    np.testing.assert_array_equal(got, K)
    assert (size, distortion, source) == ((HEIGHT, WIDTH), None, "P (rectified images)")


def test_a_lidar_stamped_a_sweep_before_it_is_recorded_is_no_clock_note() -> None:
    # the camera recorded 10 ms after its stamps, the 10 Hz LiDAR 90 ms (a sweep's start): within a period, usual
    stamps = {k * 100_000_000 for k in range(5)}
    images = rosbag._Topic("/cam", stamps=set(stamps), lags=[10_000_000] * 5)
    scans = rosbag._Topic("/lidar", stamps=set(stamps), lags=[90_000_000] * 5)
    assert rosbag._clock_notes(images, scans, 0.05) == []
    scans.lags = [130_000_000] * 5  # more than a sweep apart: one clock is off
    assert rosbag._clock_notes(images, scans, 0.05)[0].startswith("the bag recorded /cam 10 ms and /lidar 130 ms")


def test_a_ros2_bag_folder_with_other_bags_is_refused(tmp_path) -> None:
    (tmp_path / "a.bag").touch()
    (tmp_path / "ros2").mkdir()
    (tmp_path / "ros2" / "metadata.yaml").touch()
    with pytest.raises(ValueError, match=r"^several bags are the parts of one ROS 1 recording \(.bag files\); give a "
                                         r"ROS 2 bag folder alone$"):
        rosbag.bag_paths([tmp_path / "a.bag", tmp_path / "ros2"])


def test_a_lidar_that_stamps_every_scan_0_is_pointed_to_record_times(tmp_path, capsys) -> None:
    drive = _drive(scans=3)
    drive.scan_stamps = [0, 0, 0]
    bag = write_bag(tmp_path / "rec.bag", drive)
    assert _bad([str(bag), "--out", str(tmp_path / "rig")], capsys) == (
        f"{bag}: every header stamp of /velodyne_points is 0: its driver did not stamp its messages, and the images "
        "and scans cannot be paired by them: --stamps record pairs by the bag's record times")
    _no_leftovers(tmp_path / "rig")


def test_a_topic_whose_messages_name_two_frames_has_no_bag_transform() -> None:
    with pytest.raises(DataError, match=r"^bag: the messages of /i name 2 frames \(cam_a, cam_b\); give --T-cam-velo"):
        rosbag._bag_transform({}, {"cam_b", "cam_a"}, {"velo"}, "/i", "/p", "bag", [])


def test_pass_1_settles_pairs_by_the_topic_whose_stamps_end_first() -> None:
    # scans recorded to 5 s, images to 2 s: an image still to come may pair with any scan after 2 s − 0.05 s − 1 s
    images = {k * 100_000_000 for k in range(21)}
    scans = {k * 100_000_000 for k in range(51)}
    assert rosbag._settled_pairs(images, scans, Decimal(50_000_000)) == 10
    assert rosbag._settled_pairs(scans, images, Decimal(50_000_000)) == 10
