"""The regions a model gets when its files do not give them: the scan-visible face and the
facial component.

The scan-visible face is what a frontal depth scan of the mean shape sees of the face:
the vertices whose normal faces the camera (the model frame's -z) and whose (x, y) lies
within the convex hull of the defined landmarks, widened by ``FACE_MARGIN`` times the
outer-eye-corner distance (0.4 of it: about 38 mm on the built-in model, which takes in
the forehead and, for a model without the jaw contour, most of the chin). Scoring, the
rigid alignment and the registration summary use the model's ``face`` region, which is
narrowed to this part whenever more than ``FACE_OUTSIDE_TOLERANCE`` of it lies outside:
a whole-head model's sides and back, which no frontal scan sees, would otherwise steer
the rigid alignment and hide the targets' error.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from d3dmm.core.landmarks import LEFT_EYE, MOUTH, NOSE_TIP, OUTER_EYE_CORNERS, RIGHT_EYE

FACIAL_COMPONENT_RADIUS_MM = 25.0
FACE_MARGIN = 0.4
# A given face region this much outside the scan-visible part is narrowed to it (the
# built-in model's whole mesh lies inside).
FACE_OUTSIDE_TOLERANCE = 0.01


def scan_visible_face(mean, triangles, landmark_ids, margin=FACE_MARGIN):
    """Vertices a frontal scan of the mean shape sees within the widened landmark hull.

    Parameters
    ----------
    mean : (n, 3) float, mm, model frame
    triangles : (m, 3) int
    landmark_ids : (68,) int, -1 where undefined
    margin : float
        Widening of the hull, in outer-eye-corner distances (where the model lacks an
        eye corner, 0.7 times the landmarks' width stands in for that distance).

    Returns
    -------
    (n,) bool
    """
    from d3dmm.core.mesh import vertex_normals

    mean = np.asarray(mean, dtype=float)
    front = vertex_normals(mean, triangles)[:, 2] < 0
    ids = np.asarray(landmark_ids)
    points = mean[ids[ids >= 0], :2]
    corners = ids[list(OUTER_EYE_CORNERS)]
    if np.all(corners >= 0):
        scale = float(np.linalg.norm(mean[corners[0], :2] - mean[corners[1], :2]))
    else:
        scale = 0.7 * float(np.ptp(points[:, 0]))
    return front & (_distance_outside_hull(mean[:, :2], points) <= margin * scale)


def _distance_outside_hull(queries, points):
    """(q,) float: each query's distance to the convex hull of ``points`` (0 inside)."""
    try:
        hull = ConvexHull(points)
    except QhullError:  # collinear landmarks: the distance to their segment
        order = np.argsort(points @ (points[-1] - points[0]))
        corners = points[order[[0, -1]]]
        inside = np.zeros(len(queries), dtype=bool)
    else:
        corners = points[hull.vertices]
        inside = (queries @ hull.equations[:, :2].T + hull.equations[:, 2] <= 0).all(axis=1)
    distance = np.full(len(queries), np.inf)
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        ab = b - a
        t = np.clip((queries - a) @ ab / max(ab @ ab, 1e-12), 0, 1)
        distance = np.minimum(distance, np.linalg.norm(queries - (a + t[:, None] * ab), axis=1))
    distance[inside] = 0.0
    return distance


def narrowed_face(face, visible):
    """``face`` as scoring uses it: ``face & visible`` when more than the tolerance of it is
    outside ``visible``, else ``face`` unchanged (both (n,) bool)."""
    outside = np.count_nonzero(face & ~visible)
    if outside <= FACE_OUTSIDE_TOLERANCE * max(np.count_nonzero(face), 1):
        return face
    return face & visible


def default_facial_component(mean, landmark_ids, radius_mm=FACIAL_COMPONENT_RADIUS_MM):
    """Vertices within ``radius_mm`` of an eye centre, the nose tip or the mouth centre.

    Centres missing from the model's landmarks are skipped.

    Returns
    -------
    (n,) bool
    """
    landmark_ids = np.asarray(landmark_ids)
    centres = []
    for group in (RIGHT_EYE, LEFT_EYE, (NOSE_TIP,), MOUTH):
        ids = landmark_ids[list(group)]
        ids = ids[ids >= 0]
        if ids.size:
            centres.append(mean[ids].mean(axis=0))
    return vertices_near(mean, centres, radius_mm)


def vertices_near(points, centres, radius_mm):
    """(n,) bool: which of ``points`` (n, 3) lie within ``radius_mm`` of any of ``centres`` (c, 3)."""
    centres = np.asarray(centres, dtype=float).reshape(-1, 3)
    mask = np.zeros(len(points), dtype=bool)
    if len(centres):
        for hit in cKDTree(points).query_ball_point(centres, radius_mm):
            mask[hit] = True
    return mask
