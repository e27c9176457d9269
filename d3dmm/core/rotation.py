"""Rotations: rotation vectors, matrices and yaw/pitch/roll.

Camera frame: x right, y down, z from the camera into the scene. A model in its
own frame faces the camera when the rotation is the identity (its nose points to
-z). Yaw is the rotation about the camera's y axis, pitch about x, roll about z;
the matrix is ``R = Rz(roll) @ Ry(yaw) @ Rx(pitch)``, right-handed, in degrees.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def rotvec_to_matrix(rotvec):
    """Rotation vector(s) ``(..., 3)`` in radians to matrices ``(..., 3, 3)``."""
    rotvec = np.asarray(rotvec, dtype=float)
    if rotvec.shape == (3,):
        # Rodrigues' formula in scalars: one vector is the fitter's hot path, where scipy's and
        # numpy's per-call overheads dominate.
        x, y, z = rotvec.tolist()
        theta2 = x * x + y * y + z * z
        if theta2 < 1e-16:
            a, b = 1.0, 0.5
        else:
            theta = math.sqrt(theta2)
            a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
        return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                         [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                         [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def matrix_to_rotvec(matrix):
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` in radians."""
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape == (3, 3):
        # One matrix away from 180 degrees: the closed form (the fitter's hot path).
        cos = (np.trace(matrix) - 1.0) / 2.0
        if cos > -0.99:
            theta = float(np.arccos(min(1.0, cos)))
            vee = np.array([matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]])
            factor = 0.5 if theta < 1e-8 else theta / (2.0 * np.sin(theta))
            return factor * vee
    return Rotation.from_matrix(matrix.reshape(-1, 3, 3)).as_rotvec().reshape(matrix.shape[:-2] + (3,))


def euler_to_rotvec(yaw, pitch, roll):
    """Yaw, pitch, roll in degrees to a rotation vector ``(3,)`` in radians."""
    return Rotation.from_euler("ZYX", [roll, yaw, pitch], degrees=True).as_rotvec()


def rotvec_to_euler(rotvec):
    """Rotation vector ``(3,)`` in radians to ``(yaw, pitch, roll)`` in degrees."""
    roll, yaw, pitch = Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_euler("ZYX", degrees=True)
    return float(yaw), float(pitch), float(roll)
