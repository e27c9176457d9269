"""The sample schema: one ``.npz`` per depth/image pair (``SAMPLE_FORMAT_VERSION``).

Fields (README.md documents them too):

- ``format_version`` int
- ``image`` (H, W) or (H, W, 3) uint8, RGB
- ``points`` (H, W, 3) float32, camera-frame millimetres, NaN where invalid
- ``depth`` (H, W) float32, millimetres, = ``points[..., 2]``
- ``landmarks`` (68, 2) float32, pixel x, y; NaN where the model defines none
- ``landmarks_visible`` (68,) bool
- ``landmarks_vertices`` (68, 2) float32, optional: the model's landmark vertices projected
  (synthetic samples; ``landmarks`` follow ``[data] landmarks``, which may differ)
- ``landmark_convention`` str, optional: which convention ``landmarks`` follow, ``vertices``
  (their model vertices seen) or ``annotated`` (as people click them); files without it
  predate it (their data set's manifest says, else ``vertices``)
- ``identity`` str
- ``pixels_per_mm`` float
- synthetic samples also: ``depth_complete`` (H, W) float32 (before defects, NaN off
  the face), ``pose`` (7,) (the pose vector then the depth offset), ``alpha`` (k,)
  (mm, the least-squares model coefficients of the true shape), ``vertices`` (n, 3)
  camera-frame millimetres
- ``meta`` JSON string, optional
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from d3dmm.io.fileio import NpzReader, save_npz
from d3dmm.core.landmarks import N_LANDMARKS

SAMPLE_FORMAT_VERSION = 1
# The conventions a sample's landmarks may follow (registration.landmarks says how each is used).
LANDMARK_CONVENTIONS = ("vertices", "annotated")


@dataclass(eq=False)
class Sample:
    """One depth/image pair with landmarks; see the module docstring for units."""

    image: np.ndarray
    points: np.ndarray
    landmarks: np.ndarray
    landmarks_visible: np.ndarray
    identity: str
    pixels_per_mm: float
    depth_complete: np.ndarray | None = None
    pose: np.ndarray | None = None
    alpha: np.ndarray | None = None
    vertices: np.ndarray | None = None
    landmarks_vertices: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    landmark_convention: str | None = None

    @property
    def depth(self):
        """(H, W) float32, millimetres, NaN where invalid."""
        return self.points[..., 2]

    @property
    def valid(self):
        """(H, W) bool: pixels with a depth value."""
        return np.isfinite(self.points[..., 2])

    @property
    def is_synthetic(self):
        return self.vertices is not None

    @property
    def shape(self):
        return self.points.shape[:2]

    def validate(self, where="sample"):
        """Check shapes, dtypes and values; raise ``ValueError`` naming ``where`` and the field."""
        image = np.asarray(self.image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(f"{where}: field 'image' must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}")
        h, w = image.shape[:2]
        pts = np.asarray(self.points)
        if pts.shape != (h, w, 3) or pts.dtype.kind != "f":
            raise ValueError(f"{where}: field 'points' must be float ({h}, {w}, 3), got {pts.dtype} {pts.shape}")
        if np.isinf(pts).any():
            raise ValueError(f"{where}: field 'points' has infinite values (use NaN for invalid pixels)")
        if not np.isfinite(pts[..., 2]).any():
            raise ValueError(f"{where}: field 'depth' has no valid pixel")
        lm = np.asarray(self.landmarks)
        if lm.shape != (N_LANDMARKS, 2) or lm.dtype.kind != "f" or np.isinf(lm).any():
            raise ValueError(f"{where}: field 'landmarks' must be float (68, 2) with NaN for undefined, got {lm.dtype} {lm.shape}")
        if self.landmarks_vertices is not None:
            lv = np.asarray(self.landmarks_vertices)
            if lv.shape != (N_LANDMARKS, 2) or lv.dtype.kind != "f" or np.isinf(lv).any():
                raise ValueError(f"{where}: field 'landmarks_vertices' must be float (68, 2) with NaN for undefined, "
                                 f"got {lv.dtype} {lv.shape}")
        vis = np.asarray(self.landmarks_visible)
        if vis.shape != (N_LANDMARKS,) or vis.dtype != bool:
            raise ValueError(f"{where}: field 'landmarks_visible' must be (68,) bool, got {vis.dtype} {vis.shape}")
        if self.landmark_convention not in (None,) + LANDMARK_CONVENTIONS:
            raise ValueError(f"{where}: field 'landmark_convention' must be one of {', '.join(LANDMARK_CONVENTIONS)}, "
                             f"got {self.landmark_convention!r}")
        if not (np.isfinite(self.pixels_per_mm) and self.pixels_per_mm > 0):
            raise ValueError(f"{where}: field 'pixels_per_mm' must be positive, got {self.pixels_per_mm}")
        if self.depth_complete is not None and np.asarray(self.depth_complete).shape != (h, w):
            raise ValueError(f"{where}: field 'depth_complete' must be ({h}, {w}), got {np.shape(self.depth_complete)}")
        if self.pose is not None:
            pose = np.asarray(self.pose)
            if pose.shape != (7,) or not np.all(np.isfinite(pose)):
                raise ValueError(f"{where}: field 'pose' must be 7 finite values, got {pose.shape}")
        if self.vertices is not None:
            v = np.asarray(self.vertices)
            if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
                raise ValueError(f"{where}: field 'vertices' must be finite (n, 3), got {v.shape}")
        if self.alpha is not None and not np.all(np.isfinite(self.alpha)):
            raise ValueError(f"{where}: field 'alpha' has non-finite values")


def save_sample(sample, path, compress=False):
    """Write ``sample`` to ``path`` atomically."""
    sample.validate(str(path))
    arrays = {
        "format_version": np.array(SAMPLE_FORMAT_VERSION),
        "image": sample.image,
        "points": np.asarray(sample.points, dtype=np.float32),
        "depth": np.ascontiguousarray(sample.points[..., 2], dtype=np.float32),
        "landmarks": np.asarray(sample.landmarks, dtype=np.float32),
        "landmarks_visible": np.asarray(sample.landmarks_visible, dtype=bool),
        "identity": np.array(str(sample.identity)),
        "pixels_per_mm": np.array(float(sample.pixels_per_mm)),
        "meta": np.array(json.dumps(sample.meta, sort_keys=True)),
    }
    if sample.landmark_convention is not None:
        arrays["landmark_convention"] = np.array(sample.landmark_convention)
    for name in ("depth_complete", "pose", "alpha", "vertices", "landmarks_vertices"):
        value = getattr(sample, name)
        if value is not None:
            single = name in ("depth_complete", "landmarks_vertices")
            arrays[name] = np.asarray(value, dtype=np.float32 if single else np.float64)
    save_npz(path, arrays, compress=compress)


def load_image_and_landmarks(path):
    """What training needs of a sample file, without its depth (a tenth of the bytes).

    Returns
    -------
    image : (H, W) or (H, W, 3) uint8
    landmarks : (68, 2) float32, px; NaN where undefined
    identity : str

    Raises
    ------
    ValueError
        Naming the file and field, as :func:`load_sample`.
    """
    r = NpzReader(path, fields=("format_version", "image", "landmarks", "identity"))
    r.version(SAMPLE_FORMAT_VERSION, "sample format", path=path)
    image = r.get("image", kind="u")
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"{path}: field 'image' must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}")
    landmarks = r.get("landmarks", kind="f", shape=(N_LANDMARKS, 2))
    if np.isinf(landmarks).any():
        raise ValueError(f"{path}: field 'landmarks' must be float (68, 2) with NaN for undefined, got infinite values")
    return image, landmarks, str(r.get("identity", kind="U", shape=()))


def load_sample(path):
    """Read and check a sample file.

    Raises
    ------
    ValueError
        Naming the file and field: missing fields, wrong shapes or dtypes, a depth
        that disagrees with ``points``, no valid pixel, an unknown format version.
    """
    r = NpzReader(path)
    r.version(SAMPLE_FORMAT_VERSION, "sample format", path=path)
    image = r.get("image", kind="u")
    points = r.get("points", kind="f", shape=image.shape[:2] + (3,))
    depth = r.get("depth", kind="f", shape=image.shape[:2])
    same = np.isnan(depth) == np.isnan(points[..., 2])
    if not same.all() or not np.allclose(depth[~np.isnan(depth)], points[..., 2][~np.isnan(depth)]):
        raise ValueError(f"{path}: field 'depth' differs from points[..., 2]")
    sample = Sample(
        image=image,
        points=points,
        landmarks=r.get("landmarks", kind="f", shape=(N_LANDMARKS, 2)),
        landmarks_visible=r.get("landmarks_visible", kind="b", shape=(N_LANDMARKS,)),
        identity=str(r.get("identity", kind="U", shape=())),
        pixels_per_mm=float(r.get("pixels_per_mm", kind="fiu", shape=())),
        depth_complete=r.get("depth_complete", kind="f", shape=image.shape[:2], optional=True),
        pose=r.get("pose", kind="f", shape=(7,), finite=True, optional=True),
        alpha=r.get("alpha", kind="f", shape=(None,), finite=True, optional=True),
        vertices=r.get("vertices", kind="f", shape=(None, 3), finite=True, optional=True),
        landmarks_vertices=r.get("landmarks_vertices", kind="f", shape=(N_LANDMARKS, 2), optional=True),
        meta=r.json("meta", optional=True) or {},
    )
    convention = r.get("landmark_convention", kind="U", shape=(), optional=True)
    sample.landmark_convention = None if convention is None else str(convention)
    sample.validate(str(path))
    return sample
