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
    """

    alpha: np.ndarray
    pose: WeakPerspectivePose
    model: object
    initial_landmarks: np.ndarray
    history_alpha: np.ndarray | None = None
    history_pose: np.ndarray | None = None
    method: str = ""

    def __post_init__(self):
        self._renderings = {}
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
        """(68, 2) float, px: the model's landmarks projected (NaN where it defines none)."""
        sub = self.model.landmark_submodel()
        out = np.full((N_LANDMARKS, 2), np.nan)
        out[sub.indices] = self.pose.project(sub.shape(self.alpha))
        return out

    @cached_property
    def vertices(self):
        """(n, 3) float: the fitted shape in image coordinates: x, y in pixels, z in pixels too
        (depth scaled by the pose scale, so the mesh is a similarity of the face)."""
        rotated = self.model.instance(self.alpha) @ self.pose.rotation.T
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

    def rendering(self, shape):
        """The fitted mesh rendered, shaded, into an image of ``shape`` (H, W): a
        :class:`d3dmm.render.renderer.Rendering`, made once per size (the depth map and the overlay share it)."""
        from d3dmm.render.renderer import MeshRenderer

        key = tuple(int(v) for v in shape[:2])
        if key not in self._renderings:
            # The mesh in the photo's camera: x, y in mm at the pose's own px/mm, so pixels match.
            scale = self.pose.scale
            self._renderings[key] = MeshRenderer(self.vertices / scale, self.triangles).render(*key, scale)
        return self._renderings[key]

    def depth_image(self, shape):
        """The fitted surface's depth, ``(H, W)`` float in mm (z of the model frame), NaN off the face."""
        return self.rendering(shape).depth

    def mesh(self):
        """The fitted shape as a ``trimesh.Trimesh`` in image coordinates (pixels)."""
        from d3dmm.io.mesh_io import to_trimesh

        return to_trimesh(self.vertices, self.triangles)

    def overlay(self, image, opacity=0.6, frontal=True):
        """A picture to show: the photo with the fitted mesh shaded and blended over it and the
        landmarks on top, and beside it the fitted shape rendered frontally.

        Parameters
        ----------
        image : (H, W) or (H, W, 3), uint8 or float in [0, 1]
        opacity : float in [0, 1]
            Of the shaded mesh over the photo.
        frontal : bool
            Add the frontal view (an ``H x H`` panel on the right).

        Returns
        -------
        (H, W + H, 3) uint8 RGB, or (H, W, 3) without the frontal view
        """
        import cv2

        from d3dmm.render.renderer import MeshRenderer

        image = np.asarray(image)
        if image.dtype != np.uint8:
            image = (np.clip(image, 0, 1) * 255).astype(np.uint8)
        out = np.ascontiguousarray(np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., :3].copy())
        h, w = out.shape[:2]
        shaded = self.rendering((h, w))
        flat = out.reshape(-1, 3)
        mesh = 255.0 * np.asarray(shaded.hit_colour) * np.array([1.0, 0.85, 0.75])  # a warm grey, 3DDFA-like
        flat[shaded.pixels] = np.clip((1 - opacity) * flat[shaded.pixels] + opacity * mesh, 0, 255).astype(np.uint8)
        radius = max(1, round(min(h, w) / 300))
        for x, y in self.landmarks:
            if np.isfinite(x):
                cv2.circle(out, (int(round(x)), int(round(y))), radius, (0, 255, 0), -1)
        if not frontal:
            return out
        shape = self.model.instance(self.alpha)
        ppm = 0.8 * h / max(np.ptp(shape[:, 1]), np.ptp(shape[:, 0]), 1e-6)
        centre = (shape.max(axis=0) + shape.min(axis=0)) / 2
        front = shape - centre + [h / 2 / ppm, h / 2 / ppm, 1000.0]
        view = MeshRenderer(front, self.triangles).render(h, h, ppm)
        panel = np.full((h * h, 3), 255, np.uint8)
        panel[view.pixels] = (255 * np.asarray(view.hit_colour)).astype(np.uint8)
        return np.concatenate([out, panel.reshape(h, h, 3)], axis=1)

    # -- files -----------------------------------------------------------------
    def save(self, stem, image=None, info=None):
        """Write the files of ``d3dmm fit`` beside ``stem`` (a path without suffix), atomically.

        ``STEM.json`` (pose, yaw/pitch/roll, alpha, landmarks, history: what :meth:`load`
        reads), ``STEM.ply`` (mesh, image pixels), ``STEM.npy`` (depth, mm, float32) and
        ``STEM_depth.png`` (16-bit, with the ``STEM_depth.json`` that turns it into mm),
        ``STEM.pts`` (the 68 reprojected landmarks, ``nan nan`` where the model defines
        none) and ``STEM_overlay.png``; the depth
        maps and the overlay only when the image is given.

        Parameters
        ----------
        stem : str or Path
        image : (H, W) or (H, W, 3) array, optional
            The fitted image: the depth maps take its size; without it they are not written.
        info : dict, optional
            More JSON-serialisable fields for ``STEM.json`` (the image path, say).

        Returns
        -------
        list of Path
            The files written.
        """
        import cv2

        from d3dmm.io.fileio import atomic_path, write_json
        from d3dmm.io.mesh_io import export_mesh
        from d3dmm.io.pts import write_pts

        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        written = []

        def named(suffix):
            path = stem.with_name(stem.name + suffix)
            written.append(path)
            return path

        export_mesh(named(".ply"), self.vertices, self.triangles)
        if image is not None:
            depth = self.depth_image(np.shape(image)[:2])
            with atomic_path(named(".npy")) as tmp:
                np.save(tmp, depth.astype(np.float32), allow_pickle=False)
            write_depth_png(named("_depth.png"), depth)
            written.append(stem.with_name(stem.name + "_depth.json"))
            with atomic_path(named("_overlay.png")) as tmp:
                cv2.imwrite(str(tmp), cv2.cvtColor(self.overlay(image), cv2.COLOR_RGB2BGR))
        lm = self.landmarks
        write_pts(named(".pts"), lm, allow_nan=True)  # 68 points: NaN where the model defines none
        yaw, pitch, roll = self.yaw_pitch_roll
        record = dict(info or {})
        record.update({
            "method": self.method, "yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll,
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
            )
        except KeyError as exc:
            raise ValueError(f"{path}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from None
        return result


def _nullable(points):
    """(n, 2) floats as JSON lists, NaN as null."""
    return [[None if not np.isfinite(v) else float(v) for v in p] for p in np.asarray(points, dtype=float)]


def write_depth_png(path, depth):
    """A 16-bit PNG of a depth map and, beside it, the JSON that turns its values back into mm."""
    import cv2

    from d3dmm.io.fileio import atomic_path, write_json

    path = Path(path)
    valid = np.isfinite(depth)
    lo = float(np.min(depth[valid])) if valid.any() else 0.0
    hi = float(np.max(depth[valid])) if valid.any() else 1.0
    scale = max(hi - lo, 1e-6) / 65534.0
    png = np.zeros(depth.shape, np.uint16)
    png[valid] = np.rint((depth[valid] - lo) / scale).astype(np.uint16) + 1  # 0 marks no surface
    with atomic_path(path) as tmp:
        cv2.imwrite(str(tmp), png)
    write_json(path.with_suffix(".json"), {"depth_mm": "offset_mm + scale_mm * (value - 1)", "offset_mm": lo,
                                           "scale_mm": scale, "invalid_value": 0})
