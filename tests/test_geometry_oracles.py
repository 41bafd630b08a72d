"""regnet_pl.geometry against float64 oracles written out with NumPy (tests/oracles.py): the contracts that
mutation testing found unpinned (refusals, tolerances, broadcasting, the dtype of a pose error's truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from oracles import rotation, transform

from regnet_pl import geometry as g

REPS = list(g.REPRESENTATIONS)


def _random_rotations(n: int, seed: int) -> np.ndarray:
    """n×3×3 oracle rotations of angles drawn in ±180° (roll, yaw) and ±90° (pitch)."""
    rng = np.random.default_rng(seed)
    angles = rng.uniform([-180.0, -90.0, -180.0], [180.0, 90.0, 180.0], size=(n, 3))
    return np.stack([rotation(a) for a in angles])


@pytest.mark.parametrize("name", ["max_rotation_deg", "max_translation_m", "f"])
def test_check_ranges_refuses_an_infinite_range(name):
    """A "finite number > 0": inf passes ``value > 0``, so only the finiteness check refuses it (a range of inf
    would normalise every target to 0)."""
    args = {"max_rotation_deg": 20.0, "max_translation_m": 1.5, "f": 100.0} | {name: math.inf}
    with pytest.raises(ValueError, match=f"^{name} must be a finite number > 0, got inf$"):
        g.check_ranges(**args)


def test_check_rigid_names_the_type_of_a_numpy_matrix():
    with pytest.raises(ValueError, match="^T_cam_velo must be a torch.Tensor, got ndarray$"):
        g.check_rigid(np.eye(4), "T_cam_velo")


def test_check_rigid_accepts_rotations_written_to_six_decimals():
    """A calibration file that holds R to 6 decimals (``%.6f``) has R Rᵀ off by up to 1.5e-6 off the diagonal:
    past float64's 1e-6 rounding tolerance, so the orthonormality check allows 10× it (the last row stays exact)."""
    R = np.round(_random_rotations(200, seed=0), 6)
    off = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3))
    assert off.max() > 1e-6  # some of them do go past 1e-6, and stay within 1e-5
    assert off.max() < 1e-5
    T = np.tile(np.eye(4), (200, 1, 1))
    T[:, :3, :3] = R
    g.check_rigid(torch.from_numpy(T), "T_cam_velo")


@pytest.mark.parametrize("dtype,offset", [(torch.float64, 5e-6), (torch.float32, 5e-4)])
def test_check_rigid_holds_the_last_row_to_rounding(dtype, offset):
    """The last row gets the dtype's tolerance itself (1e-6 / 1e-4), not the 10× that R Rᵀ is allowed."""
    T = torch.from_numpy(transform(np.array([10.0, -5.0, 30.0, 0.2, -0.1, 1.0]))).to(dtype)
    g.check_rigid(T)
    T[3, 2] = offset
    with pytest.raises(ValueError, match="last row must be"):
        g.check_rigid(T)


def test_se3_from_Rt_broadcasts_a_rotation_over_translations():
    """Leading dimensions of R and t broadcast against each other, as the docstring's ``...`` says."""
    R = _random_rotations(2, seed=1)
    t = np.random.default_rng(2).normal(size=(5, 3))
    T = g.se3_from_Rt(torch.from_numpy(R[0]), torch.from_numpy(t))
    oracle = np.tile(np.eye(4), (5, 1, 1))
    oracle[:, :3, :3], oracle[:, :3, 3] = R[0], t
    np.testing.assert_allclose(T.numpy(), oracle, atol=0)
    T = g.se3_from_Rt(torch.from_numpy(R[:, None]), torch.from_numpy(t))
    assert T.shape == (2, 5, 4, 4)
    np.testing.assert_allclose(T[1].numpy()[:, :3, :3], np.broadcast_to(R[1], (5, 3, 3)), atol=0)
    np.testing.assert_allclose(T[1].numpy()[:, :3, 3], t, atol=0)


def test_se3_compose_of_no_transform_is_refused():
    with pytest.raises(ValueError, match="needs at least one transform"):
        g.se3_compose()
    T = torch.from_numpy(transform(np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])))
    assert g.se3_compose(T) is T


def test_decode_refuses_an_unknown_representation():
    with pytest.raises(ValueError, match="unknown representation 'axis_angle'"):
        g.decode(torch.zeros(6), "axis_angle", 20.0, 1.5)


@pytest.mark.parametrize("rep", REPS)
@pytest.mark.parametrize("extra", [-1, 1])
def test_decode_refuses_outputs_of_another_width(rep, extra):
    """One output too many is refused as one too few is (a dual quaternion's 8 would pass for a quaternion's 7)."""
    dim = g.output_dim(rep)
    with pytest.raises(ValueError, match=f"^{rep} expects {dim} values in the last dimension, got {dim + extra}$"):
        g.decode(torch.zeros(3, dim + extra, dtype=torch.float64), rep, 20.0, 1.5)


def test_pose_error_is_float64_for_a_float32_truth():
    """The truth is cast too, not only the estimate: a float32 T_gt against a float64 estimate would be a matmul
    dtype error (the NumPy regression test covers the reverse case)."""
    delta = np.array([2.0, -1.0, 3.0, 0.1, -0.2, 0.05])
    T_gt = transform(np.array([0.5, 1.0, -90.0, 0.0, -0.08, -0.27]))
    err = g.pose_error(torch.from_numpy(T_gt @ transform(delta)), torch.from_numpy(T_gt).float())
    assert err["translation_m"].dtype == torch.float64
    np.testing.assert_allclose(
        [err[k].item() for k in ("roll_deg", "pitch_deg", "yaw_deg")], np.abs(delta[:3]), atol=1e-4
    )
    np.testing.assert_allclose(err["translation_m"].item(), np.linalg.norm(delta[3:]), atol=1e-6)
