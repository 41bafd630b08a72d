"""float64 oracles of rotations and poses for the tests, written out here, independent of regnet_pl.geometry."""

from __future__ import annotations

import numpy as np


def rotation(rpy_deg: np.ndarray) -> np.ndarray:
    """Rz(yaw)·Ry(pitch)·Rx(roll) of (roll, pitch, yaw) in degrees."""
    r, p, y = np.radians(rpy_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def transform(params: np.ndarray) -> np.ndarray:
    """4×4 from (roll, pitch, yaw °, x, y, z m)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation(params[:3]), params[3:]
    return T


def pose_params(T: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw °, x, y, z m) of a 4×4, the inverse of :func:`transform` (|pitch| < 90°)."""
    R = T[:3, :3]
    rpy = [np.arctan2(R[2, 1], R[2, 2]), np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])), np.arctan2(R[1, 0], R[0, 0])]
    return np.concatenate([np.degrees(rpy), T[:3, 3]])
