"""Oracles for how a command runs and ends: ``--device auto`` and the device types torch has no module for,
``--threads``' parser, Ctrl-C bookkeeping, REGNET_DEBUG, the program's name, SIGTERM as SystemExit(143), and the
Frame dataclass and its swap partner."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import signal
import sys
import threading

import numpy as np
import pytest
import torch

from regnet_pl.data.frame import DataError, Frame, swap_partner
from regnet_pl.exits import Interrupts, debugging, interrupted, program, say_error, terminated_as_exit
from regnet_pl.runtime import add_threads_argument, resolve_device

# ---------------------------------------------------------------------------------- runtime


@pytest.mark.parametrize("cuda", [True, False])
def test_auto_is_cuda_exactly_when_cuda_is_available(cuda, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert resolve_device("auto") == torch.device("cuda" if cuda else "cpu")


def test_a_device_type_without_a_torch_module_is_refused_in_one_line():
    # torch parses "hpu", but has no torch.hpu to ask whether one is there: a ValueError, not a TypeError
    assert getattr(torch, "hpu", None) is None
    with pytest.raises(ValueError, match=re.escape("--device hpu: regnet-pl cannot compute on 'hpu'")):
        resolve_device("hpu")


def test_threads_argument_parses_an_integer_and_refuses_a_fraction(capsys):
    p = argparse.ArgumentParser()
    add_threads_argument(p)
    assert p.parse_args(["--threads", "2"]).threads == 2 and p.parse_args([]).threads is None
    assert isinstance(p.parse_args(["--threads", "2"]).threads, int)
    with pytest.raises(SystemExit):
        p.parse_args(["--threads", "1.5"])  # torch.set_num_threads takes an int
    assert "invalid int value: '1.5'" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- exits


def test_the_handler_notes_the_ctrl_c_and_raises_keyboard_interrupt(monkeypatch):
    monkeypatch.setattr(Interrupts, "seen", False)
    with pytest.raises(KeyboardInterrupt):
        Interrupts.handler(signal.SIGINT, None)
    assert Interrupts.seen


def test_install_replaces_only_pythons_default_handler_and_forgets_an_earlier_ctrl_c(terminal_sigint, monkeypatch):
    monkeypatch.setattr(Interrupts, "seen", True)  # from an earlier command in the same process
    assert Interrupts.install() is signal.default_int_handler
    assert not Interrupts.seen and signal.getsignal(signal.SIGINT) == Interrupts.handler

    def own(signum, frame):  # a program's own handler stays
        pass

    signal.signal(signal.SIGINT, own)
    assert Interrupts.install() is None and signal.getsignal(signal.SIGINT) is own


def test_install_outside_the_main_thread_changes_nothing(terminal_sigint):
    got = []
    worker = threading.Thread(target=lambda: got.append(Interrupts.install()))
    worker.start()
    worker.join()
    assert got == [None] and signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.parametrize("seen, code, expected", [(True, 1, True), (True, 2, False), (True, None, False),
                                                  (False, 1, False)])
def test_interrupted_is_a_ctrl_c_seen_and_lightnings_exit_1(seen, code, expected, monkeypatch):
    monkeypatch.setattr(Interrupts, "seen", seen)
    assert interrupted(SystemExit(code)) is expected


@pytest.mark.parametrize("value, expected", [("1", True), ("yes", True), ("", False), (None, False)])
def test_debugging_is_a_non_empty_regnet_debug(value, expected, monkeypatch):
    # REGNET_DEBUG= (empty, as `env REGNET_DEBUG= regnet ...` unsets it for a command) asks for nothing
    if value is None:
        monkeypatch.delenv("REGNET_DEBUG", raising=False)
    else:
        monkeypatch.setenv("REGNET_DEBUG", value)
    assert debugging() is expected


@pytest.mark.parametrize("argv0, name", [("/venv/bin/lightning", "lightning"), ("lightning", "lightning"),
                                         ("/venv/bin/regnet", "regnet"), ("/opt/pytorch-lightning", "regnet"),
                                         ("/x/lightning/regnet", "regnet")])
def test_program_is_lightning_only_for_a_program_file_named_lightning(argv0, name, monkeypatch):
    monkeypatch.setattr(sys, "argv", [argv0, "fit"])
    assert program() == name


def test_say_error_prints_one_line_on_stderr_and_raises_under_regnet_debug(monkeypatch, capsys):
    monkeypatch.delenv("REGNET_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["/venv/bin/regnet", "export"])
    err = ValueError("bad")
    say_error("export", err)
    say_error("sweep", err, label="")
    assert capsys.readouterr() == ("", "regnet export: error: bad\nregnet sweep: bad\n")
    monkeypatch.setenv("REGNET_DEBUG", "1")
    with pytest.raises(ValueError, match="bad") as raised:
        say_error("export", err)
    assert raised.value is err and capsys.readouterr().err == ""


def test_say_error_under_the_lightning_name_starts_its_line_with_lightning_regression(monkeypatch, capsys):
    """`lightning evaluate --threads 0` said "regnet evaluate: error: ..." while a missing file in the same command
    (said by the cli) began "lightning evaluate: error: ...": one command, two program names."""
    monkeypatch.delenv("REGNET_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["/venv/bin/lightning", "evaluate"])
    say_error("evaluate", ValueError("--threads must be >= 1, got 0"))
    assert capsys.readouterr().err == "lightning evaluate: error: --threads must be >= 1, got 0\n"


def test_a_sigterm_is_system_exit_143_with_a_word_and_the_handler_is_put_back(capsys):
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    with pytest.raises(SystemExit) as stop, terminated_as_exit():
        os.kill(os.getpid(), signal.SIGTERM)
    assert stop.value.code == 128 + signal.SIGTERM == 143
    assert capsys.readouterr().err == "terminated (SIGTERM)\n"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_programs_own_or_ignored_sigterm_is_left_alone():
    def own(signum, frame):
        pass

    for kept in (own, signal.SIG_IGN):
        previous = signal.signal(signal.SIGTERM, kept)
        try:
            with terminated_as_exit():
                assert signal.getsignal(signal.SIGTERM) is kept
            assert signal.getsignal(signal.SIGTERM) is kept
        finally:
            signal.signal(signal.SIGTERM, previous)


def test_terminated_as_exit_outside_the_main_thread_changes_nothing():
    seen = []

    def run():
        with terminated_as_exit():
            seen.append(signal.getsignal(signal.SIGTERM))

    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    assert seen == [signal.SIG_DFL]


# ---------------------------------------------------------------------------------- frame


@pytest.mark.parametrize("length", [1, 2, 3, 4, 7, 10])
def test_swap_partner_is_half_a_sequence_away(length):
    for index in range(length):
        expected = (index + length // 2) % length  # by hand: 10 frames → 0↔5, 9→4; 7 frames → 0→3, 6→2
        assert swap_partner(index, length) == expected
    if length >= 2:  # another frame, and for an even length the pairing is an involution
        assert all(swap_partner(i, length) != i for i in range(length))
    if length % 2 == 0:
        assert all(swap_partner(swap_partner(i, length), length) == i for i in range(length))


def test_frame_image_size_is_height_then_width_and_the_frame_is_frozen():
    frame = Frame(image=np.zeros((3, 5, 3), np.uint8), points=np.zeros((0, 4), np.float32), K=np.eye(3),
                  T_cam_velo=np.eye(4), frame_id="d/0")
    assert frame.image_size == (3, 5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        frame.frame_id = "d/1"


def test_a_data_error_is_a_value_error():
    # the commands answer a ValueError raised by regnet's checks with one line and exit 2, not a traceback
    assert issubclass(DataError, ValueError)


# ---------------------------------------------------------------------------------- paired frames

# KITTI's axes: the LiDAR's x (forward) is the camera's z, its y (left) the camera's -x, its z (up) the camera's -y.
# Row 2 of R ([1, 0, 0]) is not column 2 ([0, -1, 0]): a depth taken from the wrong one shows
R_KITTI = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
H, W = 40, 60
K_PX = np.array([[50.0, 0.0, 29.5], [0.0, 50.0, 19.5], [0.0, 0.0, 1.0]])


def _T(t_z: float = 0.0, dtype: type = np.float64) -> np.ndarray:
    T = np.eye(4, dtype=dtype)
    T[:3, :3] = R_KITTI
    T[2, 3] = t_z
    return T


def _paired(tmp_path, scans, T=None, sizes=None, **kw):
    from PIL import Image

    from regnet_pl.data.paired import PairedFrames

    images, points = [], []
    for i, scan in enumerate(scans):
        h, w = (sizes or {}).get(i, (H, W))
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[:, :, 0] = np.arange(w, dtype=np.uint8)[None, :]  # column index in red: a crop's offset shows
        rgb[:, :, 1] = np.arange(h, dtype=np.uint8)[:, None]  # row index in green
        Image.fromarray(rgb).save(tmp_path / f"{i}.png")
        np.save(tmp_path / f"{i}.npy", np.asarray(scan, np.float32))
        images.append(tmp_path / f"{i}.png")
        points.append(tmp_path / f"{i}.npy")
    return PairedFrames("rig", [f"rig/{i}" for i in range(len(scans))], images, points, K_PX if "K" not in kw
                        else kw.pop("K"), _T() if T is None else T, (H, W), "calib.yaml", **kw)


AHEAD = [[5.0, 1.0, 0.5], [8.0, -2.0, 0.0]]  # in front of the camera: camera z = LiDAR x


def test_paired_frames_refuse_lists_of_different_lengths(tmp_path):
    from regnet_pl.data.paired import PairedFrames

    a, b = [tmp_path / "0.png"], [tmp_path / "0.npy"]
    for ids, images, points in ((["x", "y"], a, b), (["x"], a + a, b), (["x"], a, b + b)):
        with pytest.raises(ValueError, match="must have the same length"):
            PairedFrames("rig", ids, images, points, K_PX, _T(), (H, W), "calib.yaml")


def test_every_index_from_minus_n_to_n_minus_1_is_a_frame_and_others_are_refused(tmp_path):
    source = _paired(tmp_path, [AHEAD] * 3)
    for index in (-3, -2, -1, 0, 1, 2):
        assert source[index].frame_id == f"rig/{index % 3}"
    assert source[np.int64(-1)].frame_id == "rig/2"  # a numpy index, e.g. from a permutation
    for index in (3, -4):
        with pytest.raises(IndexError, match=f"frame index {index} out of range for 3 frames"):
            source[index]
    for index in (slice(0, 2), 1.0):
        with pytest.raises(TypeError, match="frames are read one at a time"):
            source[index]


@pytest.mark.parametrize("scan, T, ok", [
    (AHEAD, _T(), True),
    ([[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]], _T(), True),  # one point ahead is enough
    ([[0.0, 3.0, 1.0]], _T(), False),  # depth exactly 0: on the camera's plane, not in front of it
    ([[0.0, 3.0, 1.0]], _T(t_z=2.0), True),  # the translation moves it 2 m ahead
    ([[1.0, 3.0, 1.0]], _T(t_z=-2.0), False),  # ... or 1 m behind
    ([[-5.0, -4.0, 0.0], [-1.0, 4.0, 2.0]], _T(), False),  # ahead along the LiDAR's y and z, behind the camera
])
def test_a_scan_is_read_exactly_when_some_point_lies_in_front_of_the_camera(tmp_path, scan, T, ok):
    # oracle in float64: camera depth = R[2] · p + t_z, by hand for each row
    depth = np.asarray(scan) @ T[2, :3] + T[2, 3]
    assert bool((depth > 0).any()) is ok
    source = _paired(tmp_path, [scan], T=T)
    if ok:
        assert len(source[0].points) == len(scan)
    else:
        with pytest.raises(DataError, match=r"0\.npy: no point lies in front of the camera"):
            source[0]


def test_a_crop_moves_k_and_the_image_and_an_undistort_sees_the_whole_image_first(tmp_path):
    seen = []

    def undistort(image):
        seen.append(image.shape)
        return image

    source = _paired(tmp_path, [AHEAD], crop=(30, 40), undistort=undistort)
    top, left = H - 30, (W - 40) // 2  # bottom-aligned, centred: 10, 10
    frame = source[0]
    assert seen == [(H, W, 3)]
    assert source.image_size == frame.image_size == (30, 40) and source.calib_image_size == (H, W)
    np.testing.assert_array_equal(source.calib_K, K_PX)
    expected_K = K_PX.copy()
    expected_K[0, 2] -= left
    expected_K[1, 2] -= top
    np.testing.assert_array_equal(frame.K, expected_K)
    assert frame.image[0, 0, 0] == left and frame.image[0, 0, 1] == top
    assert repr(source) == "PairedFrames('rig', 1 frames, image_size=(30, 40))"


def test_frames_hold_copies_of_the_calibration_in_float64(tmp_path):
    K = K_PX.copy()
    source = _paired(tmp_path, [AHEAD], T=_T(dtype=np.int64), K=K)
    K[0, 2] = 0.0  # the caller's array, changed afterwards
    assert source.K[0, 2] == 29.5
    frame = source[0]
    assert frame.T_cam_velo.dtype == np.float64 and frame.K.dtype == np.float64
    frame.K[0, 0] = frame.T_cam_velo[0, 3] = -1.0
    assert source.K[0, 0] == 50.0 and source.T_cam_velo[0, 3] == 0.0
    np.testing.assert_array_equal(source[0].K, K_PX)


def test_check_image_sizes_refuses_any_image_not_only_the_first(tmp_path):
    source = _paired(tmp_path, [AHEAD] * 3, sizes={2: (W, H)})
    with pytest.raises(DataError, match=r"2\.png: image is 60x40 .*calib\.yaml says 40x60"):
        source.check_image_sizes()


def test_a_principal_point_outside_the_stated_image_is_refused_when_the_source_opens(tmp_path):
    K = K_PX.copy()
    K[0, 2] = W + 5.0
    with pytest.raises(DataError, match=r"rig: K's principal point \(cx, cy\) = \(65, 19\.5\) lies outside"):
        _paired(tmp_path, [AHEAD], K=K)


def test_a_commands_own_lines_start_with_the_name_it_was_run_as_regression(tmp_path, monkeypatch, capsys):
    """`lightning synth` printed "regnet synth: 1 drive(s) ..." (and a rerun "regnet synth: ... already complete")
    while its errors began "lightning synth: error: ...": the notes of synth, demo, experts, sweep, calibrate,
    predict and pretrain-rgb hard-coded "regnet"."""
    from regnet_pl.data.synthetic.cli import main as synth_main

    monkeypatch.setattr(sys, "argv", ["/venv/bin/lightning", "synth"])
    argv = ["--out", str(tmp_path / "s"), "--preset", "tiny", "--drives", "1", "--frames", "1"]
    assert synth_main(argv) == 0 and synth_main(argv) == 0  # the second run finds the drive complete
    out = capsys.readouterr()
    said = [line for line in (out.out + out.err).splitlines() if " synth: " in line]
    assert len(said) >= 2 and any("already complete" in line for line in said), said
    assert all(line.startswith("lightning synth: ") for line in said), said
    with pytest.raises(SystemExit):  # argparse's own usage line and error
        synth_main(["--frames", "x"])
    err = capsys.readouterr().err
    assert err.startswith("usage: lightning synth ") and "\nlightning synth: error: argument --frames" in err, err


def test_no_message_in_the_source_hard_codes_the_program_name_regression():
    # the behavioural test above reaches synth only; this holds the other commands' notes, argparse's prog (its
    # usage and errors) and the progress bars' labels to program() too
    import pathlib

    import regnet_pl

    pattern = re.compile(r"""["']regnet [a-z][a-z-]*(["':]| --)""")
    found = [f"{path.name}:{n}" for path in pathlib.Path(regnet_pl.__file__).parent.rglob("*.py")
             for n, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, found
