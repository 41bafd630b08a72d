"""Decalibration sampling (paper Sec. III-A) and perturbation CSVs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from regnet_pl.data.decalibration import (
    fixed_decalibrations,
    read_perturbations,
    sample_decalibration,
    sample_params,
    write_perturbations,
)
from regnet_pl.data.frame import DataError
from regnet_pl.geometry import se3_to_params


@pytest.mark.parametrize("max_rot,max_t", [(20.0, 1.5), (1.0, 0.1)])
def test_sampler_bounds_and_uniformity(max_rot, max_t):
    p = sample_params(20000, max_rot, max_t, torch.Generator().manual_seed(1))
    scale = torch.tensor([math.radians(max_rot)] * 3 + [max_t] * 3, dtype=torch.float64)
    u = p / scale
    assert u.abs().max() <= 1.0
    for k in range(6):  # each parameter uniform on [-max, max]
        assert stats.kstest(u[:, k].numpy(), "uniform", args=(-1, 2)).pvalue > 1e-3
    assert torch.corrcoef(u.T).sub(torch.eye(6, dtype=torch.float64)).abs().max() < 0.05
    # the whole range is drawn, up to ±max (the paper's [-20°, 20°] / [-1.5 m, 1.5 m]), not a narrower one: of 20000
    # uniform draws the largest misses 1 by more than 1e-3 with probability e^-10
    assert (u.amax(dim=0) > 0.999).all() and (u.amin(dim=0) < -0.999).all()


def _oracle_T(params: np.ndarray) -> np.ndarray:
    """φ from [roll, pitch, yaw, x, y, z], built by scipy: R = Rz(yaw)·Ry(pitch)·Rx(roll) (extrinsic xyz)."""
    T = np.tile(np.eye(4), (len(params), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", params[:, :3]).as_matrix()
    T[:, :3, 3] = params[:, 3:]
    return T


@pytest.mark.parametrize("max_rot,max_t", [(20.0, 1.5), (1.0, 0.1)])
def test_sampled_transforms_carry_the_sampled_parameters(max_rot, max_t):
    phis = sample_decalibration(500, max_rot, max_t, torch.Generator().manual_seed(3))
    params = sample_params(500, max_rot, max_t, torch.Generator().manual_seed(3))  # the same draws
    assert phis.shape == (500, 4, 4) and phis.dtype == torch.float64
    np.testing.assert_allclose(phis.numpy(), _oracle_T(params.numpy()), atol=1e-12, rtol=0)
    torch.testing.assert_close(se3_to_params(phis), params, atol=1e-12, rtol=0)  # the parameters round-trip
    assert params[:, :3].abs().max() <= math.radians(max_rot)
    assert params[:, 3:].abs().max() <= max_t
    # the perturbations of a seed are the sampler's draws from a generator with that seed
    torch.testing.assert_close(fixed_decalibrations(500, max_rot, max_t, seed=3), phis, atol=0, rtol=0)


def test_the_requested_dtype_is_drawn():
    phis = sample_decalibration(10, 5.0, 0.5, torch.Generator().manual_seed(0), dtype=torch.float32)
    assert phis.dtype == torch.float32 and phis.shape == (10, 4, 4)
    assert sample_params(10, 5.0, 0.5, dtype=torch.float32).dtype == torch.float32


def test_same_seed_same_perturbations_other_seed_other():
    a = fixed_decalibrations(50, 10.0, 0.25, seed=7)
    torch.testing.assert_close(a, fixed_decalibrations(50, 10.0, 0.25, seed=7), atol=0, rtol=0)
    assert not torch.allclose(a, fixed_decalibrations(50, 10.0, 0.25, seed=8))


def test_csv_round_trip(tmp_path):
    phis = fixed_decalibrations(20, 20.0, 1.5, seed=0)
    path = write_perturbations(tmp_path / "p.csv", phis)
    torch.testing.assert_close(read_perturbations(path), phis, atol=1e-10, rtol=0)
    assert [p.name for p in tmp_path.iterdir()] == ["p.csv"]  # no temp file left behind
    assert [line.split(",")[0] for line in path.read_text().splitlines()] == ["id", *map(str, range(20))]


def test_csv_with_spaces_after_the_commas_and_blank_lines_is_read(tmp_path):
    """What a hand edit or a spreadsheet leaves: ", " in the header, an empty line between rows and at the end."""
    path = tmp_path / "p.csv"
    path.write_text("id, roll_deg, pitch_deg, yaw_deg, x_m, y_m, z_m\n"
                    "0, 1, -2, 3, 0.1, -0.2, 0.3\n\n1,0,0,0,0,0,0.5\n\n")
    phis = read_perturbations(path)
    expected = torch.tensor([[1.0, -2.0, 3.0, 0.1, -0.2, 0.3], [0, 0, 0, 0, 0, 0.5]], dtype=torch.float64)
    expected[:, :3] = torch.deg2rad(expected[:, :3])
    torch.testing.assert_close(se3_to_params(phis), expected, atol=1e-12, rtol=0)


def test_a_directory_is_named_as_not_found(tmp_path):
    with pytest.raises(DataError, match="perturbation file not found"):
        read_perturbations(tmp_path)


@pytest.mark.parametrize("text,msg", [
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m\n0,1,2,3,4,5\n", "header must be"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,3,4,5\n", r"p.csv:2: expected 7 columns, got 6"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,x,4,5,6\n", "p.csv:2: not a number"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,nan,4,5,6\n", "NaN"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,3,4,5,inf\n", r"p.csv:2: NaN or inf value"),  # a translation too
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,3,4,5,6,7\n", r"p.csv:2: expected 7 columns, got 8"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n", "no perturbations"),
    # regression: pitch 120° was read back as roll/pitch/yaw 180/60/180 and reported as such
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,0,0,0,0,0,0\n1,0,120,0,0,0,0\n",
     r"p.csv:3: roll and yaw must lie within ±180° and pitch within ±90° \(exclusive\), got roll 0°, pitch 120°"),
    ("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,190,0,0,0,0,0\n", "p.csv:2: roll and yaw must lie within"),
    ("", "header must be"),
])
def test_bad_csv_names_file_and_fault(tmp_path, text, msg):
    path = tmp_path / "p.csv"
    path.write_text(text)
    with pytest.raises(DataError, match=msg):
        read_perturbations(path)


def test_spreadsheet_csv_with_a_byte_order_mark_is_read(tmp_path):
    phis = fixed_decalibrations(3, 5.0, 0.5, seed=1)
    plain = write_perturbations(tmp_path / "p.csv", phis)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())  # Excel's "CSV UTF-8"
    torch.testing.assert_close(read_perturbations(bom), read_perturbations(plain), atol=0, rtol=0)


def test_utf16_csv_names_the_file_regression(tmp_path):
    """A UTF-16 file (Excel's "Unicode text") gave the bare codec error, without the file's name."""
    path = tmp_path / "p16.csv"
    path.write_text("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,3,0.1,0.2,0.3\n", encoding="utf-16")
    with pytest.raises(DataError, match=r"p16.csv: not a UTF-8 text file .*save the CSV as UTF-8"):
        read_perturbations(path)


def test_missing_csv(tmp_path):
    with pytest.raises(DataError, match="perturbation file not found"):
        read_perturbations(tmp_path / "nope.csv")


def test_bad_range():
    with pytest.raises(ValueError, match="max_translation_m"):
        sample_decalibration(1, 20.0, 0.0)


@pytest.mark.parametrize("row,ok", [
    ("0,0,90,0,0,0,0", False), ("0,0,-90,0,0,0,0", False), ("0,0,89.999,0,0,0,0", True),  # pitch: exclusive
    ("0,180,0,-180,0,0,0", True), ("0,0,0,180.001,0,0,0", False), ("0,0,0,-190,0,0,0", False),  # roll, yaw
])
def test_the_angle_bounds_of_a_perturbation_row(tmp_path, row, ok):
    """Pitch must lie strictly within ±90° (at 90° Euler angles lose yaw), roll and yaw within ±180° inclusive;
    yaw is checked as well as roll."""
    path = tmp_path / "p.csv"
    path.write_text("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n" + row + "\n")
    if ok:
        assert read_perturbations(path).shape == (1, 4, 4)
    else:
        with pytest.raises(DataError, match="p.csv:2: roll and yaw must lie within"):
            read_perturbations(path)
