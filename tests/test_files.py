"""data/files.py's atomic writes (whole files only, with the permissions of a plainly created file), its
check of output paths before any work, and its YAML reader."""

from __future__ import annotations

import os
import re
import stat
import warnings

import numpy as np
import pytest
import torch

from regnet_pl.data.decalibration import fixed_decalibrations, read_perturbations, write_perturbations
from regnet_pl.data.files import atomic_write_bytes, atomic_write_text, check_output_path, load_yaml
from regnet_pl.data.frame import DataError


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_atomic_writes_are_not_private_to_the_owner_regression(tmp_path):
    """mkstemp creates 0600 files: results, cascade files and rgb_weights were unreadable to everyone else."""
    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # what the process's umask gives a new file (0644 under the usual 022)
    assert _mode(plain) != 0o600 or os.umask(os.umask(0)) == 0o177
    for path in (atomic_write_text(tmp_path / "a.json", "{}"), atomic_write_bytes(tmp_path / "b.pt", b"\0"),
                 write_perturbations(tmp_path / "p.csv", fixed_decalibrations(2, 1.0, 0.1, seed=0))):
        assert _mode(path) == _mode(plain), path


def test_an_atomic_write_replaces_the_file_and_leaves_no_temporary_behind(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    atomic_write_text(target, "first")
    atomic_write_text(target, "second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]
    phis = fixed_decalibrations(3, 5.0, 0.5, seed=1)
    torch.testing.assert_close(read_perturbations(write_perturbations(tmp_path / "p.csv", phis)), phis)


def test_an_output_that_is_a_symlink_or_a_device_is_written_through_or_refused_regression(tmp_path):
    """The rename replaced a symlink by a file (its target kept the old results) and, as root, /dev/full by the
    monitor's CSV."""
    real = tmp_path / "results" / "real.json"
    real.parent.mkdir()
    real.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    assert atomic_write_text(link, '{"new": 1}') == link
    assert link.is_symlink() and real.read_text() == '{"new": 1}'
    assert sorted(p.name for p in real.parent.iterdir()) == ["real.json"]
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match=r"--csv .*pipe: exists and is not a regular file \(a device or a pipe\?\)"):
        check_output_path(fifo, "--csv", folder=False)
    with pytest.raises(ValueError, match=r"pipe: is not a regular file"):
        atomic_write_text(fifo, "x")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    check_output_path(link, "--out", folder=False)  # a link to a file is a file


def test_check_output_path_refuses_what_cannot_be_written(tmp_path):
    folder, file = tmp_path / "folder", tmp_path / "file"
    folder.mkdir()
    file.write_text("")
    assert check_output_path(tmp_path / "new" / "deeper" / "r.json", "--out", folder=False) == (
        tmp_path / "new" / "deeper" / "r.json")
    assert check_output_path(file, "--out", folder=False) == file  # replaced whole later
    assert check_output_path(folder, "--out", folder=True) == folder
    for path, is_folder, message in [(folder, False, "exists and is a folder"),
                                     (file, True, "exists and is not a folder"),
                                     (file / "r.json", False, f"{file} is a file, not a folder"),
                                     (file / "a" / "b", True, f"{file} is a file, not a folder")]:
        with pytest.raises(ValueError, match=f"--out {path}: {message}"):
            check_output_path(path, "--out", folder=is_folder)


def test_check_output_path_refuses_a_read_only_folder(tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    # root may write anywhere: stand in for the permission check an ordinary user gets
    monkeypatch.setattr(os, "access", lambda path, mode: os.fspath(path) != os.fspath(locked))
    with pytest.raises(ValueError, match=f"--csv {locked / 'x.csv'}: {locked} is not writable"):
        check_output_path(locked / "x.csv", "--csv", folder=False)
    with pytest.raises(ValueError, match=f"--out {locked}: {locked} is not writable"):
        check_output_path(locked, "--out", folder=True)


def test_an_output_link_to_a_file_in_a_read_only_folder_is_refused_before_the_work_regression(tmp_path, monkeypatch):
    """A file is written through a symlink, beside the file it names: a link to a file in a read-only folder passed
    the check (the link's own folder is writable) and the write failed after the work, `[Errno 30] Read-only file
    system`, the results lost."""
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / "real.json").write_text("{}")
    link = tmp_path / "out" / "link.json"
    link.parent.mkdir()
    link.symlink_to(locked / "real.json")
    access = os.access
    # root may write anywhere: stand in for a read-only folder (or file system)
    monkeypatch.setattr(os, "access", lambda path, mode: os.fspath(path) != os.fspath(locked) and access(path, mode))
    with pytest.raises(ValueError, match=f"--out {link}: {locked} is not writable \\(the folder of "
                                         f"{locked / 'real.json'}, which the link names\\)"):
        check_output_path(link, "--out", folder=False)
    assert check_output_path(link.parent, "--out", folder=True) == link.parent


def test_intrinsics_allow_rounding_noise_but_not_a_projective_row():
    from regnet_pl.data.files import check_intrinsics

    K = np.array([[700.0, 0.1, 600.0], [1e-13, 700.0, 170.0], [0.0, 0.0, 0.9999999999999999]])
    assert check_intrinsics(K, "calib").shape == (3, 3)  # skew and rounding noise, as calibration tools write
    K[2, 2] = 2.0
    with pytest.raises(ValueError, match=r"calib: K must be \[\[fx, s, cx\]"):
        check_intrinsics(K, "calib")


@pytest.mark.parametrize("text, where", [
    ("a: 1\nb: 2\na: 3\n", "key 'a' appears more than once in one mapping (lines 1 and 3)"),
    ("outer:\n  x: [1, 2]\n  x: [3]\n", "key 'x' appears more than once in one mapping (lines 2 and 3)"),
    ("- {k: 1, k: 2}\n", "key 'k' appears more than once in one mapping (line 1)"),
    ('{"T_cam_velo": 1, "T_cam_velo": 2}', "key 'T_cam_velo' appears more than once in one mapping (line 1)"),
    # regression: an alias's node is its anchor's, so this said "lines 1 and 2", the line of no repeat
    ("a: 1\nb: &k a\n*k : 3\n",
     "key 'a' appears more than once in one mapping (line 1, and again through an alias of the anchor on line 2)"),
])
def test_regression_a_repeated_yaml_key_silently_kept_the_last(tmp_path, text, where):
    """PyYAML keeps the last of two equal keys: a T_cam_velo block appended to a rig's calib.yaml replaced the
    calibration, a second experts: list in a cascade file replaced the first, without a word."""
    path = tmp_path / "f.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=rf"^{path}: {re.escape(where)}$"):
        load_yaml(path)


def test_load_yaml_reads_merges_json_and_empty_files_and_names_the_file_otherwise(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nc:\n  <<: *b\n  x: 3\n")  # a merge's keys may be overridden
    assert load_yaml(path) == {"base": {"x": 1, "y": 2}, "c": {"x": 3, "y": 2}}
    path.write_text('{"a": [1, 2.5], "b": {"c": null}}')
    assert load_yaml(path) == {"a": [1, 2.5], "b": {"c": None}}
    path.write_text("")
    assert load_yaml(path) is None
    path.write_bytes("K: [1, 2]  # café\n".encode("latin-1"))
    with pytest.raises(DataError, match=rf"^{path}: not UTF-8 text \(byte 0xe9 at offset 16\); save it as UTF-8$"):
        load_yaml(path)
    path.write_text("a: [1\n")
    # one line, not PyYAML's several quoting the text
    with pytest.raises(DataError, match=rf"^{path}: not valid YAML at line 2, column 1: expected ',' or '\]', but got "
                                        r"'<stream end>'; while parsing a flow sequence$"):
        load_yaml(path)
    with pytest.raises(DataError, match=rf"^{tmp_path}: cannot read \(Is a directory\)$"):
        load_yaml(tmp_path)


# --- gaps found by mutation testing: hand-made files and matrices ---------------------------------------------


def _scan(n: int = 1000, seed: int = 0) -> np.ndarray:
    """N×4 float32 points 2..20 m away (metres, as a KITTI .bin), reflectance in 0..1."""
    rng = np.random.default_rng(seed)
    return np.hstack([rng.uniform(2.0, 20.0, (n, 1)), rng.uniform(-5.0, 5.0, (n, 2)),
                      rng.uniform(0.0, 1.0, (n, 1))]).astype(np.float32)


def test_a_dark_8_bit_image_is_not_warned_about_as_12_bit_data(tmp_path):
    from PIL import Image

    from regnet_pl.data.files import load_rgb

    # only a 16-bit file read by its top 8 bits is "12-bit data?"; a night-time 8-bit frame is just dark
    path = tmp_path / "dark.png"
    dark = np.full((40, 50, 3), 9, np.uint8)
    Image.fromarray(dark).save(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(load_rgb(path, (40, 50), "test"), dark)


@pytest.mark.parametrize("negative, refused", [(5, False), (30, True), (600, True)])
def test_a_bin_whose_reflectances_are_more_than_a_percent_negative_is_refused(tmp_path, negative, refused):
    from regnet_pl.data.files import load_points

    # 0.5 % negative is a sensor's glitch; 3 % is another layout (N×3 floats read as x, y, z, r)
    points = _scan()
    points[:negative, 3] = -0.5
    path = tmp_path / "scan.bin"
    points.tofile(path)
    if refused:
        with pytest.raises(DataError, match=rf"{path}: {round(negative / 10)} % of the points have a negative "
                                            "reflectance"):
            load_points(path)
    else:
        np.testing.assert_array_equal(load_points(path), points)


def test_the_size_check_names_the_first_truncated_scan(tmp_path):
    from regnet_pl.data.files import check_point_file_sizes

    paths = []
    for i, cut in enumerate((0, 6, 10)):
        path = tmp_path / f"{i:06d}.bin"
        path.write_bytes(_scan(10).tobytes()[:160 - cut])
        paths.append(path)
    with pytest.raises(DataError, match=rf"^{paths[1]}: size 154 bytes is not a multiple of 16"):
        check_point_file_sizes(paths)


def test_pair_by_stem_gives_sorted_stems_and_two_empty_folders_hold_no_frames(tmp_path):
    from regnet_pl.data.files import pair_by_stem

    files = {"0000000010": tmp_path / "b", "0000000002": tmp_path / "a"}
    assert pair_by_stem(files, dict(files), tmp_path / "a", tmp_path / "b") == ["0000000002", "0000000010"]
    with pytest.raises(DataError, match=rf"{tmp_path / 'a'} and {tmp_path / 'b'} hold no frames"):
        pair_by_stem({}, {}, tmp_path / "a", tmp_path / "b")


def test_intrinsics_refuse_a_projective_bottom_row_in_either_column():
    from regnet_pl.data.files import check_intrinsics

    for row, col in ((1, 0), (2, 0), (2, 1)):
        K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 170.0], [0.0, 0.0, 1.0]])
        K[row, col] = 0.01
        with pytest.raises(DataError, match=r"calib: K must be \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\]"):
            check_intrinsics(K, "calib")


def test_check_camera_looks_at_fy_and_cy_as_well_as_fx_and_cx():
    from regnet_pl.data.files import check_camera

    K = np.array([[700.0, 0.0, 620.5], [0.0, 700.0, 187.0], [0.0, 0.0, 1.0]])
    check_camera(K, (375, 1242), "rig", "calib")
    K_mm = K.copy()
    K_mm[1, 1] = 3.0  # fy in millimetres
    with pytest.raises(DataError, match=r"rig: K's fy = 3 px gives the 375-px image a field of view of 178\.2°"):
        check_camera(K_mm, (375, 1242), "rig", "calib")
    K_low = K.copy()
    K_low[1, 2] = 400.0  # cy below the bottom row
    with pytest.raises(DataError, match=r"rig: K's principal point \(cx, cy\) = \(620.5, 400\) lies outside the "
                                        r"375x1242"):
        check_camera(K_low, (375, 1242), "rig", "calib")


@pytest.mark.parametrize("where", [(0, 3), (3, 3), (1, 1)])
def test_a_transform_with_nan_is_refused_not_passed_on(where):
    from regnet_pl.data.files import check_rigid

    # NaN passes every comparison that follows (NaN > tol is False): only the finiteness check stops it
    T = np.eye(4)
    T[where] = np.nan
    with pytest.raises(DataError, match=r"^T_cam_velo: transform has NaN/inf entries$"):
        check_rigid(T, "T_cam_velo")


def test_a_16_bit_grey_image_is_read_by_its_top_8_bits_even_when_its_values_fit_in_8(tmp_path):
    from PIL import Image

    from regnet_pl.data.files import _grey_to_rgb8, load_rgb

    # mode I;16 says 16 bits whatever the values: 200 of 65535 is near black, and the 12-bit warning says so
    path = tmp_path / "grey16.png"
    Image.fromarray(np.full((40, 50), 200, np.uint16)).save(path)
    assert Image.open(path).mode.startswith("I;16")
    with pytest.warns(UserWarning, match=rf"{path}: 16-bit image whose values stay below 4096"):
        assert not load_rgb(path, (40, 50), "test").any()
    # a signed integer image's negative values would wrap to white in uint8
    with pytest.raises(DataError, match=rf"{path}: integer image with values outside 0..65535 \(mode 'I'\)"):
        _grey_to_rgb8(np.array([[-1, 5]], np.int32), "I", path)
