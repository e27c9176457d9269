"""Headless rendering with open3d's ``RaycastingScene``.

One orthographic ray per pixel centre (pixel ``(row i, column j)`` is the image
point ``x = j, y = i``, camera point ``(x / ppm, y / ppm)``) along +z, so the image,
the depth, the 3D points, the triangle ids and the barycentrics are in full pixel
correspondence, as in FRGC's range and colour images.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import numpy as np

from d3dmm._open3d import open3d
from d3dmm.core.mesh import vertex_normals

# Casting from well in front of the surface keeps hits exact; coordinates are
# shifted near zero first because open3d works in float32.
_RAY_MARGIN_MM = 10.0
# A shadow ray starts this far off the surface (float32 hits are good to about 1e-4 mm here).
_SHADOW_LIFT_MM = 0.05
# Threads open3d may use per ray cast; 0 lets it take every core.
_RAYCAST_THREADS = [0]


def set_raycast_threads(n):
    """Limit open3d's ray casting to ``n`` threads (0: all cores); returns the previous value.

    Worker processes that already split the cores between them run faster with 1.
    """
    previous = _RAYCAST_THREADS[0]
    _RAYCAST_THREADS[0] = int(n)
    return previous


@dataclass(frozen=True)
class Light:
    """Ambient plus one directional light: Lambertian, with an optional Blinn-Phong highlight.

    Attributes
    ----------
    direction : (3,) float
        Unit vector from the surface toward the light, camera frame
        (a light beside the camera is ``(0, 0, -1)``).
    ambient, diffuse : float
    specular : float
        Strength of the white highlight, ``specular * max(0, n . h)^shininess`` with ``h``
        halfway between the light and the viewer (0: none, a matte Lambertian surface).
    shininess : float
    """

    direction: tuple = (0.0, 0.0, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    specular: float = 0.0
    shininess: float = 16.0


@dataclass(eq=False)
class Rendering:
    """What one render gives: per-hit values, and full (H, W) arrays in pixel correspondence.

    The renderer computes values for the hit pixels only; the full-frame arrays are
    built on first access.

    Attributes
    ----------
    height, width : int, pixels
    pixels_per_mm : float
    pixels : (p,) int
        Flat indices (``row * width + column``) of the pixels that hit the surface.
    hit_depth : (p,) float, millimetres
    hit_triangles : (p,) int
    hit_barycentrics : (p, 3) float
        Weights of the triangle's three vertices.
    hit_normals : (p, 3) float
        Interpolated unit vertex normals, camera frame, facing the camera.
    hit_colour : (p, 3) float in [0, 1], or None
        Shaded RGB, when shading was asked for.
    """

    height: int
    width: int
    pixels_per_mm: float
    pixels: np.ndarray
    hit_depth: np.ndarray
    hit_triangles: np.ndarray
    hit_barycentrics: np.ndarray
    hit_normals: np.ndarray
    hit_colour: np.ndarray | None = None

    def _full(self, values, fill, dtype=float):
        shape = (self.height * self.width,) + values.shape[1:]
        out = np.full(shape, fill, dtype=dtype)
        out[self.pixels] = values
        return out.reshape((self.height, self.width) + values.shape[1:])

    @functools.cached_property
    def mask(self):
        """(H, W) bool: surface hit."""
        return self._full(np.ones(len(self.pixels), bool), False, bool)

    @functools.cached_property
    def depth(self):
        """(H, W) float, millimetres: camera-frame z, NaN where no surface."""
        return self._full(self.hit_depth, np.nan)

    @functools.cached_property
    def points(self):
        """(H, W, 3) float, millimetres, camera frame: the hit points, NaN where no surface."""
        xyz = np.column_stack([self.pixels % self.width, self.pixels // self.width, np.zeros(len(self.pixels))])
        xyz = xyz / self.pixels_per_mm
        xyz[:, 2] = self.hit_depth
        return self._full(xyz, np.nan)

    @functools.cached_property
    def triangle_ids(self):
        """(H, W) int: hit triangle, -1 where no surface."""
        return self._full(self.hit_triangles, -1, np.int64)

    @functools.cached_property
    def barycentrics(self):
        """(H, W, 3) float: barycentric weights, 0 where no surface."""
        return self._full(self.hit_barycentrics, 0.0)

    @functools.cached_property
    def normals(self):
        """(H, W, 3) float: unit normals facing the camera, 0 where no surface."""
        return self._full(self.hit_normals, 0.0)

    @functools.cached_property
    def image(self):
        """(H, W, 3) float in [0, 1]: the shaded image, 0 where no surface; None without shading."""
        return None if self.hit_colour is None else self._full(self.hit_colour, 0.0)


def interpolate(weights, triangles, values):
    """Barycentric interpolation of per-vertex ``values`` (n, c) over ``triangles`` (p, 3) with ``weights`` (p, 3).

    Written out per corner with ``np.take``: several times faster here than fancy
    indexing or ``einsum`` over (p, 3, c).
    """
    out = np.take(values, triangles[:, 0], axis=0)
    out *= weights[:, 0:1]
    out += np.take(values, triangles[:, 1], axis=0) * weights[:, 1:2]
    out += np.take(values, triangles[:, 2], axis=0) * weights[:, 2:3]
    return out


class MeshRenderer:
    """A triangle mesh in an orthographic camera, ready to cast rays.

    Parameters
    ----------
    vertices : (n, 3) float, millimetres, camera frame
    triangles : (m, 3) int
    """

    def __init__(self, vertices, triangles):
        o3d = open3d()
        self.vertices = np.asarray(vertices, dtype=float)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or not np.all(np.isfinite(self.vertices)):
            raise ValueError(f"vertices: expected finite shape (n, 3), got {self.vertices.shape}")
        self.offset = np.array([*self.vertices[:, :2].mean(axis=0), self.vertices[:, 2].min() - _RAY_MARGIN_MM])
        local = (self.vertices - self.offset).astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(local), o3d.core.Tensor(self.triangles.astype(np.uint32)))
        self._normals = None

    def moved(self, shift_mm):
        """The same mesh moved by ``shift_mm`` (3,) in the camera frame: a renderer sharing this
        one's ray-casting scene and normals (building the scene, about 8 ms for 12k triangles, is
        most of a face-sized render's time)."""
        out = copy.copy(self)
        shift = np.asarray(shift_mm, dtype=float)
        out._normals = self.normals
        out.vertices = self.vertices + shift
        out.offset = self.offset + shift
        return out

    @property
    def normals(self):
        """(n, 3) float: unit vertex normals."""
        if self._normals is None:
            self._normals = vertex_normals(self.vertices, self.triangles)
        return self._normals

    def _cast(self, xy_mm):
        o3d = open3d()
        rays = np.zeros(xy_mm.shape[:-1] + (6,), dtype=np.float32)
        rays[..., 0] = xy_mm[..., 0] - self.offset[0]
        rays[..., 1] = xy_mm[..., 1] - self.offset[1]
        rays[..., 5] = 1.0
        hits = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=_RAYCAST_THREADS[0])
        t = hits["t_hit"].numpy().astype(float)
        ids = hits["primitive_ids"].numpy().astype(np.int64)
        uv = hits["primitive_uvs"].numpy().astype(float)
        hit = np.isfinite(t)
        ids[~hit] = -1
        return t + self.offset[2], hit, ids, uv

    def render(self, height, width, pixels_per_mm, albedo=None, light=None, shade=True, shadows=False):
        """Render an ``height`` x ``width`` image.

        Parameters
        ----------
        height, width : int, pixels
        pixels_per_mm : float
        albedo : (n, 3) float in [0, 1], optional
            Per-vertex RGB; grey when omitted.
        light : Light, optional
        shade : bool
            Compute the shaded image (``False`` leaves ``image`` as None).
        shadows : bool
            Cast shadows: a point the mesh hides from the light gets the ambient term only
            (one shadow ray per hit pixel).

        Returns
        -------
        Rendering
        """
        if height < 1 or width < 1:
            raise ValueError(f"image size: expected positive height and width, got {height}x{width}")
        if not pixels_per_mm > 0:
            raise ValueError(f"pixels_per_mm: expected a positive value, got {pixels_per_mm}")
        # Only pixels inside the mesh's bounding box can be hit: cast those, then
        # compute every attribute for the hit pixels alone.
        lo = np.floor(self.vertices[:, :2].min(axis=0) * pixels_per_mm).astype(int)
        hi = np.ceil(self.vertices[:, :2].max(axis=0) * pixels_per_mm).astype(int)
        c0, r0 = max(lo[0], 0), max(lo[1], 0)
        c1, r1 = min(hi[0], width - 1), min(hi[1], height - 1)
        if c1 < c0 or r1 < r0:
            empty = np.zeros((0, 3))
            return Rendering(height, width, pixels_per_mm, np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64),
                             empty, empty, empty if shade else None)
        rows, cols = self._candidates(r0, r1, c0, c1, pixels_per_mm)
        xy = np.column_stack([cols, rows]) / pixels_per_mm
        t, hit, tri_id, uv = self._cast(xy)
        pixels = (rows * width + cols)[hit]
        w = np.column_stack([1.0 - uv[hit, 0] - uv[hit, 1], uv[hit, 0], uv[hit, 1]])
        tri_id = tri_id[hit]
        tri = np.take(self.triangles, tri_id, axis=0)
        n = interpolate(w, tri, self.normals)
        # A mesh wound the other way still shades correctly: normals face the camera.
        n *= np.where(n[:, 2:3] > 0, -1.0, 1.0)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        colour = None
        if shade:
            base = 0.7 if albedo is None else interpolate(w, tri, np.asarray(albedo, dtype=float))
            light = light or Light()
            direction = np.asarray(light.direction, dtype=float)
            direction = direction / np.linalg.norm(direction)
            lambert = np.clip(n @ direction, 0.0, None)
            if shadows:
                lit = lambert > 0
                lambert[lit] *= ~self._occluded(xy[hit][lit], t[hit][lit], n[lit], direction)
            colour = base * (light.ambient + light.diffuse * lambert)[:, None]
            if light.specular > 0:
                half = direction + np.array([0.0, 0.0, -1.0])  # toward the light plus toward the camera
                half /= max(np.linalg.norm(half), 1e-12)
                colour = colour + (light.specular * np.clip(n @ half, 0.0, None) ** light.shininess
                                   * (lambert > 0))[:, None]
            colour = np.clip(colour, 0.0, 1.0)
        return Rendering(height, width, pixels_per_mm, pixels, t[hit], tri_id, w, n, colour)

    def _occluded(self, xy_mm, depth_mm, normals, direction):
        """Whether the mesh blocks the way from each surface point toward the light, ``(p,) bool``."""
        o3d = open3d()
        rays = np.zeros((len(xy_mm), 6), dtype=np.float32)
        rays[:, 0] = xy_mm[:, 0] - self.offset[0]
        rays[:, 1] = xy_mm[:, 1] - self.offset[1]
        rays[:, 2] = depth_mm - self.offset[2]
        # Leave the surface along its normal first, so a ray does not hit its own triangle.
        rays[:, :3] += (_SHADOW_LIFT_MM * normals).astype(np.float32)
        rays[:, 3:] = direction
        return self.scene.test_occlusions(o3d.core.Tensor(rays), nthreads=_RAYCAST_THREADS[0]).numpy().astype(bool)

    def _candidates(self, r0, r1, c0, c1, pixels_per_mm):
        """Pixels of the box that may see the mesh: inside the convex hull of its projected
        vertices, grown by a pixel against rounding. Casting only these saves a fifth of the rays."""
        import cv2

        px = self.vertices[:, :2] * pixels_per_mm - np.array([c0, r0])
        hull = cv2.convexHull(np.round(px).astype(np.int32))
        mask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)
        cv2.fillConvexPoly(mask, hull, 1)
        mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
        rows, cols = np.nonzero(mask)
        return rows + r0, cols + c0

    def visible(self, tolerance_mm=0.5):
        """Which vertices the camera sees: the first hit along their ray is at them.

        Returns
        -------
        (n,) bool
        """
        depth, hit, _, _ = self._cast(self.vertices[:, :2])
        return hit & (depth >= self.vertices[:, 2] - tolerance_mm) & (self.normals[:, 2] < 0)
