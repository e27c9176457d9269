"""A depth scan as a point set: closest points, normals, borders, and rejection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Matching:
    """Correspondence rejection thresholds.

    Attributes
    ----------
    max_distance_mm : float
        A match farther than this is rejected.
    max_normal_angle_deg : float
        A match whose scan normal and template normal differ more is rejected.
    reject_border : bool
        Reject matches on the scan's border (next to a hole or the outline): there the
        closest point is where the surface ends, not the vertex's counterpart.
    point_to_plane : bool
        Move a match along the scan normal to the foot of the vertex on the tangent
        plane: the vertex is pulled onto the surface without sliding along it, which
        keeps the correspondence the start had.
    """

    max_distance_mm: float = 10.0
    max_normal_angle_deg: float = 45.0
    reject_border: bool = True
    point_to_plane: bool = True


class Scan:
    """The valid points of a range image with their normals and border flags.

    Parameters
    ----------
    points : (H, W, 3) float, millimetres, camera frame; NaN where invalid
    border_px : int
        Valid pixels within this many pixels of an invalid one count as border.
    """

    def __init__(self, points, border_px=2):
        points = np.asarray(points, dtype=float)
        valid = np.isfinite(points).all(axis=-1)
        if not valid.any():
            raise ValueError("scan: no valid pixel")
        self.valid = valid
        self.points = points[valid]
        normals = _grid_normals(points)
        self.normals = normals[valid]
        inner = ndimage.binary_erosion(valid, iterations=border_px, border_value=0)
        no_normal = ~np.isfinite(self.normals).all(axis=1)
        self.border = ~inner[valid] | no_normal
        self.normals[no_normal] = 0.0
        self.tree = cKDTree(self.points)

    def match(self, vertices, normals, matching=Matching()):
        """Closest scan points of template vertices, with rejection.

        Parameters
        ----------
        vertices : (n, 3) float, mm
        normals : (n, 3) float
            Unit template normals, facing the camera.
        matching : Matching

        Returns
        -------
        targets : (n, 3) float, mm
        accepted : (n,) bool
        distance : (n,) float, mm
        """
        targets, accepted, distance, _ = self.match_with_normals(vertices, normals, matching)
        return targets, accepted, distance

    def match_with_normals(self, vertices, normals, matching=Matching()):
        """:meth:`match`, and the scan normals ``(n, 3)`` at the matches."""
        distance, index = self.tree.query(vertices, distance_upper_bound=matching.max_distance_mm)
        found = np.isfinite(distance)
        index = np.where(found, index, 0)
        targets = self.points[index]
        scan_normals = self.normals[index]
        if matching.point_to_plane:
            offset = np.sum((targets - vertices) * scan_normals, axis=1)
            targets = vertices + offset[:, None] * scan_normals
        cos = np.sum(scan_normals * normals, axis=1)
        accepted = found & (cos >= np.cos(np.deg2rad(matching.max_normal_angle_deg)))
        if matching.reject_border:
            accepted &= ~self.border[index]
        return targets, accepted, np.where(found, distance, np.inf), scan_normals


def _grid_normals(points):
    """Normals of a range image from central differences, facing the camera; NaN where undefined."""
    dx = np.full_like(points, np.nan)
    dy = np.full_like(points, np.nan)
    dx[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dy[1:-1] = points[2:] - points[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    return np.where(n[..., 2:3] > 0, -n, n)
