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


def unit_quaternion_strategy():
    """Unit quaternions (w, x, y, z) from four floats, kept away from the zero vector."""
    return st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda v: np.linalg.norm(v) > 0.1).map(
        lambda v: np.asarray(v) / np.linalg.norm(v))


def oracle_R(q) -> np.ndarray:
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()  # scipy is scalar last


@settings(max_examples=60, deadline=None)
@given(unit_quaternion_strategy(), unit_quaternion_strategy())
def test_quaternion_multiply_is_rotation_composition(a, b):
    """The Hamilton product composes rotations: R(a ⊗ b) = R(a) · R(b) (the reverse order gives R(b) · R(a))."""
    ab = g.quaternion_multiply(torch.from_numpy(a), torch.from_numpy(b))
    np.testing.assert_allclose(ab.norm().item(), 1.0, atol=1e-12)
    np.testing.assert_allclose(oracle_R(ab.numpy()), oracle_R(a) @ oracle_R(b), atol=1e-12)
    np.testing.assert_allclose(g.quaternion_to_matrix(ab).numpy(), oracle_R(a) @ oracle_R(b), atol=1e-12)
    # the conjugate inverts: a ⊗ a* = 1
    np.testing.assert_allclose(g.quaternion_multiply(torch.from_numpy(a), g.quaternion_conjugate(torch.from_numpy(a)))
                               .numpy(), [1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_quaternion_multiply_hand_computed():
    one, i, j, k = torch.eye(4, dtype=torch.float64)
    qm = g.quaternion_multiply
    for x, y, expected in [(i, j, k), (j, k, i), (k, i, j), (j, i, -k), (k, j, -i), (i, k, -j),
                           (i, i, -one), (j, j, -one), (k, k, -one), (one, k, k), (k, one, k)]:
        torch.testing.assert_close(qm(x, y), expected, atol=0, rtol=0)
    # (1 + 2i + 3j + 4k)(5 + 6i + 7j + 8k) = -60 + 12i + 30j + 24k, written out by hand
    a = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    b = torch.tensor([5.0, 6.0, 7.0, 8.0], dtype=torch.float64)
    torch.testing.assert_close(qm(a, b), torch.tensor([-60.0, 12.0, 30.0, 24.0], dtype=torch.float64), atol=0, rtol=0)
    torch.testing.assert_close(qm(b, a), torch.tensor([-60.0, 20.0, 14.0, 32.0], dtype=torch.float64), atol=0, rtol=0)
    # leading dimensions broadcast
    assert qm(torch.stack([a, b])[:, None], torch.stack([a, b, a])).shape == (2, 3, 4)


@settings(max_examples=60, deadline=None)
@given(params_strategy(180.0, 10.0))
def test_dual_quaternion_matches_definition(params):
    T = as_T(params)
    p, q = g.dual_quaternion_from_se3(T)
    # oracle: p is scipy's quaternion up to sign (ours has w >= 0); q = ½ (0, t) ⊗ p written out for p = (w, v):
    # ½ (0, t) ⊗ (w, v) = ½ (-t·v, w t + t × v)
    t = np.asarray(params[3:])
    x, y, z, w = Rotation.from_euler("xyz", params[:3]).as_quat()
    oracle_p = np.array([w, x, y, z])
    assert p[0] >= 0
    assert min(np.abs(p.numpy() - oracle_p).max(), np.abs(p.numpy() + oracle_p).max()) < 1e-12
    w, v = p[0].item(), p[1:].numpy()
    oracle_q = 0.5 * np.concatenate([[-t @ v], w * t + np.cross(t, v)])
    np.testing.assert_allclose(q.numpy(), oracle_q, atol=1e-12)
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


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_regression_matrix_to_euler_at_gimbal_lock_reproduces_the_rotation(pitch):
    """At exactly ±90° pitch roll and yaw were read from rounding noise: R came back off by 0.26 (ranges up to
    90° are allowed). Only roll ∓ yaw is defined there; the angles must give back R, and scipy's R."""
    e = torch.tensor([[0.4, pitch, -0.7], [-2.5, pitch, 3.0]], dtype=torch.float64)
    R = g.euler_to_matrix(e)
    back = g.matrix_to_euler(R)
    torch.testing.assert_close(g.euler_to_matrix(back), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(back[:, 1], e[:, 1], atol=1e-12, rtol=0)
    oracle = Rotation.from_euler("xyz", back.numpy()).as_matrix()
    np.testing.assert_allclose(oracle, R.numpy(), atol=1e-12)


@given(st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3), st.floats(-1e-6, 1e-6))
@settings(max_examples=200, deadline=None)
def test_matrix_to_euler_near_gimbal_lock_stays_a_round_trip(angles, offset):
    roll, _, yaw = angles
    e = torch.tensor([roll, math.copysign(math.pi / 2, offset or 1.0) - offset, yaw], dtype=torch.float64)
    R = g.euler_to_matrix(e)
    torch.testing.assert_close(g.euler_to_matrix(g.matrix_to_euler(R)), R, atol=1e-9, rtol=0)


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
    ({"max_rotation_deg": 0.0}, "^max_rotation_deg must be a finite number > 0, got 0.0$"),
    ({"max_translation_m": -1.0}, "^max_translation_m must be a finite number > 0, got -1.0$"),
    ({"f": 0.0}, "^f must be a finite number > 0, got 0.0$"),  # anchored: "f" alone matches "finite"
    ({"max_rotation_deg": float("nan")}, "^max_rotation_deg must be a finite number > 0, got nan$"),
    # Euler angles beyond ±90° do not round-trip (pitch wraps)
    ({"max_rotation_deg": 91.0}, "^max_rotation_deg must be <= 90, got 91.0$"),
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


def test_numpy_inputs_of_a_library_user_are_taken_regression():
    """NumPy scalars were refused as "not a finite number" (np.float32(20) for a range, np.int64(5) for a window,
    a TypeError for a densify kernel), and pose_error of a float32 estimate against a float64 truth, or of NumPy
    arrays, was a torch error."""
    from regnet_pl.filtering import OnlineFilter, filter_estimates
    from regnet_pl.projection import densify

    T = g.params_to_se3(torch.tensor([0.1, -0.2, 0.3, 1.0, -0.5, 0.2], dtype=torch.float64))
    torch.testing.assert_close(g.encode(T, "euler", np.float32(20), 1.5), g.encode(T, "euler", 20.0, 1.5))
    errors = g.pose_error(T.float(), torch.eye(4, dtype=torch.float64))
    assert errors["translation_m"].dtype == torch.float64
    assert g.pose_error(T.numpy(), np.eye(4))["angle_deg"] == pytest.approx(errors["angle_deg"].item(), abs=1e-4)
    assert OnlineFilter(T.numpy(), np.int64(5)).window == 5
    torch.testing.assert_close(filter_estimates(T[None].numpy(), T.numpy()), T)
    depth = torch.rand(8, 8)
    torch.testing.assert_close(densify(depth, np.int64(3)), densify(depth, 3))
    with pytest.raises(ValueError, match="max_rotation_deg must be a finite number > 0, got True"):
        g.encode(T, "euler", True, 1.5)


@pytest.mark.parametrize("pitch,sign", [(math.pi / 2, -1.0), (-math.pi / 2, 1.0)])
def test_at_gimbal_lock_yaw_is_zero_and_roll_takes_the_defined_combination(pitch, sign):
    """At ±90° pitch only roll ∓ yaw is defined; the docstring's choice is yaw = 0 with roll = roll ∓ yaw
    (wrapped), not the atan2 of two rounding-noise entries (which gave yaw ±45°, ±135° at random)."""
    roll = torch.tensor([0.4, -2.5, 0.3, 1.0], dtype=torch.float64)
    yaw = torch.tensor([-0.7, 3.0, 0.0, 0.2], dtype=torch.float64)
    e = torch.stack((roll, torch.full_like(roll, pitch), yaw), -1)
    back = g.matrix_to_euler(g.euler_to_matrix(e))
    torch.testing.assert_close(back[:, 2], torch.zeros(4, dtype=torch.float64), atol=0, rtol=0)
    expected_roll = torch.remainder(e[:, 0] + sign * e[:, 2] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(back[:, 0], expected_roll, atol=1e-12, rtol=0)


@settings(max_examples=40, deadline=None)
@given(params=params_strategy(20.0, 1.5), scale=st.floats(0.2, 5.0))
def test_decode_of_a_dual_quaternion_is_invariant_to_its_overall_scale(params, scale):
    """σ and c·σ are the same rigid transform: decode divides the dual part by the real part's norm, so a
    network whose p comes out 3× too long still gets the right translation (not 3× it)."""
    T = as_T(params)
    y = g.encode(T, "dual_quaternion", 20.0, 1.5, 100.0)
    torch.testing.assert_close(g.decode(scale * y, "dual_quaternion", 20.0, 1.5, 100.0), T, atol=1e-12, rtol=0)


def test_rotation_and_dual_targets_are_the_papers_scaling_hand_computed():
    """Sec. III-A / IV-B: quaternion targets f·p; dual part q = ½ t ⊗ p over m_t/2 (so a pure translation
    gives t/m_t). A yaw of 2θ has p = (cos θ, 0, 0, sin θ); with t = (0.3, 0, 0): q = ½ (0, t) ⊗ p =
    ½ (0, 0.3 cos θ, −0.3 sin θ, 0) (hand-expanded Hamilton product)."""
    theta = math.radians(5.0)
    T = g.params_to_se3(torch.tensor([0.0, 0.0, 2 * theta, 0.3, 0.0, 0.0], dtype=torch.float64))
    c, s = math.cos(theta), math.sin(theta)
    f, m_t = 100.0, 1.5
    expected_quat = [f * c, 0.0, 0.0, f * s, 0.3 / m_t, 0.0, 0.0]
    expected_dual = [f * c, 0.0, 0.0, f * s, 0.0, 0.15 * c / (m_t / 2), -0.15 * s / (m_t / 2), 0.0]
    for rep, expected in (("quaternion", expected_quat), ("dual_quaternion", expected_dual)):
        torch.testing.assert_close(g.encode(T, rep, 20.0, m_t, f), torch.tensor(expected, dtype=torch.float64),
                                   atol=1e-12, rtol=0)
    # a pure translation: the normalised dual part is exactly the normalised translation
    t = torch.tensor([0.75, -1.5, 0.3], dtype=torch.float64)
    y = g.encode(g.se3_from_Rt(torch.eye(3, dtype=torch.float64), t), "dual_quaternion", 20.0, m_t, f)
    torch.testing.assert_close(y[4:], torch.cat((torch.zeros(1, dtype=torch.float64), t / m_t)), atol=1e-12, rtol=0)


def test_the_rotation_range_is_inclusive_up_to_90_degrees():
    """check_ranges says "must be <= 90": 90° itself is a valid range (the round trip holds at the lock)."""
    g.check_ranges(90.0, 1.5)
    g.check_ranges(90, 1.5, 100.0)
    with pytest.raises(ValueError, match="must be <= 90"):
        g.check_ranges(90.0 + 1e-9, 1.5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_check_rigid_refuses_a_rotation_off_by_more_than_rounding(dtype):
    """The default tolerance is rounding (1e-6 in float64, 1e-4 in float32), not a loose one: a 3×3 block scaled by
    1 + 2e-5 in float64 (R Rᵀ off by 4e-5) or by 1.002 in float32 (0.2 % off, 2 mm at 1 m) is no rotation, while the
    same T rounded to float32 is one."""
    T = as_T([0.3, -0.2, 0.1, 1.0, -0.5, 0.2]).to(dtype)
    g.check_rigid(T)
    g.check_rigid(as_T([0.3, -0.2, 0.1, 1.0, -0.5, 0.2]).float())
    bad = T.clone()
    bad[:3, :3] *= 1 + 2e-5 if dtype == torch.float64 else 1.002
    with pytest.raises(ValueError, match="orthonormal"):
        g.check_rigid(bad)
    bottom = T.clone()
    bottom[3, 0] = 2e-3
    with pytest.raises(ValueError, match="last row"):
        g.check_rigid(bottom)
