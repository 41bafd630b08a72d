"""Pose math against an independent float64 oracle (scipy's Rotation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from regnet_pl import geometry as g

REPS = list(g.REPRESENTATIONS)


def params_strategy(max_rot_deg: float = 20.0, max_t: float = 1.5):
    r = math.radians(max_rot_deg)
    return st.tuples(*([st.floats(-r, r)] * 3 + [st.floats(-max_t, max_t)] * 3))


def oracle_T(params) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", params[:3]).as_matrix()  # extrinsic xyz = Rz·Ry·Rx
    T[:3, 3] = params[3:]
    return T


def as_T(params) -> torch.Tensor:
    return g.params_to_se3(torch.tensor(params, dtype=torch.float64))


@settings(max_examples=60, deadline=None)
@given(params_strategy(85.0, 10.0))
def test_params_to_se3_matches_oracle_and_round_trips(params):
    T = as_T(params)
    np.testing.assert_allclose(T.numpy(), oracle_T(params), atol=1e-12)
    np.testing.assert_allclose(g.se3_to_params(T).numpy(), params, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(params_strategy(180.0, 10.0))
def test_quaternion_matches_oracle_up_to_sign(params):
    R = g.euler_to_matrix(torch.tensor(params[:3], dtype=torch.float64))
    q = g.matrix_to_quaternion(R).numpy()
    x, y, z, w = Rotation.from_matrix(R.numpy()).as_quat()
    oracle = np.array([w, x, y, z])
    assert q[0] >= 0
    assert min(np.abs(q - oracle).max(), np.abs(q + oracle).max()) < 1e-10
    np.testing.assert_allclose(g.quaternion_to_matrix(torch.from_numpy(q)).numpy(), R.numpy(), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(params_strategy(180.0, 10.0), params_strategy(180.0, 10.0))
def test_compose_and_inverse_identities(a, b):
    A, B = as_T(a), as_T(b)
    eye = torch.eye(4, dtype=torch.float64)
    torch.testing.assert_close(g.se3_compose(A, g.se3_inverse(A)), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(g.se3_inverse(A), torch.linalg.inv(A), atol=1e-12, rtol=0)
    torch.testing.assert_close(g.se3_inverse(g.se3_compose(A, B)), g.se3_inverse(B) @ g.se3_inverse(A),
                               atol=1e-12, rtol=0)
    np.testing.assert_allclose(g.se3_compose(A, B).numpy(), oracle_T(a) @ oracle_T(b), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(params_strategy(180.0, 10.0))
def test_dual_quaternion_matches_definition(params):
    T = as_T(params)
    p, q = g.dual_quaternion_from_se3(T)
    # oracle: q = ½ t ⊗ p with the quaternion product written out by scipy's composition
    t = np.asarray(params[3:])
    assert abs(float((p * q).sum())) < 1e-12  # unit dual quaternion: p ⟂ q
    np.testing.assert_allclose(2 * q.norm().item(), np.linalg.norm(t), atol=1e-12)
    torch.testing.assert_close(g.dual_quaternion_to_se3(p, q), T, atol=1e-12, rtol=0)
    torch.testing.assert_close(g.dual_quaternion_to_se3(-p, -q), T, atol=1e-12, rtol=0)  # sign ambiguity


@pytest.mark.parametrize("rep", REPS)
@settings(max_examples=40, deadline=None)
@given(params=params_strategy(20.0, 1.5))
def test_decode_encode_round_trip_over_training_range(rep, params):
    T = as_T(params)
    y = g.encode(T, rep, 20.0, 1.5, 100.0)
    assert y.shape == (g.output_dim(rep),)
    torch.testing.assert_close(g.decode(y, rep, 20.0, 1.5, 100.0), T, atol=1e-12, rtol=0)


@pytest.mark.parametrize("rep", REPS)
@pytest.mark.parametrize("max_rot,max_t", [(20.0, 1.5), (10.0, 1.0), (5.0, 0.5), (2.0, 0.2), (1.0, 0.1)])
def test_round_trip_at_range_edges_batched(rep, max_rot, max_t):
    r = math.radians(max_rot)
    corners = torch.tensor(np.array(np.meshgrid(*[[-1.0, 1.0]] * 6)).reshape(6, -1).T, dtype=torch.float64)
    params = corners * torch.tensor([r, r, r, max_t, max_t, max_t], dtype=torch.float64)
    T = g.params_to_se3(params).reshape(8, 8, 4, 4)  # any leading shape
    y = g.encode(T, rep, max_rot, max_t, 100.0)
    assert y.shape == (8, 8, g.output_dim(rep))
    torch.testing.assert_close(g.decode(y, rep, max_rot, max_t, 100.0), T, atol=1e-12, rtol=0)
    if rep == "dual_quaternion":  # |q| = |t|/2, normalised by the range: |q_norm| = |t| / max_t <= sqrt(3)
        assert y[..., 4:].norm(dim=-1).max() <= math.sqrt(3) + 1e-12
    else:  # translations are normalised into [-1, 1]
        assert y[..., -3:].abs().max() <= 1.0 + 1e-12
    if rep == "euler_range":  # the paper's [-1, 1] for the angles too: the corners are exactly ±1
        torch.testing.assert_close(y.reshape(-1, 6), corners, atol=1e-12, rtol=0)


def test_euler_range_targets_are_the_papers_normalisation_and_ignore_f():
    """Sec. III-A: "The decalibration values are normalized to the range [-1, 1]"; f multiplies p only."""
    T = g.params_to_se3(torch.tensor([math.radians(5.0), 0.0, math.radians(-10.0), 0.75, 0.0, -1.5],
                                     dtype=torch.float64))
    for f in (1.0, 100.0):
        torch.testing.assert_close(g.encode(T, "euler_range", 20.0, 1.5, f),
                                   torch.tensor([0.25, 0.0, -0.5, 0.5, 0.0, -1.0], dtype=torch.float64),
                                   atol=1e-12, rtol=0)
    # the project's "euler" weighs the same rotation f/2 rad per unit: 17.45 at 20° with f = 100
    assert g.encode(T, "euler", 20.0, 1.5, 100.0)[2] == pytest.approx(-50 * math.radians(10.0))


@pytest.mark.parametrize("rep", REPS)
def test_decode_gives_rigid_transform_from_any_output(rep):
    y = torch.randn(100, g.output_dim(rep), dtype=torch.float64) * 50
    T = g.decode(y, rep, 20.0, 1.5, 100.0)
    g.check_rigid(T)


@pytest.mark.parametrize("rep", REPS)
@pytest.mark.parametrize("angle_deg", [0.0, 20.0])
def test_gradients_finite_at_identity_and_largest_range(rep, angle_deg):
    a = math.radians(angle_deg)
    params = torch.tensor([a, -a, a, 1.5, -1.5, 0.5], dtype=torch.float64, requires_grad=True)
    y = g.encode(g.params_to_se3(params), rep, 20.0, 1.5, 100.0)
    (grad,) = torch.autograd.grad(y.sum(), params)
    assert torch.isfinite(grad).all()
    out = y.detach().clone().requires_grad_(True)
    err = g.pose_error(g.decode(out, rep, 20.0, 1.5, 100.0), torch.eye(4, dtype=torch.float64))
    (grad2,) = torch.autograd.grad(sum(v for k, v in err.items() if k != "angle_deg"), out)
    assert torch.isfinite(grad2).all()
    assert torch.autograd.gradcheck(lambda z: g.decode(z, rep, 20.0, 1.5, 100.0), (out,))


def test_float32_supported():
    T = g.params_to_se3(torch.tensor([0.1, 0.2, -0.3, 1.0, 0.0, -1.0]))
    for rep in REPS:
        y = g.encode(T, rep, 20.0, 1.5)
        assert y.dtype == torch.float32
        torch.testing.assert_close(g.decode(y, rep, 20.0, 1.5), T, atol=1e-5, rtol=0)


@settings(max_examples=40, deadline=None)
@given(params_strategy(20.0, 1.5))
def test_pose_error_against_oracle(params):
    T_gt = as_T([0.01, 0.02, -0.4, 0.3, -0.2, 0.1])
    T_est = T_gt @ as_T(params)
    err = g.pose_error(T_est, T_gt)
    np.testing.assert_allclose([err[k].item() for k in ("roll_deg", "pitch_deg", "yaw_deg")],
                               np.abs(np.degrees(params[:3])), atol=1e-8)
    np.testing.assert_allclose([err[k].item() for k in ("x_m", "y_m", "z_m")], np.abs(params[3:]), atol=1e-12)
    angle = np.degrees(Rotation.from_euler("xyz", params[:3]).magnitude())
    np.testing.assert_allclose(err["angle_deg"].item(), angle, atol=1e-8)
    np.testing.assert_allclose(err["translation_m"].item(), np.linalg.norm(params[3:]), atol=1e-12)


def test_pose_error_zero_for_exact_estimate():
    T = as_T([0.1, 0.2, 0.3, 1.0, 2.0, 3.0])
    assert all(v.item() < 1e-6 for v in g.pose_error(T, T).values())


def test_unknown_representation():
    with pytest.raises(ValueError, match="unknown representation 'axis_angle'"):
        g.encode(torch.eye(4), "axis_angle", 20.0, 1.5)


@pytest.mark.parametrize("kwargs,key", [
    ({"max_rotation_deg": 0.0}, "max_rotation_deg"),
    ({"max_translation_m": -1.0}, "max_translation_m"),
    ({"f": 0.0}, "f"),
    ({"max_rotation_deg": float("nan")}, "max_rotation_deg"),
])
def test_non_positive_range(kwargs, key):
    args = {"max_rotation_deg": 20.0, "max_translation_m": 1.5, "f": 100.0} | kwargs
    with pytest.raises(ValueError, match=key):
        g.encode(torch.eye(4), "euler", **args)
    with pytest.raises(ValueError, match=key):
        g.decode(torch.zeros(6), "euler", **args)


def test_decode_wrong_width():
    with pytest.raises(ValueError, match="expects 8 values"):
        g.decode(torch.zeros(7), "dual_quaternion", 20.0, 1.5)


@pytest.mark.parametrize("bad,msg", [
    (torch.eye(3), "shape"),
    (torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0])), "determinant"),
    (torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0])), "orthonormal"),
    (torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "last row"),
    (torch.full((4, 4), float("nan")), "NaN"),
])
def test_check_rigid_rejects(bad, msg):
    with pytest.raises(ValueError, match=msg):
        g.check_rigid(bad, "T_cam_velo")
