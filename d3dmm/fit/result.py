"""One image's fit, as data: what every fitting method returns.

A :class:`FitResult` holds arrays and the model it refers to, no closures, so it can be
compared, sent to a worker (pickle, for processes only) and written to files with
:meth:`FitResult.save` (the files ``d3dmm fit`` writes; never pickled) and read back
with :meth:`FitResult.load`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from d3dmm.core.landmarks import N_LANDMARKS, check_landmarks
from d3dmm.core.pose import WeakPerspectivePose


# What FitResult.save (and d3dmm fit --outputs) can write, by name, and what it writes unasked.
OUTPUTS = ("overlay", "mesh", "pts", "json", "depth", "npy")
DEFAULT_OUTPUTS = ("overlay", "mesh", "pts", "json")
JAW_CONVENTIONS = ("vertices", "outline")


@dataclass(eq=False)
class FitResult:
    """One image's fit.

    Attributes
    ----------
    alpha : (k,) float, mm
        Shape coefficients, all the model's (those a method does not fit are 0).
    pose : WeakPerspectivePose
        Image pixels; ``pose.euler`` gives yaw, pitch, roll in degrees.
    model : MorphableModel
        The model ``alpha`` refers to.
    initial_landmarks : (68, 2) float, px
        The landmarks the fit started from (NaN where unknown).
    history_alpha : (T, k) float, mm, optional
        The estimate before a method's first iteration (stage) and after each one.
    history_pose : (T, 7) float, optional
        The same estimates' poses (``WeakPerspectivePose.full_vector``).
    method : str
        The fitting method's name.
    jaw : {"vertices", "outline"}
        Where :attr:`landmarks` puts the jaw points: on their model vertices, or on the fitted
        face's visible outline at its pose, as people annotate them and as a contour-aware fit
        matched them (:func:`d3dmm.core.contour.outline_vertices`; a fitter whose start is
        ``landmark_contour_fit`` gives ``"outline"``).
    """

    alpha: np.ndarray
    pose: WeakPerspectivePose
    model: object
    initial_landmarks: np.ndarray
    history_alpha: np.ndarray | None = None
    history_pose: np.ndarray | None = None
    method: str = ""
    jaw: str = "vertices"

    def __post_init__(self):
        self._renderings = {}
        if self.jaw not in JAW_CONVENTIONS:
            raise ValueError(f"fit result jaw: expected one of {', '.join(JAW_CONVENTIONS)}, got {self.jaw!r}")
        alpha = np.zeros(self.model.n_components)
        given = np.asarray(self.alpha, dtype=float).reshape(-1)
        if given.size > alpha.size:
            raise ValueError(f"fit result alpha: {given.size} coefficients, the model has {alpha.size}")
        alpha[: given.size] = given
        self.alpha = alpha
        self.initial_landmarks = check_landmarks(self.initial_landmarks, "fit result initial_landmarks")
        if (self.history_alpha is None) != (self.history_pose is None):
            raise ValueError("fit result: history_alpha and history_pose go together")
        if self.history_alpha is not None:
            self.history_alpha = np.asarray(self.history_alpha, dtype=float)
            self.history_pose = np.asarray(self.history_pose, dtype=float)
            if self.history_alpha.shape[1:] != alpha.shape or self.history_pose.shape != (len(self.history_alpha), 7):
                raise ValueError(f"fit result history: expected (T, {alpha.size}) and (T, 7), got "
                                 f"{self.history_alpha.shape} and {self.history_pose.shape}")

    # -- derived ---------------------------------------------------------------
    @cached_property
    def landmarks(self):
        """(68, 2) float, px: the model's landmarks projected (NaN where it defines none), the jaw's
        on the outline with ``jaw = "outline"``."""
        sub = self.model.landmark_submodel()
        out = np.full((N_LANDMARKS, 2), np.nan)
        out[sub.indices] = self.pose.project(sub.shape(self.alpha))
        if self.jaw == "outline":
            from d3dmm.core.contour import contour_candidates, outline_vertices

            outline = outline_vertices(contour_candidates(self.model), self.shape, self.pose.rotation)
            ids = list(outline)
            out[ids] = self.vertices[[outline[i] for i in ids], :2]
        return out

    @cached_property
    def shape(self):
        """(n, 3) float, mm, model frame: the fitted shape (computed once: the landmarks, the mesh
        and every picture use it)."""
        return self.model.instance(self.alpha)

    @cached_property
    def vertices(self):
        """(n, 3) float: the fitted shape in image coordinates: x, y in pixels, z in pixels too
        (depth scaled by the pose scale, so the mesh is a similarity of the face)."""
        rotated = self.shape @ self.pose.rotation.T
        s = self.pose.scale
        return np.column_stack([s * rotated[:, :2] + [self.pose.tx, self.pose.ty], s * rotated[:, 2]])

    @property
    def triangles(self):
        return self.model.triangles

    @property
    def yaw_pitch_roll(self):
        return self.pose.euler

    @property
    def history(self):
        """``[(alpha (k,) mm, WeakPerspectivePose), ...]``: the start, then after each iteration."""
        if self.history_alpha is None:
            return [(self.alpha, self.pose)]
        return [(a, WeakPerspectivePose.from_vector(p)) for a, p in zip(self.history_alpha, self.history_pose)]

    def __getstate__(self):
        # The renderer's open3d scene does not pickle (joblib sends results to workers): made again on use.
        state = self.__dict__.copy()
        state.pop("renderer", None)
        return state

    @cached_property
    def renderer(self):
        """The fitted mesh's :class:`d3dmm.render.renderer.MeshRenderer` in the photo's camera: x, y in
        mm at the pose's own px/mm, so pixels match (built once: the depth map, the overlay and
        the pictures share its ray-casting scene, most of a face-sized render's time)."""
        from d3dmm.render.renderer import MeshRenderer

        return MeshRenderer(self.vertices / self.pose.scale, self.triangles)

    def rendering(self, shape):
        """The fitted mesh rendered, shaded, into an image of ``shape`` (H, W): a
        :class:`d3dmm.render.renderer.Rendering`, made once per size (the depth map and the overlay share it)."""
        key = tuple(int(v) for v in shape[:2])
        if key not in self._renderings:
            self._renderings[key] = self.renderer.render(*key, self.pose.scale)
        return self._renderings[key]

    def depth_image(self, shape):
        """The fitted surface's depth, ``(H, W)`` float in mm (z of the model frame), NaN off the face."""
        return self.rendering(shape).depth

    def mesh(self):
        """The fitted shape as a ``trimesh.Trimesh`` in image coordinates (pixels)."""
        from d3dmm.io.mesh_io import to_trimesh

        return to_trimesh(self.vertices, self.triangles)

    def overlay(self, image, frontal=True, crop=False):
        """A picture to show: the photo with the fitted mesh lit, shaded and outlined over the face
        and the landmarks on top (:mod:`d3dmm.render.pictures`), and beside it the fitted shape
        rendered frontally.

        Parameters
        ----------
        image : (H, W) or (H, W, 3), uint8 or float in [0, 1]
        frontal : bool
            Add the frontal view (a square panel of the picture's height on the right).
        crop : bool
            Show the face's neighbourhood only (:func:`d3dmm.render.pictures.face_region`), not
            the whole photo.

        Returns
        -------
        (h, w [+ h], 3) uint8 RGB
            ``h, w = H, W`` without ``crop``.
        """
        from d3dmm.render import pictures

        if crop:
            return pictures.face_picture(image, self, frontal=frontal)[0]
        picture = pictures.faces_picture(image, [self], max_side=None)
        if frontal:
            picture = np.concatenate([picture, pictures.frontal_view(self, picture.shape[0])], axis=1)
        return picture

    # -- files -----------------------------------------------------------------
    def save(self, stem, image=None, info=None, outputs=DEFAULT_OUTPUTS):
        """Write the files of ``d3dmm fit`` beside ``stem`` (a path without suffix), atomically.

        By name in ``outputs`` (``OUTPUTS``; default ``DEFAULT_OUTPUTS``: overlay, mesh, pts, json):
        ``overlay``: ``STEM_overlay.png``, the face's neighbourhood with the shaded mesh and the
        frontal view; ``mesh``: ``STEM.ply`` (image pixels); ``pts``: ``STEM.pts`` (the 68
        reprojected landmarks, ``nan nan`` where the model defines none); ``json``: ``STEM.json``
        (pose, yaw/pitch/roll, alpha, landmarks, history: what :meth:`load` reads); ``depth``:
        ``STEM_depth.png``, 16-bit, near bright, the face's neighbourhood, with ``STEM_depth.json``
        (its mm and where it lies in the image); ``npy``: ``STEM.npy``, the full-frame depth in mm,
        float32, NaN off the face. The pictures and depth maps only when the image is given.
        Every coordinate is in the image's pixels.

        Parameters
        ----------
        stem : str or Path
        image : (H, W) or (H, W, 3) array, optional
            The fitted image.
        info : dict, optional
            More JSON-serialisable fields for ``STEM.json`` (the image path, say).
        outputs : collection of str

        Returns
        -------
        list of Path
            The files written.

        Raises
        ------
        ValueError
            For a name not in ``OUTPUTS``.
        """
        from d3dmm.io.fileio import atomic_path, write_json
        from d3dmm.io.mesh_io import export_mesh
        from d3dmm.io.pts import write_pts

        outputs = check_outputs(outputs)
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        written = []

        def named(suffix):
            path = stem.with_name(stem.name + suffix)
            written.append(path)
            return path

        if "mesh" in outputs:
            export_mesh(named(".ply"), self.vertices, self.triangles)
        if image is not None:
            if "npy" in outputs:
                with atomic_path(named(".npy")) as tmp:
                    np.save(tmp, self.depth_image(np.shape(image)[:2]).astype(np.float32), allow_pickle=False)
            if "depth" in outputs:
                from d3dmm.render.pictures import face_region, render_in

                region = face_region(self, np.shape(image))
                view = render_in(self, region)
                write_depth_png(named("_depth.png"), view.depth, origin=region[:2])
                written.append(stem.with_name(stem.name + "_depth.json"))
            if "overlay" in outputs:
                write_png(named("_overlay.png"), self.overlay(image, crop=True))
        lm = self.landmarks
        if "pts" in outputs:
            write_pts(named(".pts"), lm, allow_nan=True)  # 68 points: NaN where the model defines none
        if "json" in outputs:
            yaw, pitch, roll = self.yaw_pitch_roll
            record = dict(info or {})
            record.update({
                "method": self.method, "jaw": self.jaw, "yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll,
                "alpha_mm": self.alpha.tolist(), "pose": self.pose.full_vector.tolist(),
                "landmarks": _nullable(lm), "initial_landmarks": _nullable(self.initial_landmarks),
                "history_alpha_mm": None if self.history_alpha is None else self.history_alpha.tolist(),
                "history_pose": None if self.history_pose is None else self.history_pose.tolist(),
            })
            write_json(named(".json"), record)
        return written

    @classmethod
    def load(cls, stem, model):
        """Read a fit written by :meth:`save` (its ``STEM.json``) for ``model``.

        Raises
        ------
        ValueError
            Naming the file and the field, for a missing or malformed one.
        """
        path = Path(stem).with_name(Path(stem).name + ".json")
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable fit result ({exc})") from None
        try:
            history_alpha, history_pose = record.get("history_alpha_mm"), record.get("history_pose")
            result = cls(
                alpha=np.asarray(record["alpha_mm"], dtype=float),
                pose=WeakPerspectivePose.from_vector(np.asarray(record["pose"], dtype=float)),
                model=model,
                initial_landmarks=np.array(record["initial_landmarks"], dtype=float),
                history_alpha=None if history_alpha is None else np.asarray(history_alpha, dtype=float),
                history_pose=None if history_pose is None else np.asarray(history_pose, dtype=float),
                method=str(record.get("method", "")),
                jaw=str(record.get("jaw", "vertices")),
            )
        except KeyError as exc:
            raise ValueError(f"{path}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from None
        return result


def _nullable(points):
    """(n, 2) floats as JSON lists, NaN as null."""
    return [[None if not np.isfinite(v) else float(v) for v in p] for p in np.asarray(points, dtype=float)]


def write_depth_png(path, depth, origin=(0, 0)):
    """A 16-bit PNG of a depth map, near bright (a viewer shows the face's relief), and beside it
    the JSON that turns its values back into mm and places it in the image.

    Parameters
    ----------
    path : str or Path
    depth : (h, w) float, mm, NaN where no surface
    origin : (x0, y0) int
        The image pixel of the map's top-left pixel.
    """
    from d3dmm.io.fileio import write_json

    path = Path(path)
    valid = np.isfinite(depth)
    lo = float(np.min(depth[valid])) if valid.any() else 0.0
    hi = float(np.max(depth[valid])) if valid.any() else 1.0
    scale = max(hi - lo, 1e-6) / 65534.0
    png = np.zeros(depth.shape, np.uint16)
    png[valid] = np.rint((hi - depth[valid]) / scale).astype(np.uint16) + 1  # 0 marks no surface
    write_png(path, png)
    write_json(path.with_suffix(".json"), {"depth_mm": "far_mm - scale_mm * (value - 1)", "far_mm": hi,
                                           "scale_mm": scale, "invalid_value": 0, "near": "bright",
                                           "x0": int(origin[0]), "y0": int(origin[1])})


def _png_options():
    import cv2

    options = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV 4.10 and later
        options += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    return options


def write_png(path, picture):
    """An RGB uint8 or a 16-bit grey picture as a PNG, atomically (compressed lightly: zlib level 1
    with run-length matching only and every row "up"-filtered, a 1280 x 720 photo's picture in
    about 40 ms on a loaded core and 1.4 MB, against 63 ms for libpng's adaptive filters and 150 ms
    for zlib level 1 with its default matching at 1600 px)."""
    import cv2

    from d3dmm.io.fileio import atomic_path

    picture = np.asarray(picture)
    if picture.ndim == 3:
        picture = cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)
    with atomic_path(Path(path)) as tmp:
        if not cv2.imwrite(str(tmp), picture, _png_options()):
            raise OSError(f"{path}: could not be written as a PNG")


def check_outputs(outputs):
    """``outputs`` as a frozenset of names, refusing one not in ``OUTPUTS``."""
    if isinstance(outputs, str):
        outputs = [outputs]
    names = [str(v) for v in outputs]
    unknown = [v for v in names if v not in OUTPUTS]
    if unknown:
        raise ValueError(f"--outputs: unknown {', '.join(map(repr, unknown))} (known: {', '.join(OUTPUTS)})")
    return frozenset(names)
