"""Planar rigid-body poses (x, y, heading): composition, relative pose, angle wrapping.

A pose is ``(x [m], y [m], heading [rad])`` with x forward, y left, heading counter-clockwise.
All functions broadcast over leading axes; arrays end in ``3``.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angle wrapped to [-pi, pi) [rad]; the same arithmetic as nuPlan's ``principal_value``."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def compose(base: np.ndarray, relative_pose: np.ndarray) -> np.ndarray:
    """``base ⊕ relative_pose``: a pose given in the frame of ``base``, expressed in base's parent frame."""
    base = np.asarray(base, dtype=np.float64)
    rel = np.asarray(relative_pose, dtype=np.float64)
    cos, sin = np.cos(base[..., 2]), np.sin(base[..., 2])
    x = base[..., 0] + cos * rel[..., 0] - sin * rel[..., 1]
    y = base[..., 1] + sin * rel[..., 0] + cos * rel[..., 1]
    heading = wrap_angle(base[..., 2] + rel[..., 2])
    return np.stack(np.broadcast_arrays(x, y, heading), axis=-1)


def relative(base: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``base⁻¹ ⊕ pose``: ``pose`` expressed in the frame of ``base`` (the inverse of :func:`compose`)."""
    base = np.asarray(base, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    cos, sin = np.cos(base[..., 2]), np.sin(base[..., 2])
    dx = pose[..., 0] - base[..., 0]
    dy = pose[..., 1] - base[..., 1]
    x = cos * dx + sin * dy
    y = -sin * dx + cos * dy
    heading = wrap_angle(pose[..., 2] - base[..., 2])
    return np.stack(np.broadcast_arrays(x, y, heading), axis=-1)


def shift_reference(poses: np.ndarray, offset_x: float) -> np.ndarray:
    """Poses of a body point ``offset_x`` metres ahead (along the heading) of the given reference point.

    ``shift_reference(rear_axle_poses, PACIFICA.rear_axle_to_center)`` gives box-centre poses;
    a negative offset goes back.
    """
    poses = np.asarray(poses, dtype=np.float64)
    shifted = poses.copy()
    shifted[..., 0] += offset_x * np.cos(poses[..., 2])
    shifted[..., 1] += offset_x * np.sin(poses[..., 2])
    return shifted
