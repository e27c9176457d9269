"""Weak-perspective pose.

A model vertex ``v`` (mm, model frame) lands at the image point
``x = f * (R v)[:2] + (tx, ty)`` (px, x right, y down, pixel centres at integers),
with scale ``f`` in px/mm. The regression vector is
``(log f, rotvec_x, rotvec_y, rotvec_z, tx, ty)``. Weak perspective cannot see the
depth offset, so it is kept beside the vector (``depth_offset``, mm) and never
regressed.

Against an orthographic camera of ``pixels_per_mm`` (the synthetic and FRGC
samples), the posed vertex in camera millimetres is
``c = (f / ppm) R v + (tx / ppm, ty / ppm, depth_offset)``: a similarity, so a
fitted shape can be rendered into a sample's camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from d3dmm.core.rotation import euler_to_rotvec, rotvec_to_euler, rotvec_to_matrix

POSE_VECTOR_SIZE = 6


@dataclass(frozen=True)
class WeakPerspectivePose:
    """A weak-perspective pose.

    Attributes
    ----------
    log_scale : float
        Natural log of the scale ``f``, px/mm.
    rotvec : (3,) float
        Rotation vector, radians (model frame to camera frame).
    tx, ty : float
        Image translation, px.
    depth_offset : float
        Camera-frame depth of the model origin, mm. Not part of the regression vector.
    """

    log_scale: float
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tx: float = 0.0
    ty: float = 0.0
    depth_offset: float = 0.0

    def __post_init__(self):
        rotvec = np.asarray(self.rotvec, dtype=float).reshape(-1)
        if rotvec.shape != (3,):
            raise ValueError(f"pose rotvec: expected 3 values, got {rotvec.size}")
        values = [self.log_scale, self.tx, self.ty, self.depth_offset, *rotvec.tolist()]
        # math on seven floats: every fit makes several poses, where numpy's per-call cost shows.
        if not all(map(math.isfinite, values)):
            raise ValueError(f"pose: non-finite value in {values}")
        object.__setattr__(self, "rotvec", rotvec)

    @classmethod
    def from_vector(cls, vector, depth_offset=0.0):
        """Build from the regression vector ``(6,)``, or ``(7,)`` with the depth offset last."""
        vector = np.asarray(vector, dtype=float).reshape(-1)
        if vector.size == POSE_VECTOR_SIZE + 1:
            depth_offset = vector[-1]
            vector = vector[:-1]
        if vector.size != POSE_VECTOR_SIZE:
            raise ValueError(f"pose vector: expected 6 or 7 values, got {vector.size}")
        return cls(float(vector[0]), vector[1:4], float(vector[4]), float(vector[5]), float(depth_offset))

    @classmethod
    def from_euler(cls, scale, yaw, pitch, roll, tx=0.0, ty=0.0, depth_offset=0.0):
        """Build from a scale in px/mm and yaw, pitch, roll in degrees."""
        if not scale > 0:
            raise ValueError(f"pose scale: expected a positive px/mm value, got {scale}")
        return cls(float(np.log(scale)), euler_to_rotvec(yaw, pitch, roll), tx, ty, depth_offset)

    @property
    def vector(self):
        """(6,) float: ``(log f, rotvec, tx, ty)``."""
        return np.concatenate([[self.log_scale], self.rotvec, [self.tx, self.ty]])

    @property
    def full_vector(self):
        """(7,) float: the regression vector followed by the depth offset (mm)."""
        return np.append(self.vector, self.depth_offset)

    @property
    def scale(self):
        """float: ``f``, px/mm."""
        return float(np.exp(self.log_scale))

    @property
    def rotation(self):
        """(3, 3) float: rotation matrix."""
        return rotvec_to_matrix(self.rotvec)

    @property
    def euler(self):
        """(yaw, pitch, roll) in degrees."""
        return rotvec_to_euler(self.rotvec)

    def project(self, vertices):
        """Project model-frame vertices.

        Parameters
        ----------
        vertices : (n, 3) float, millimetres, model frame

        Returns
        -------
        (n, 2) float, pixels (x, y)
        """
        rotated = np.asarray(vertices, dtype=float) @ self.rotation.T
        return self.scale * rotated[:, :2] + np.array([self.tx, self.ty])

    def to_camera(self, vertices, pixels_per_mm):
        """Posed vertices in an orthographic camera's frame.

        Parameters
        ----------
        vertices : (n, 3) float, millimetres, model frame
        pixels_per_mm : float
            The camera's resolution.

        Returns
        -------
        (n, 3) float, millimetres, camera frame
        """
        rotated = np.asarray(vertices, dtype=float) @ self.rotation.T
        out = rotated * (self.scale / pixels_per_mm)
        out += np.array([self.tx / pixels_per_mm, self.ty / pixels_per_mm, self.depth_offset])
        return out
