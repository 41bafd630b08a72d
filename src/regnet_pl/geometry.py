"""SE(3) pose math and the three regression representations of a decalibration φ.

Conventions (used everywhere in regnet-pl):

* ``T_cam_velo`` maps LiDAR (velodyne) points into the camera frame, metres: ``x_cam = T_cam_velo @ x_velo``.
* A decalibration φ acts in the LiDAR frame: ``H_init = H_gt @ φ``. The network regresses φ, and the
  corrected estimate is ``H_hat = H_init @ inverse(φ_hat)`` (the paper's Ĥ = H_init·φ̂⁻¹).
* Roll, pitch and yaw are rotations about the LiDAR x, y and z axes, ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``,
  in radians unless a name says ``_deg``. The 6-vector ``params`` is ``[roll, pitch, yaw, x, y, z]``.
* Quaternions are scalar first, ``(w, x, y, z)``, Hamilton product, and canonicalised to ``w >= 0``.
  (roma uses ``(x, y, z, w)``; we convert at that boundary only.)
* A unit dual quaternion is ``σ = p + ε q`` with real part ``p`` (the rotation quaternion) and dual part
  ``q = ½ t ⊗ p`` (``t`` as a pure quaternion).
* Arguments are torch tensors (``torch.from_numpy`` for NumPy arrays; :func:`pose_error` takes either).

Regression targets (``encode``), following the paper (Sec. III-A, IV-B): translations are normalised by
the expert's range to [-1, 1]; the rotational part is multiplied by the factor ``f`` (f = 100 in the paper):

* ``"euler"``          (6): ``[f·roll/2, f·pitch/2, f·yaw/2, x/m_t, y/m_t, z/m_t]`` (radians) — half-angles so
  that, for small rotations, the scale equals the quaternion's vector part times f and the three
  representations weigh rotation against translation alike for one f. Not the paper's Euler targets.
* ``"euler_range"``    (6): ``[roll/m_r, pitch/m_r, yaw/m_r, x/m_t, y/m_t, z/m_t]`` with ``m_r`` the expert's
  ``max_rotation_deg``: the paper's "normalized to the range [-1, 1]" (Sec. III-A), without f, which the paper
  applies to the quaternions' ``p`` only (its Fig. 4 compares these three normalisations).
* ``"quaternion"``     (7): ``[f·w, f·x, f·y, f·z, x/m_t, y/m_t, z/m_t]``.
* ``"dual_quaternion"`` (8): ``[f·p, q / (m_t/2)]`` — ``|q| = |t|/2``, so the normalised dual part has the
  norm of the normalised translation ``t/m_t``: about ±1, though not within [-1, 1] per component as each
  translation axis is (a component mixes the axes; up to ±√3 in principle, 1.28 measured over 200k draws
  in ±20° / ±1.5 m).

``decode`` turns any network output into a valid rigid transform (normalised rotation, consistent dual part).
"""

from __future__ import annotations

import math
import numbers

import roma
import torch
from torch import Tensor

REPRESENTATIONS: dict[str, int] = {"euler": 6, "euler_range": 6, "quaternion": 7, "dual_quaternion": 8}

__all__ = [
    "REPRESENTATIONS",
    "check_representation",
    "check_ranges",
    "check_rigid",
    "decode",
    "encode",
    "euler_to_matrix",
    "matrix_to_euler",
    "matrix_to_quaternion",
    "output_dim",
    "params_to_se3",
    "pose_error",
    "quaternion_multiply",
    "quaternion_conjugate",
    "quaternion_to_matrix",
    "rotation_angle",
    "se3_compose",
    "se3_from_Rt",
    "se3_inverse",
    "se3_to_Rt",
    "se3_to_params",
    "dual_quaternion_from_se3",
    "dual_quaternion_to_se3",
]


# ----------------------------------------------------------------------------------------------- checks


def check_representation(representation: str) -> str:
    """Return ``representation`` or raise a ValueError listing the valid names."""
    if representation not in REPRESENTATIONS:
        raise ValueError(
            f"unknown representation {representation!r}; expected one of {sorted(REPRESENTATIONS)}"
        )
    return representation


def check_ranges(max_rotation_deg: float, max_translation_m: float, f: float = 1.0) -> None:
    """Raise a ValueError naming the value that is not a finite positive number."""
    for name, value in (("max_rotation_deg", max_rotation_deg), ("max_translation_m", max_translation_m),
                        ("f", f)):
        # numbers.Real: a NumPy scalar (np.float32(20)) is a number too; a bool is not meant as one
        if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
                and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if max_rotation_deg > 90:
        # Euler angles beyond ±90° are ambiguous (pitch wraps), so the sampled φ would not round-trip.
        raise ValueError(f"max_rotation_deg must be <= 90, got {max_rotation_deg!r}")


def output_dim(representation: str) -> int:
    """Number of network outputs for a representation: euler / euler_range 6, quaternion 7, dual_quaternion 8."""
    return REPRESENTATIONS[check_representation(representation)]


def check_rigid(T: Tensor, name: str = "T", atol: float | None = None) -> Tensor:
    """Raise a ValueError unless every ``...×4×4`` matrix in ``T`` is a rigid transform (R ∈ SO(3))."""
    if not isinstance(T, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(T).__name__}")
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")
    if not torch.isfinite(T).all():
        raise ValueError(f"{name} contains NaN or inf")
    if atol is None:
        atol = 1e-6 if T.dtype == torch.float64 else 1e-4
    bottom = T.new_tensor([0.0, 0.0, 0.0, 1.0])
    if not torch.allclose(T[..., 3, :], bottom.expand_as(T[..., 3, :]), atol=atol):
        raise ValueError(f"{name} is not a rigid transform: last row must be [0, 0, 0, 1]")
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    if not torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=10 * atol):
        raise ValueError(f"{name} is not a rigid transform: its 3×3 block is not orthonormal")
    if (torch.linalg.det(R) <= 0).any():
        raise ValueError(f"{name} is not a rigid transform: its rotation has determinant <= 0 (a reflection)")
    return T


# ------------------------------------------------------------------------------------------------ SE(3)


def se3_from_Rt(R: Tensor, t: Tensor) -> Tensor:
    """Build ``...×4×4`` transforms from rotations ``...×3×3`` and translations ``...×3`` (metres)."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_to_Rt(T: Tensor) -> tuple[Tensor, Tensor]:
    """Split ``...×4×4`` transforms into ``(R ...×3×3, t ...×3)``."""
    return T[..., :3, :3], T[..., :3, 3]


def se3_inverse(T: Tensor) -> Tensor:
    """Closed-form inverse of rigid transforms: ``[Rᵀ, -Rᵀ t]``."""
    R, t = se3_to_Rt(T)
    Rt = R.transpose(-1, -2)
    return se3_from_Rt(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def se3_compose(*Ts: Tensor) -> Tensor:
    """``T1 @ T2 @ ...`` with broadcasting over leading dimensions."""
    if not Ts:
        raise ValueError("se3_compose needs at least one transform")
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


# ------------------------------------------------------------------------------------------- rotations


def euler_to_matrix(rpy: Tensor) -> Tensor:
    """``...×3`` (roll, pitch, yaw) in radians → ``...×3×3``, R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    # roma's lower-case convention is extrinsic: 'xyz' applies x first about fixed axes = Rz·Ry·Rx. roma
    # splits only a plain Tensor into the three angles; under torch.export (a Tensor subclass) it would take
    # the batch as the angle count, so the angles go in as a list.
    return roma.euler_to_rotmat("xyz", list(rpy.unbind(-1)))


def matrix_to_euler(R: Tensor) -> Tensor:
    """Inverse of :func:`euler_to_matrix`; pitch in [-π/2, π/2].

    Roll comes from ``Rz(yaw)ᵀ·R = Ry(pitch)·Rx(roll)``, not from R's last row: near ±90° pitch (gimbal lock)
    yaw is ill-defined, and roll then takes up whatever yaw missed, so the angles always give R back (reading
    both from entries that are rounding noise left R off by 0.26 at exactly 90°). At the lock yaw is 0.
    """
    cos_pitch = torch.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = torch.atan2(-R[..., 2, 0], cos_pitch)  # better conditioned than asin near ±90°
    locked = cos_pitch < 16 * torch.finfo(R.dtype).eps
    yaw = torch.where(locked, torch.zeros_like(pitch), torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    # row 1 of Rz(yaw)ᵀ·R is (0, cos roll, -sin roll)
    roll = torch.atan2(sy * R[..., 0, 2] - cy * R[..., 1, 2], cy * R[..., 1, 1] - sy * R[..., 0, 1])
    return torch.stack((roll, pitch, yaw), dim=-1)


def _canonical(q: Tensor) -> Tensor:
    """Flip quaternions (w, x, y, z) to w >= 0 (q and -q are the same rotation)."""
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """``...×3×3`` → unit quaternion ``...×4`` (w, x, y, z), w >= 0."""
    xyzw = roma.rotmat_to_unitquat(R)
    return _canonical(roma.quat_xyzw_to_wxyz(xyzw))


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion ``...×4`` (w, x, y, z) → ``...×3×3``."""
    return roma.unitquat_to_rotmat(roma.quat_wxyz_to_xyzw(q))


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quaternion_conjugate(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def _pure(t: Tensor) -> Tensor:
    return torch.cat((torch.zeros_like(t[..., :1]), t), dim=-1)


def dual_quaternion_from_se3(T: Tensor) -> tuple[Tensor, Tensor]:
    """Rigid transform → unit dual quaternion ``(p, q)``, ``q = ½ t ⊗ p``, with ``p_w >= 0``."""
    R, t = se3_to_Rt(T)
    p = matrix_to_quaternion(R)
    return p, 0.5 * quaternion_multiply(_pure(t), p)


def dual_quaternion_to_se3(p: Tensor, q: Tensor, eps: float = 1e-12) -> Tensor:
    """Any dual quaternion ``(p, q)`` → the nearest rigid transform.

    ``p`` is normalised and ``q`` divided by the same norm; then ``t = 2 q ⊗ p*``. A unit dual quaternion has
    ``p·q = 0``, but ``q``'s component along ``p`` needs no removing: it reaches only the scalar part of
    ``q ⊗ p*`` (``p ⊗ p* = 1``), which is dropped.
    """
    norm = p.norm(dim=-1, keepdim=True).clamp_min(eps)
    p = p / norm
    q = q / norm
    t = 2.0 * quaternion_multiply(q, quaternion_conjugate(p))[..., 1:]
    return se3_from_Rt(quaternion_to_matrix(p), t)


def params_to_se3(params: Tensor) -> Tensor:
    """``...×6`` [roll, pitch, yaw (rad), x, y, z (m)] → ``...×4×4``."""
    return se3_from_Rt(euler_to_matrix(params[..., :3]), params[..., 3:])


def se3_to_params(T: Tensor) -> Tensor:
    """``...×4×4`` → ``...×6`` [roll, pitch, yaw (rad), x, y, z (m)]."""
    R, t = se3_to_Rt(T)
    return torch.cat((matrix_to_euler(R), t), dim=-1)


# ------------------------------------------------------------------------------------ encode / decode


def encode(
    T: Tensor, representation: str, max_rotation_deg: float, max_translation_m: float, f: float = 100.0
) -> Tensor:
    """Decalibration transforms ``...×4×4`` → regression targets ``...×D`` (see the module docstring).

    ``max_rotation_deg`` / ``max_translation_m`` are the expert's training range; the translational part
    is divided by ``max_translation_m``, the rotational part multiplied by ``f`` (``euler_range``: divided by
    ``max_rotation_deg``, f unused).
    """
    check_representation(representation)
    check_ranges(max_rotation_deg, max_translation_m, f)
    R, t = se3_to_Rt(T)
    t_norm = t / max_translation_m
    if representation == "euler":
        return torch.cat((0.5 * f * matrix_to_euler(R), t_norm), dim=-1)
    if representation == "euler_range":
        return torch.cat((matrix_to_euler(R) / math.radians(max_rotation_deg), t_norm), dim=-1)
    if representation == "quaternion":
        return torch.cat((f * matrix_to_quaternion(R), t_norm), dim=-1)
    p, q = dual_quaternion_from_se3(T)
    return torch.cat((f * p, q / (0.5 * max_translation_m)), dim=-1)


def decode(
    y: Tensor, representation: str, max_rotation_deg: float, max_translation_m: float, f: float = 100.0
) -> Tensor:
    """Network outputs ``...×D`` → valid rigid transforms ``...×4×4``; exact inverse of :func:`encode`."""
    check_representation(representation)
    check_ranges(max_rotation_deg, max_translation_m, f)
    dim = REPRESENTATIONS[representation]
    if y.shape[-1] != dim:
        raise ValueError(f"{representation} expects {dim} values in the last dimension, got {y.shape[-1]}")
    if representation == "euler":
        return params_to_se3(torch.cat((2.0 * y[..., :3] / f, y[..., 3:] * max_translation_m), dim=-1))
    if representation == "euler_range":
        return params_to_se3(torch.cat((y[..., :3] * math.radians(max_rotation_deg), y[..., 3:] * max_translation_m),
                                       dim=-1))
    if representation == "quaternion":
        q = y[..., :4] / f
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return se3_from_Rt(quaternion_to_matrix(q), y[..., 4:] * max_translation_m)
    return dual_quaternion_to_se3(y[..., :4] / f, y[..., 4:] * (0.5 * max_translation_m))


# ----------------------------------------------------------------------------------------------- errors


def rotation_angle(R: Tensor) -> Tensor:
    """Geodesic angle of rotations ``...×3×3`` in radians, stable near 0 and π."""
    q = matrix_to_quaternion(R)
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def pose_error(T_est: Tensor, T_gt: Tensor) -> dict[str, Tensor]:
    """Errors of estimated ``T_cam_velo`` against the ground truth, per item (leading shape kept).

    Computed on the residual ``E = inverse(T_gt) @ T_est`` (a transform in the LiDAR frame, like φ):
    ``roll_deg, pitch_deg, yaw_deg`` (absolute Euler angles of E), ``x_m, y_m, z_m`` (absolute translation of
    E), ``angle_deg`` (geodesic rotation angle) and ``translation_m`` (norm of E's translation).
    """
    # float64 both (an estimate in float32 against a float64 truth was a matmul dtype error), NumPy taken too
    E = se3_inverse(torch.as_tensor(T_gt, dtype=torch.float64)) @ torch.as_tensor(T_est, dtype=torch.float64)
    R, t = se3_to_Rt(E)
    rpy = torch.rad2deg(matrix_to_euler(R)).abs()
    return {
        "roll_deg": rpy[..., 0],
        "pitch_deg": rpy[..., 1],
        "yaw_deg": rpy[..., 2],
        "x_m": t[..., 0].abs(),
        "y_m": t[..., 1].abs(),
        "z_m": t[..., 2].abs(),
        "angle_deg": torch.rad2deg(rotation_angle(R)),
        "translation_m": t.norm(dim=-1),
    }
