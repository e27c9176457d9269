"""Rotations: rotation vectors, matrices and yaw/pitch/roll.

Camera frame: x right, y down, z from the camera into the scene. A model in its
own frame faces the camera when the rotation is the identity (its nose points to
-z). Yaw is the rotation about the camera's y axis, pitch about x, roll about z;
the matrix is ``R = Rz(roll) @ Ry(yaw) @ Rx(pitch)``, right-handed, in degrees.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotvec_to_matrix(rotvec):
    """Rotation vector(s) ``(..., 3)`` in radians to matrices ``(..., 3, 3)``."""
    rotvec = np.asarray(rotvec, dtype=float)
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def matrix_to_rotvec(matrix):
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` in radians."""
    matrix = np.asarray(matrix, dtype=float)
    return Rotation.from_matrix(matrix.reshape(-1, 3, 3)).as_rotvec().reshape(matrix.shape[:-2] + (3,))


def euler_to_rotvec(yaw, pitch, roll):
    """Yaw, pitch, roll in degrees to a rotation vector ``(3,)`` in radians."""
    return Rotation.from_euler("ZYX", [roll, yaw, pitch], degrees=True).as_rotvec()


def rotvec_to_euler(rotvec):
    """Rotation vector ``(3,)`` in radians to ``(yaw, pitch, roll)`` in degrees."""
    roll, yaw, pitch = Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_euler("ZYX", degrees=True)
    return float(yaw), float(pitch), float(roll)
