"""The piecewise affine warp of an AAM: a triangulated mesh moved vertex by vertex.

A point of the reference mesh (the mean shape) lies in one of its triangles with barycentric
coordinates ``b``; the warp takes it to ``sum_k b_k v_k`` of the moved triangle's vertices
``v``. For the reference frame's pixels the triangle and ``b`` are found once
(:meth:`PiecewiseAffine.locate`, vectorised over points and triangles), so warping them to
any shape is one sparse product (:meth:`PiecewiseAffine.weights`), and sampling an image
there is a vectorised bilinear gather (:func:`sample_bilinear`). ``tests/test_aam.py`` checks
both against scikit-image's ``PiecewiseAffineTransform`` and ``warp``.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

# A point this far outside a triangle (in barycentric units) still counts as inside it: the
# pixels on a shared edge belong to one of the two triangles, whatever rounding says.
INSIDE_TOLERANCE = 1e-9


def triangulate(points, min_area_fraction=1e-3):
    """A Delaunay triangulation of ``points`` (n, 2), without the slivers of nearly collinear
    points on its hull (area under ``min_area_fraction`` of the median triangle's).

    Returns
    -------
    (t, 3) int, counter-clockwise in the image's (x right, y down) sense of the points given
    """
    from scipy.spatial import Delaunay

    points = np.asarray(points, dtype=float)
    tri = Delaunay(points).simplices.astype(np.int64)
    area = _signed_area(points, tri)
    keep = np.abs(area) >= min_area_fraction * np.median(np.abs(area))
    tri, area = tri[keep], area[keep]
    flip = area < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def _signed_area(points, tri):
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


class PiecewiseAffine:
    """The piecewise affine warp of a triangulated reference mesh.

    Parameters
    ----------
    points : (n, 2) float
        The reference mesh's vertices.
    triangles : (t, 3) int
        Vertex ids; every triangle must have an area.
    """

    def __init__(self, points, triangles):
        self.points = np.asarray(points, dtype=float)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        if self.points.ndim != 2 or self.points.shape[1] != 2:
            raise ValueError(f"piecewise affine: points must be (n, 2), got {self.points.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3 or len(self.triangles) == 0:
            raise ValueError(f"piecewise affine: triangles must be (t, 3), got {self.triangles.shape}")
        if self.triangles.min() < 0 or self.triangles.max() >= len(self.points):
            raise ValueError(f"piecewise affine: triangle vertex ids outside 0..{len(self.points) - 1}")
        a = self.points[self.triangles[:, 0]]
        edges = np.stack([self.points[self.triangles[:, 1]] - a, self.points[self.triangles[:, 2]] - a], axis=2)
        det = np.linalg.det(edges)
        if np.any(np.abs(det) < 1e-12):
            raise ValueError("piecewise affine: a triangle without area")
        # Per triangle, (u, v) of a point x: inverse(edges) (x - a); b = (1 - u - v, u, v).
        self.inverse = np.linalg.inv(edges)

    def barycentric(self, points, which):
        """(q, 3) barycentric coordinates of ``points`` (q, 2) in the triangles ``which`` (q,)."""
        d = np.asarray(points, dtype=float) - self.points[self.triangles[which, 0]]
        uv = np.einsum("qab,qb->qa", self.inverse[which], d)
        return np.column_stack([1.0 - uv.sum(axis=1), uv])

    def locate(self, points, chunk=4096):
        """The triangle holding each point and its barycentric coordinates there.

        Parameters
        ----------
        points : (q, 2) float

        Returns
        -------
        which : (q,) int
            The first triangle holding the point; -1 for a point outside the mesh.
        bary : (q, 3) float
            Its barycentric coordinates (0 for a point outside).
        """
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        which = np.full(len(points), -1, dtype=np.int64)
        a = self.points[self.triangles[:, 0]]
        inv = self.inverse
        for start in range(0, len(points), chunk):
            dx = points[start : start + chunk, 0, None] - a[:, 0]  # (c, t)
            dy = points[start : start + chunk, 1, None] - a[:, 1]
            u = inv[:, 0, 0] * dx + inv[:, 0, 1] * dy
            v = inv[:, 1, 0] * dx + inv[:, 1, 1] * dy
            inside = (u >= -INSIDE_TOLERANCE) & (v >= -INSIDE_TOLERANCE) & (u + v <= 1 + INSIDE_TOLERANCE)
            found = inside.any(axis=1)
            which[start : start + chunk][found] = inside[found].argmax(axis=1)
        bary = np.zeros((len(points), 3))
        hit = which >= 0
        bary[hit] = self.barycentric(points[hit], which[hit])
        return which, bary

    def weights(self, which, bary):
        """The sparse ``(q, n)`` matrix taking the mesh's vertices to the located points
        (each row holds the point's three barycentric coordinates at its triangle's vertices)."""
        q = len(which)
        if np.any(which < 0):
            raise ValueError("piecewise affine: a point outside the mesh has no weights")
        rows = np.repeat(np.arange(q), 3)
        return sparse.csr_matrix((bary.reshape(-1), (rows, self.triangles[which].reshape(-1))),
                                 shape=(q, len(self.points)))

    def transform(self, points, target):
        """``points`` (q, 2) of the reference mesh taken to the mesh moved onto ``target`` (n, 2);
        NaN for points outside the mesh."""
        which, bary = self.locate(points)
        target = np.asarray(target, dtype=float)
        out = np.einsum("qk,qkc->qc", bary, target[self.triangles[np.maximum(which, 0)]])
        out[which < 0] = np.nan
        return out


def sample_bilinear(image, points):
    """Bilinear samples of ``image`` at ``points``, the border replicated beyond the image.

    Parameters
    ----------
    image : (H, W) or (C, H, W) float
        Pixel (row i, column j) is the point (j, i).
    points : (q, 2) float
        x, y.

    Returns
    -------
    (q,) or (C, q) float64
    """
    image = np.asarray(image)
    height, width = image.shape[-2:]
    flat = image.reshape(-1, height * width)
    x = np.clip(points[:, 0], 0.0, width - 1.0)
    y = np.clip(points[:, 1], 0.0, height - 1.0)
    x0 = np.minimum(x.astype(np.intp), max(width - 2, 0))
    y0 = np.minimum(y.astype(np.intp), max(height - 2, 0))
    fx, fy = x - x0, y - y0
    i = y0 * width + x0
    dx, dy = (1 if width > 1 else 0), (width if height > 1 else 0)
    corners = np.take(flat, np.stack([i, i + dx, i + dy, i + dy + dx]), axis=1)  # (C, 4, q): one gather
    top = corners[:, 0] + (corners[:, 1] - corners[:, 0]) * fx
    bottom = corners[:, 2] + (corners[:, 3] - corners[:, 2]) * fx
    out = top + (bottom - top) * fy
    return out[0] if image.ndim == 2 else out
