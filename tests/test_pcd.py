"""PCL ``.pcd`` point files: PCL's own files (tests/data/pcd, written by pcl-tools 1.13) against their ascii
text, the LZF unpacker against a compressor, own-rig folders of .pcd scans, and every refusal."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regnet_pl.data.files import check_point_file_sizes, load_points
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.pcd import lzf_decompress
from regnet_pl.data.rig import OwnRigFolder, inspect_folder, write_rig_calib

FIXTURES = Path(__file__).parent / "data" / "pcd"
ENCODINGS = ("ascii", "binary", "binary_compressed")


def lzf_compress(data: bytes) -> bytes:
    """liblzf's format, greedy over the last place each 3 bytes were seen: literal runs of 1–32 bytes and back
    references of 3–264 bytes up to 8192 back, overlapping ones included (a run of one byte)."""
    out, literal, last = bytearray(), bytearray(), {}
    i = 0

    def flush() -> None:
        for k in range(0, len(literal), 32):
            chunk = literal[k:k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literal.clear()

    while i < len(data):
        ref = last.get(data[i:i + 3]) if i + 3 <= len(data) else None
        if i + 3 <= len(data):
            last[data[i:i + 3]] = i
        if ref is not None and 0 < i - ref <= 8192:
            length = 3
            while length < 264 and i + length < len(data) and data[ref + length] == data[i + length]:
                length += 1
            flush()
            distance = i - ref - 1
            code = length - 2
            if code < 7:
                out.extend((code << 5 | distance >> 8, distance & 0xFF))
            else:
                out.extend((7 << 5 | distance >> 8, code - 7, distance & 0xFF))
            i += length
        else:
            literal.append(data[i])
            i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, columns: dict[str, np.ndarray], encoding: str, height: int = 1,
              header_extra: str = "", viewpoint: str = "0 0 0 1 0 0 0") -> Path:
    """A PCD file of the given per-point columns (dtype = the field's type), as PCL lays each encoding out."""
    n = len(next(iter(columns.values())))
    kinds = {"f": "F", "i": "I", "u": "U"}
    fields = " ".join(columns)
    sizes = " ".join(str(c.dtype.itemsize) for c in columns.values())
    types = " ".join(kinds[c.dtype.kind] for c in columns.values())
    head = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\n"
            f"COUNT {' '.join('1' for _ in columns)}\nWIDTH {n // height}\nHEIGHT {height}\nVIEWPOINT {viewpoint}\n"
            f"POINTS {n}\n{header_extra}DATA {encoding}\n").encode()
    if encoding == "ascii":
        rows = zip(*(c.tolist() for c in columns.values()), strict=True)
        body = "".join(" ".join(repr(v) for v in row) + "\n" for row in rows).encode()
    elif encoding == "binary":
        record = np.dtype([(f"f{k}", c.dtype.newbyteorder("<")) for k, c in enumerate(columns.values())])
        table = np.empty(n, dtype=record)
        for k, c in enumerate(columns.values()):
            table[f"f{k}"] = c
        body = table.tobytes()
    else:
        raw = b"".join(c.astype(c.dtype.newbyteorder("<")).tobytes() for c in columns.values())
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    path.write_bytes(head + body)
    return path


def ascii_table(path: Path) -> np.ndarray:
    """The oracle: PCL's ascii text read by NumPy, float64, one row per point."""
    lines = path.read_text().splitlines()
    return np.loadtxt(lines[lines.index(next(x for x in lines if x.startswith("DATA"))) + 1:], ndmin=2)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_pcl_written_unorganized_cloud_reads_as_its_ascii_text(encoding: str) -> None:
    table = ascii_table(FIXTURES / "velodyne_ascii.pcd")  # x y z intensity ring time, row 7 NaN
    with pytest.warns(UserWarning, match=rf"velodyne_{encoding}.pcd: dropped 1 of 50 points with NaN/inf"):
        points = load_points(FIXTURES / f"velodyne_{encoding}.pcd")
    expected = np.delete(table[:, :4], 7, axis=0).astype(np.float32)
    assert points.dtype == np.float32
    np.testing.assert_array_equal(points, expected)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_pcl_written_organized_cloud_drops_pixels_without_a_return_silently(encoding: str) -> None:
    table = ascii_table(FIXTURES / "ouster_ascii.pcd")  # x y z t intensity(uint16) reflectivity ring(uint8)
    xyz = table[:, :3]
    returns = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    assert 0 < returns.sum() < len(table) - 50  # the fixture has both kinds of missing pixel
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        points = load_points(FIXTURES / f"ouster_{encoding}.pcd")
    np.testing.assert_array_equal(points, np.c_[xyz[returns], table[returns, 4]].astype(np.float32))


def test_pcl_pads_its_binary_files_to_whole_pages_and_the_padding_is_not_points_regression() -> None:
    # PCL's writer rounds the data up to whole 4096-byte pages: 50 records of 22 bytes, then zero bytes
    data = (FIXTURES / "velodyne_binary.pcd").read_bytes()
    start = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    assert len(data) - start == 4992 and not any(data[start + 50 * 22:])
    with pytest.warns(UserWarning, match="dropped 1 of 50 points"):
        assert len(load_points(FIXTURES / "velodyne_binary.pcd")) == 49
    check_point_file_sizes([FIXTURES / "velodyne_binary.pcd"])


def test_pcl_compressed_fixture_holds_every_kind_of_lzf_run() -> None:
    """So that the fixture test above covers them: literals, short, long and overlapping back references."""
    data = (FIXTURES / "ouster_binary_compressed.pcd").read_bytes()
    start = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    size, _ = np.frombuffer(data, "<u4", count=2, offset=start)
    src, ip, op, kinds = data[start + 8:start + 8 + int(size)], 0, 0, set()
    while ip < len(src):
        ctrl = src[ip]
        if ctrl < 32:
            kinds.add("literal")
            ip, op = ip + ctrl + 2, op + ctrl + 1
            continue
        length = (ctrl >> 5) + (src[ip + 1] if ctrl >> 5 == 7 else 0) + 2
        distance = ((ctrl & 0x1F) << 8) + src[ip + 1 + (ctrl >> 5 == 7)] + 1
        kinds |= {"long" if ctrl >> 5 == 7 else "short"} | ({"overlapping"} if length > distance else set())
        ip, op = ip + 2 + (ctrl >> 5 == 7), op + length
    assert kinds == {"literal", "short", "long", "overlapping"}


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.binary(min_size=1, max_size=40), st.integers(1, 300)), max_size=30))
def test_lzf_unpacks_what_the_compressor_packs(pieces: list[tuple[bytes, int]]) -> None:
    data = b"".join(piece * repeat for piece, repeat in pieces)  # repeats make long and overlapping references
    assert lzf_decompress(lzf_compress(data), len(data)) == data


def test_lzf_refuses_corrupt_streams() -> None:
    data = bytes(range(50)) * 20
    packed = lzf_compress(data)
    for bad, why in [(packed[:-5], "cut off|unpacks to"), (packed[:-1], "cut off|unpacks to"),
                     (bytes([5, 1, 2]), "unpacks to"), (bytes([0x20, 0x05]), "before the start"),
                     (packed + b"\x00x", "unpacks to")]:
        with pytest.raises(DataError, match=rf"scan.pcd: corrupt binary_compressed PCD data \(.*({why})"):
            lzf_decompress(bad, len(data), "scan.pcd")
    with pytest.raises(DataError, match="unpacks to"):
        lzf_decompress(packed, len(data) + 1, "scan.pcd")


def _columns(n: int = 200, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"x": rng.uniform(2, 50, n).astype(np.float32), "y": rng.normal(0, 5, n).astype(np.float32),
            "z": rng.normal(0, 1, n).astype(np.float32), "intensity": rng.integers(0, 255, n).astype(np.uint8),
            "ring": rng.integers(0, 64, n).astype(np.uint16)}


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_fields_in_any_order_with_padding_doubles_and_integer_intensity(tmp_path: Path, encoding: str) -> None:
    c = _columns()
    cols = {"ring": c["ring"], "_": np.zeros(200, np.uint8), "intensity": c["intensity"],
            "z": c["z"].astype(np.float64), "y": c["y"], "x": c["x"].astype(np.float64)}
    points = load_points(write_pcd(tmp_path / "scan.pcd", cols, encoding))
    np.testing.assert_array_equal(points, np.c_[c["x"], c["y"], c["z"], c["intensity"]].astype(np.float32))


@pytest.mark.parametrize("name", ["reflectance", "i", None])
def test_the_reflectance_is_intensity_reflectance_or_i_else_zero(tmp_path: Path, name: str | None) -> None:
    c = _columns()
    cols = {"x": c["x"], "y": c["y"], "z": c["z"]} | ({name: c["ring"].astype(np.float32)} if name else {})
    points = load_points(write_pcd(tmp_path / "scan.pcd", cols, "binary"))
    np.testing.assert_array_equal(points[:, 3], c["ring"] if name else 0)


def test_an_own_rig_folder_of_pcd_scans_gives_the_kitti_frames(kitti_sample_root: Path, tmp_path: Path) -> None:
    drive = KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")
    rig = tmp_path / "my_rig"
    (rig / "images").mkdir(parents=True)
    (rig / "points").mkdir()
    for i, encoding in enumerate(("binary", "ascii")):
        shutil.copy(drive.image_files[i], rig / "images" / f"{i:06d}.png")
        p = drive[i].points
        write_pcd(rig / "points" / f"{i:06d}.pcd", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "intensity": p[:, 3]},
                  encoding)
    write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    source = OwnRigFolder(rig)
    for i in range(2):
        np.testing.assert_array_equal(source[i].points, drive[i].points)
        np.testing.assert_array_equal(source[i].image, drive[i].image)
    report = inspect_folder(rig)
    assert report.kind == "own_rig" and report.problems == [] and report.warnings == []
    p = drive[0].points
    write_pcd(rig / "points" / "000000.pcd", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]}, "binary_compressed")
    report = inspect_folder(rig)  # regnet check says what training will say
    assert report.problems == [] and report.warnings[0].startswith("1 of 2 scans (e.g. ")
    assert "are binary_compressed PCD files" in report.warnings[0]
    np.testing.assert_array_equal(OwnRigFolder(rig)[0].points[:, :3], p[:, :3])


def test_training_warns_once_about_compressed_scans(tmp_path: Path) -> None:
    paths = [write_pcd(tmp_path / f"{i}.pcd", _columns(50, i), enc)
             for i, enc in enumerate(("binary_compressed", "binary", "binary_compressed"))]
    with pytest.warns(UserWarning, match=r"2 of 3 scans \(e.g. .*0.pcd\) are binary_compressed PCD files") as record:
        check_point_file_sizes(paths)
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_point_file_sizes(paths[1:2])


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_a_truncated_pcd_is_refused_by_the_size_check_and_the_loader(tmp_path: Path, encoding: str) -> None:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), encoding)
    path.write_bytes(path.read_bytes()[:-10])
    for read in (load_points, lambda p: check_point_file_sizes([p])):
        with pytest.raises(DataError, match=r"scan.pcd: truncated PCD file"):
            read(path)


def _header_edit(tmp_path: Path, old: str, new: str, encoding: str = "binary") -> Path:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), encoding)
    data = path.read_bytes()
    assert old.encode() in data
    path.write_bytes(data.replace(old.encode(), new.encode(), 1))
    return path


@pytest.mark.parametrize(("old", "new", "message"), [
    ("FIELDS", "FIELDZ", "PCD header lacks FIELDS"),
    ("SIZE 4 4 4 1 2", "SIZE 4 4 4 1", "PCD header has 5 FIELDS but 4 SIZE values"),
    ("TYPE F F F U U", "TYPE F F F U X", "field 'ring' has TYPE X SIZE 2, which PCD does not define"),
    ("SIZE 4 4 4 1 2", "SIZE 4 4 2 1 2", "field 'z' has TYPE F SIZE 2, which PCD does not define"),
    ("POINTS 200", "POINTS 201", r"PCD header says POINTS 201 but WIDTH × HEIGHT = 200"),
    ("WIDTH 200", "WIDTH two", "PCD header's WIDTH must be one non-negative integer, got 'two'"),
    ("COUNT 1 1 1 1 1", "COUNT 1 1 0 1 1", "PCD header's COUNT of 'z' must be one positive integer"),
    ("COUNT 1 1 1 1 1", "COUNT 3 1 1 1 1", "field 'x' has COUNT 3, expected 1"),
    ("DATA binary", "DATA binary_lz4", "unknown PCD DATA encoding 'binary_lz4'"),
    ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 1 0 0", "VIEWPOINT must be 7 numbers"),
    # one too many is as wrong as one too few (zip(strict=True) failed as a bare ValueError)
    ("SIZE 4 4 4 1 2", "SIZE 4 4 4 1 2 2", "PCD header has 5 FIELDS but 6 SIZE values"),
    ("POINTS 200", "POINTS 199", r"PCD header says POINTS 199 but WIDTH × HEIGHT = 200"),
    ("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 0 1 0 0 0 0", "VIEWPOINT must be 7 numbers"),
    ("FIELDS x y z", "FIELDS x y h", "PCD file has no 'z' field \\(it has x y h intensity ring\\)"),
    ("DATA binary\n", "", "not a PCD file"),
])
def test_bad_headers_are_refused_naming_the_file(tmp_path: Path, old: str, new: str, message: str) -> None:
    with pytest.raises(DataError, match=rf"scan.pcd: {message}"):
        load_points(_header_edit(tmp_path, old, new))


def test_the_viewpoint_is_not_applied_as_in_pcl(tmp_path: Path) -> None:
    """ROS 1's pointcloud_to_pcd keeps the points in the LiDAR's frame and writes its pose as VIEWPOINT."""
    c = _columns()
    ours = load_points(write_pcd(tmp_path / "scan.pcd", c, "binary", viewpoint="12 3 0 0.7071068 0 0 0.7071068"))
    np.testing.assert_array_equal(ours, np.c_[c["x"], c["y"], c["z"], c["intensity"]].astype(np.float32))


def test_version_0_5_headers_read_as_pcl_reads_them(tmp_path: Path) -> None:
    """COLUMNS for FIELDS, and no SIZE, TYPE, COUNT, WIDTH or HEIGHT: float32 fields in one row of POINTS
    (what pcl_convert_pcd_ascii_binary 1.13 reads from such a file)."""
    path = tmp_path / "old.pcd"
    path.write_text("# .PCD v.5 - Point Cloud Data file format\nVERSION .5\nCOLUMNS x y z i\nPOINTS 2\n"
                    "DATA ascii\n1.5 2 3 7\n4 5 6.25 8\n")
    np.testing.assert_array_equal(load_points(path), np.array([[1.5, 2, 3, 7], [4, 5, 6.25, 8]], np.float32))


def test_a_long_header_whose_comment_says_data_passes_the_size_check_regression(tmp_path: Path) -> None:
    # the size check read 4 KiB and, finding "DATA" in a comment there, refused a file the loader reads
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "binary")
    data = path.read_bytes()
    path.write_bytes(b"# DATA from the left LiDAR " + b"x" * 5000 + b"\n" + data)
    check_point_file_sizes([path])
    assert len(load_points(path)) == 200


def test_integer_coordinates_are_refused_as_units_unknown(tmp_path: Path) -> None:
    c = _columns()
    path = write_pcd(tmp_path / "scan.pcd", {"x": (c["x"] * 1000).astype(np.int32), "y": c["y"], "z": c["z"]},
                     "binary")
    with pytest.raises(DataError, match=r"scan.pcd: field 'x' is int32, expected float metres \(TYPE F\)"):
        load_points(path)


def test_bad_ascii_data_and_files_that_are_not_pcd_are_refused(tmp_path: Path) -> None:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "ascii")
    text = path.read_text()
    path.write_text(text.rsplit("\n", 2)[0] + "\n")
    with pytest.raises(DataError, match=r"scan.pcd: ascii PCD data hold 199 lines, the header says 200 points"):
        load_points(path)
    lines = text.splitlines()
    path.write_text("\n".join([*lines[:-1], lines[-1] + " 7"]) + "\n")
    with pytest.raises(DataError, match=r"scan.pcd: ascii PCD point 199 \(data line 200\) holds 6 values, the "
                                        r"header says 5 per point"):
        load_points(path)
    # regression: one value short on the first line and one too many on the last still made 1000 values, and
    # every point between them was read a column off
    header_end = next(i for i, line in enumerate(lines) if line.startswith("DATA")) + 1
    first = lines[header_end].rsplit(" ", 1)[0]
    path.write_text("\n".join([*lines[:header_end], first, *lines[header_end + 1:-1], lines[-1] + " 7"]) + "\n")
    with pytest.raises(DataError, match=r"scan.pcd: ascii PCD point 0 \(data line 1\) holds 4 values"):
        load_points(path)
    path.write_text(text + "1 2 3 4 5\n")  # PCL reads the first POINTS lines and so do we
    np.testing.assert_array_equal(load_points(path), load_points(write_pcd(tmp_path / "same.pcd", _columns(), "ascii")))
    lines = text.splitlines()
    path.write_text("\n".join([*lines[:-1], "abc " + lines[-1].split(" ", 1)[1]]) + "\n")
    with pytest.raises(DataError, match=r"scan.pcd: ascii PCD data hold a value that is not a number"):
        load_points(path)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(DataError, match=r"scan.pcd: not a PCD file"):
        load_points(path)
    path.write_bytes(b"")  # regression: "no DATA line in its first 0 bytes"
    with pytest.raises(DataError, match=r"scan.pcd: empty file, not a PCD file$"):
        load_points(path)
    empty = write_pcd(tmp_path / "empty.pcd", {k: v[:0] for k, v in _columns().items()}, "binary")
    with pytest.raises(DataError, match=r"empty.pcd: empty scan"):
        load_points(empty)


def test_check_names_a_truncated_scan_past_max_frames_and_still_warns_about_compressed_ones(tmp_path: Path) -> None:
    # regressions: the pre-start size check stopped at the first truncated file, losing the compressed-PCD warning,
    # and `regnet check --max-frames` said ok about a scan that training refuses
    paths = [write_pcd(tmp_path / f"{i}.pcd", _columns(50, i), enc)
             for i, enc in enumerate(("binary", "binary_compressed"))]
    paths[0].write_bytes(paths[0].read_bytes()[:-10])
    with pytest.warns(UserWarning, match="1 of 2 scans"), pytest.raises(DataError, match="0.pcd: truncated"):
        check_point_file_sizes(paths)


def test_check_with_max_frames_names_a_truncated_scan_after_them(kitti_sample_root: Path, tmp_path: Path) -> None:
    drive = KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")
    rig = tmp_path / "rig"
    (rig / "images").mkdir(parents=True)
    (rig / "points").mkdir()
    for i in range(3):
        shutil.copy(drive.image_files[i], rig / "images" / f"{i:06d}.png")
        shutil.copy(drive.point_files[i], rig / "points" / f"{i:06d}.bin")
    (rig / "points" / "000002.bin").write_bytes((rig / "points" / "000002.bin").read_bytes()[:-6])
    write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    report = inspect_folder(rig, max_frames=2)
    assert len(report.problems) == 1 and "000002.bin: size" in report.problems[0]
    assert len(inspect_folder(rig).problems) == 1  # named once when its frame is checked too


# --- gaps found by mutation testing ------------------------------------------------------------------------


def _padded_pcd(path: Path, encoding: str, xyz: np.ndarray, pad: np.ndarray, intensity: np.ndarray) -> Path:
    """x y z as float32, a 3-byte ``_`` field of COUNT 3 (PCL's padding), intensity float32: hand-laid bytes."""
    n = len(xyz)
    head = (f"VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 3 1\nWIDTH {n}\n"
            f"HEIGHT 1\nPOINTS {n}\nDATA {encoding}\n").encode()
    if encoding == "ascii":
        body = "".join(" ".join(repr(float(v)) for v in (*p, *q, r)) + "\n"
                       for p, q, r in zip(xyz, pad, intensity, strict=True)).encode()
    elif encoding == "binary":
        record = np.dtype([("xyz", "<f4", 3), ("_", "u1", 3), ("i", "<f4")])  # 19 bytes, unaligned as PCL's
        table = np.empty(n, record)
        table["xyz"], table["_"], table["i"] = xyz, pad, intensity
        body = table.tobytes()
    else:
        raw = b"".join([*(xyz[:, k].astype("<f4").tobytes() for k in range(3)), pad.astype("u1").tobytes(),
                        intensity.astype("<f4").tobytes()])
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    path.write_bytes(head + body)
    return path


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_a_field_of_count_3_before_the_intensity_is_skipped_in_every_encoding(tmp_path: Path, encoding: str) -> None:
    # the record size, the field offsets and an ascii line's value positions count COUNT values per field
    rng = np.random.default_rng(3)
    xyz = rng.uniform(2, 30, (40, 3)).astype(np.float32)
    pad = rng.integers(0, 255, (40, 3))
    intensity = rng.uniform(0, 100, 40).astype(np.float32)
    points = load_points(_padded_pcd(tmp_path / "scan.pcd", encoding, xyz, pad, intensity))
    np.testing.assert_array_equal(points, np.c_[xyz, intensity])


def test_header_keys_types_and_encodings_in_lower_case_are_read(tmp_path: Path) -> None:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "binary")
    head, _, body = path.read_bytes().partition(b"DATA binary\n")
    lower = b"\n".join(line.split(b" ", 1)[0].lower() + b" " + line.split(b" ", 1)[1].replace(b"F", b"f")
                       if not line.startswith(b"#") else line for line in head.rstrip(b"\n").split(b"\n"))
    path.write_bytes(lower + b"\ndata Binary\n" + body)
    c = _columns()
    np.testing.assert_array_equal(load_points(path), np.c_[c["x"], c["y"], c["z"], c["intensity"]].astype(np.float32))


def test_a_version_0_5_cloud_is_one_row_and_keeps_its_zero_points(tmp_path: Path) -> None:
    # only an organized cloud (HEIGHT > 1) reads an all-zero point as a pixel without a return
    path = tmp_path / "old.pcd"
    path.write_text("VERSION .5\nCOLUMNS x y z i\nPOINTS 3\nDATA ascii\n1.5 2 3 7\n0 0 0 1\n4 5 6.25 8\n")
    np.testing.assert_array_equal(load_points(path), np.array([[1.5, 2, 3, 7], [0, 0, 0, 1], [4, 5, 6.25, 8]],
                                                              np.float32))


def test_a_signed_16_bit_intensity_keeps_its_sign(tmp_path: Path) -> None:
    c = _columns()
    intensity = np.arange(-100, 100, dtype=np.int16)
    points = load_points(write_pcd(tmp_path / "scan.pcd", {"x": c["x"], "y": c["y"], "z": c["z"],
                                                           "intensity": intensity}, "binary"))
    np.testing.assert_array_equal(points[:, 3], intensity.astype(np.float32))


def test_intensity_is_taken_before_reflectance(tmp_path: Path) -> None:
    c = _columns()
    cols = {"x": c["x"], "y": c["y"], "z": c["z"], "reflectance": c["ring"].astype(np.float32),
            "intensity": c["intensity"]}
    np.testing.assert_array_equal(load_points(write_pcd(tmp_path / "scan.pcd", cols, "ascii"))[:, 3], c["intensity"])


def test_a_header_of_20_kib_passes_the_size_check(tmp_path: Path) -> None:
    # the check reads 4 KiB, then up to the 64 KiB the loader reads
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "binary")
    path.write_bytes(b"".join(b"# a comment line of about sixty bytes, " + b"x" * 20 + b"\n" for _ in range(340))
                     + path.read_bytes())
    assert path.read_bytes().index(b"DATA") > 20_000
    assert check_point_file_sizes([path]) is None and len(load_points(path)) == 200


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_a_pcd_one_byte_short_is_refused_by_the_size_check_and_the_loader(tmp_path: Path, encoding: str) -> None:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), encoding)
    path.write_bytes(path.read_bytes()[:-1])
    for read in (load_points, lambda p: check_point_file_sizes([p])):
        with pytest.raises(DataError, match=r"scan.pcd: truncated PCD file"):
            read(path)


def test_ascii_lines_that_all_hold_one_value_too_many_are_refused(tmp_path: Path) -> None:
    # every line alike, so loadtxt reads them: their count must still be the header's
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "ascii")
    head, _, body = path.read_text().partition("DATA ascii\n")
    path.write_text(head + "DATA ascii\n" + "".join(f"{line} 0\n" for line in body.splitlines()))
    with pytest.raises(DataError, match=r"scan.pcd: ascii PCD point 0 \(data line 1\) holds 6 values, the header "
                                        r"says 5 per point"):
        load_points(path)


def test_compressed_data_that_unpack_to_more_than_the_points_are_refused(tmp_path: Path) -> None:
    path = write_pcd(tmp_path / "scan.pcd", _columns(), "binary_compressed")
    data = bytearray(path.read_bytes())
    start = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    data[start + 4:start + 8] = (int.from_bytes(data[start + 4:start + 8], "little") + 5).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"scan.pcd: binary_compressed data unpack to 3005 bytes, the header's 200 "
                                        r"points of 15 bytes are 3000"):
        load_points(path)
