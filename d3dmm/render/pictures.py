"""Pictures of fits to show a person: the photo with the lit, shaded mesh over each face.

The mesh is rendered with the renderer (:mod:`d3dmm.render.renderer`) into the face's own
neighbourhood only (a full-HD photo costs no full-frame arrays per face), lit from above left
with a Blinn-Phong highlight, so the fitted shape is visible, and drawn with a thin outline;
the landmarks are markers sized to the face (its outer-eye-corner distance), not the image.
The pictures draw the face within its outline (:func:`outline_polygon`: the jaw outline at the
fit's own pose, closed above the head), where a landmarker puts the face's edge: not the chin's
underside, the neck or a whole-head model's ears. Mesh files keep every triangle.
"""

from __future__ import annotations

import numpy as np

from d3dmm.render.renderer import Light, MeshRenderer

# From above left, a little highlight: the nose, cheeks and chin read as a shape.
MESH_LIGHT = Light(direction=(-0.35, -0.45, -0.82), ambient=0.3, diffuse=0.7, specular=0.25, shininess=24.0)
MESH_RGB = np.array([0.93, 0.87, 0.80])  # a warm light grey
MESH_OPACITY = 0.85
OUTLINE_RGB = (255, 255, 255)
MARKER_RGB = (40, 230, 40)
# The neighbourhood a per-face picture shows, as a share of the face's size on each side.
FACE_MARGIN = 0.3
# The pictures' sizes: a face's at most this tall, the whole photo's longer side at most this
# (rendering and PNG writing cost by the pixel; the coordinates in the files stay the image's).
FACE_PICTURE_PX = 256
FACES_PICTURE_PX = 1280


def uint8_rgb(image):
    """``image`` (H, W) or (H, W, 3), uint8 or float in [0, 1], as a new (H, W, 3) uint8 RGB array."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.rint(np.clip(image, 0, 1) * 255).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., :3]).copy()


def face_size(result):
    """The face's size in px: its outer-eye-corner distance, else a third of the mesh's width."""
    lm = result.landmarks
    iod = np.linalg.norm(lm[36] - lm[45]) if np.isfinite(lm[[36, 45]]).all() else np.nan
    return float(iod) if np.isfinite(iod) and iod > 0 else float(np.ptp(result.vertices[:, 0])) / 3


def face_region(result, shape, margin=FACE_MARGIN):
    """The face's neighbourhood ``(x0, y0, x1, y1)`` int px in an image of ``shape`` (H, W): the
    mesh's footprint and the landmarks' box, grown by ``margin`` of its size on each side, on the image."""
    xy = result.vertices[:, :2]
    lm = result.initial_landmarks[np.isfinite(result.initial_landmarks).all(axis=1)]
    pts = np.vstack([xy, lm]) if len(lm) else xy
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    grow = margin * (hi - lo)
    h, w = shape[:2]
    x0, y0 = (int(np.clip(np.floor(v), 0, m - 1)) for v, m in zip(lo - grow, (w, h)))
    x1, y1 = (int(np.clip(np.ceil(v), 1, m)) for v, m in zip(hi + grow, (w, h)))
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


def render_in(result, region, zoom=1.0):
    """The fitted mesh rendered, lit, into ``region`` (x0, y0, x1, y1) px of its image, magnified
    by ``zoom``: a :class:`~d3dmm.render.renderer.Rendering` of ``round(zoom * size)`` (its pixel
    (i, j) is image point (x0 + j / zoom, y0 + i / zoom))."""
    x0, y0, x1, y1 = region
    scale = result.pose.scale
    # Image pixels to the renderer's mm at the pose's own px per mm, shifted to the region.
    renderer = result.renderer.moved([-x0 / scale, -y0 / scale, 0.0])  # the fit's own scene
    albedo = np.broadcast_to(MESH_RGB, (len(result.vertices), 3))
    h, w = max(1, round(zoom * (y1 - y0))), max(1, round(zoom * (x1 - x0)))
    return renderer.render(h, w, scale * zoom, albedo=albedo, light=MESH_LIGHT)


def outline_polygon(model, shape, rotation, xy, up):
    """The face's outline as a closed polygon in picture coordinates, or None for a model
    without the whole jaw contour.

    The jaw points (0-16) where the shape's outline lies under ``rotation`` (the contour
    candidates' pick, :func:`d3dmm.core.contour.outline_vertices`; the chin its vertex), then
    up past the top of the head from the last and the first.

    Parameters
    ----------
    model : MorphableModel
    shape : (n, 3) float, mm, model frame
    rotation : (3, 3) float
    xy : (n, 2) float
        The vertices' picture coordinates, px.
    up : (2,) float
        The picture direction of the model's up (-y).

    Returns
    -------
    (19, 2) float or None
    """
    from d3dmm.core.contour import contour_candidates, outline_vertices
    from d3dmm.core.landmarks import JAW

    ids = np.asarray(model.landmark_ids)[list(JAW)]
    if np.any(ids < 0):
        return None
    picks = outline_vertices(contour_candidates(model), shape, rotation)
    jaw = xy[[picks.get(i, int(v)) for i, v in zip(JAW, ids)]]
    up = np.asarray(up, dtype=float)
    norm = np.linalg.norm(up)
    up = up / norm if norm > 1e-6 else np.array([0.0, -1.0])
    reach = 2.0 * float(np.ptp(xy, axis=0).max())
    return np.vstack([jaw, jaw[-1] + reach * up, jaw[0] + reach * up])


def _inside(polygon, height, width):
    """(height, width) bool: the pixels whose centres ``polygon`` (k, 2) px covers (all where None)."""
    import cv2

    mask = np.zeros((height, width), np.uint8)
    if polygon is None:
        mask[:] = 1
        return mask.astype(bool)
    cv2.fillPoly(mask, [np.rint(polygon * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return mask.astype(bool)


def footprint(result, region, zoom=1.0):
    """(h, w) bool: the pixels of ``region`` (x0, y0, x1, y1), magnified by ``zoom``, where the
    pictures draw the fitted mesh (:func:`render_in`'s hits within :func:`outline_polygon`)."""
    view = render_in(result, region, zoom)
    return view.mask & _fit_outline(result, region, zoom, view.height, view.width)


def _fit_outline(result, region, zoom, height, width):
    xy = (result.vertices[:, :2] - np.asarray(region[:2], dtype=float)) * zoom
    rotation = result.pose.rotation
    polygon = outline_polygon(result.model, result.shape, rotation, xy, -rotation[:2, 1])
    return _inside(polygon, height, width)


def draw_fit(picture, result, region, zoom=1.0, at=(0, 0), opacity=MESH_OPACITY):
    """Draw one fit onto ``picture`` (H, W, 3) uint8 in place: the shaded mesh, its outline and the
    fitted landmarks. The mesh is rendered in ``region`` (x0, y0, x1, y1) of the image, magnified by
    ``zoom``; the picture pixel ``at`` (column, row) shows image point (x0, y0). Returns ``picture``."""
    import cv2

    x0, y0, x1, y1 = region
    view = render_in(result, region, zoom)
    origin = np.array([x0, y0], dtype=float)
    h, w = picture.shape[:2]
    shown = _fit_outline(result, region, zoom, view.height, view.width).reshape(-1)[view.pixels]
    rows, cols = np.divmod(view.pixels[shown], view.width)
    rows, cols = rows + at[1], cols + at[0]
    ok = (rows < h) & (cols < w)
    rows, cols = rows[ok], cols[ok]
    under = picture[rows, cols].astype(float)
    mesh = 255.0 * np.asarray(view.hit_colour)[shown][ok]
    picture[rows, cols] = np.clip((1 - opacity) * under + opacity * mesh, 0, 255).astype(np.uint8)
    size = face_size(result) * zoom
    mask = np.zeros((view.height, view.width), np.uint8)
    mask.reshape(-1)[view.pixels[shown]] = 255
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(picture, contours, -1, OUTLINE_RGB, max(1, round(size / 70)), cv2.LINE_AA,
                     offset=(int(at[0]), int(at[1])))
    radius = max(1, round(size / 45))
    for x, y in (result.landmarks - origin) * zoom + np.asarray(at, dtype=float):
        if np.isfinite(x):
            cv2.circle(picture, (int(round(x)), int(round(y))), radius, MARKER_RGB, -1, cv2.LINE_AA)
    return picture


def zoomed(image, region, zoom):
    """``region`` (x0, y0, x1, y1) of ``image`` as uint8 RGB, resized by ``zoom`` to the size :func:`render_in` gives."""
    import cv2

    x0, y0, x1, y1 = region
    crop = uint8_rgb(np.asarray(image)[y0:y1, x0:x1])
    size = (max(1, round(zoom * (x1 - x0))), max(1, round(zoom * (y1 - y0))))
    if size == (x1 - x0, y1 - y0):
        return crop
    return cv2.resize(crop, size, interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR)


def face_picture(image, result, frontal=True, height=FACE_PICTURE_PX):
    """One face's picture: its neighbourhood of the photo with the fit drawn over it, at most
    ``height`` px tall, and on the right the fitted shape rendered frontally at the same height.

    Returns
    -------
    picture : (h, w [+ h], 3) uint8 RGB
    region : (x0, y0, x1, y1) int
        Where the picture's photo part lies in the image, px.
    """
    region = face_region(result, np.shape(image))
    x0, y0, x1, y1 = region
    zoom = min(1.0, height / (y1 - y0))
    picture = draw_fit(zoomed(image, region, zoom), result, region, zoom)
    if frontal:
        picture = np.concatenate([picture, frontal_view(result, picture.shape[0])], axis=1)
    return picture, region


def faces_picture(image, results, labels=None, max_side=FACES_PICTURE_PX):
    """The whole photo, its longer side at most ``max_side`` px (None: as it is), with every fit drawn and numbered
    (``labels``, default 0, 1, ... in order, as the ``STEM_faceK`` files): (h, w, 3) uint8 RGB."""
    import cv2

    h, w = np.shape(image)[:2]
    zoom = 1.0 if max_side is None else min(1.0, max_side / max(h, w))
    picture = zoomed(image, (0, 0, w, h), zoom)
    labels = [str(k) for k in range(len(results))] if labels is None else [str(v) for v in labels]
    for result in results:
        x0, y0, x1, y1 = face_region(result, (h, w), margin=0.02)
        # Rendered from the picture pixel nearest the region's corner, so the two grids agree.
        px0, py0 = int(x0 * zoom), int(y0 * zoom)
        draw_fit(picture, result, (px0 / zoom, py0 / zoom, x1, y1), zoom, at=(px0, py0))
    if len(results) > 1:
        for result, label in zip(results, labels):
            x0, y0, _, _ = face_region(result, (h, w), margin=0.0)
            font = max(0.45, face_size(result) * zoom / 50)
            thick = max(1, round(font * 2))
            org = (int(x0 * zoom), max(int(y0 * zoom) - thick, int(22 * font)))
            cv2.putText(picture, label, org, cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.putText(picture, label, org, cv2.FONT_HERSHEY_SIMPLEX, font, (255, 220, 0), thick, cv2.LINE_AA)
    return picture


def frontal_view(result, size):
    """The fitted shape, frontal and lit, in a ``size`` px square on white: (size, size, 3) uint8."""
    shape = result.shape
    ppm = 0.8 * size / max(np.ptp(shape[:, 1]), np.ptp(shape[:, 0]), 1e-6)
    centre = (shape.max(axis=0) + shape.min(axis=0)) / 2
    front = shape - centre + [size / 2 / ppm, size / 2 / ppm, 1000.0]
    albedo = np.broadcast_to(MESH_RGB, (len(front), 3))
    view = MeshRenderer(front, result.triangles).render(size, size, ppm, albedo=albedo, light=MESH_LIGHT)
    polygon = outline_polygon(result.model, shape, np.eye(3), front[:, :2] * ppm, (0.0, -1.0))
    shown = _inside(polygon, size, size).reshape(-1)[view.pixels]
    panel = np.full((size * size, 3), 255, np.uint8)
    panel[view.pixels[shown]] = np.rint(255 * np.asarray(view.hit_colour)[shown]).astype(np.uint8)
    return panel.reshape(size, size, 3)
