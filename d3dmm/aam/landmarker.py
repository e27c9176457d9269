"""The AAM as a landmarker (``d3dmm fit --landmarker aam --aam AAM.npz``, ``[evaluation]
landmarker = "aam"``).

Like the fitter's own landmark detector it starts from a landmark box (the mean of the training
shapes in their boxes, placed in the box), so a face detector's box reaches it through the
fitter's learned box correction (``takes_landmark_box``). A fit that diverges keeps the start
shape: :attr:`AAMLandmarker.results` holds every fit's :class:`~d3dmm.aam.fitters.AAMResult`,
whose ``converged`` ``d3dmm fit`` writes as ``landmarker_converged``.
"""

from __future__ import annotations

import numpy as np

from d3dmm.core.landmarks import N_LANDMARKS
from d3dmm.fit.canonical import check_image

from .fitters import make_fitter
from .model import load_aam


class AAMLandmarker:
    """An AAM fitted from a landmark box.

    Parameters
    ----------
    aam : d3dmm.aam.model.AAM
    fitter : str, optional
        The fitter (``d3dmm.aam.fitters.FITTERS``); default the one the AAM's file names
        (``[aam] fitter`` when it was built).
    **options
        For the fitter (default: the AAM's ``iterations`` and ``starts``).
    """

    name = "aam"
    takes_landmark_box = True  # a face detector's box is corrected to a landmark box first

    def __init__(self, aam, fitter=None, **options):
        if aam.n_points != N_LANDMARKS:
            raise ValueError(f"landmarker aam: the AAM has {aam.n_points} points, a landmarker gives {N_LANDMARKS}")
        self.aam = aam
        options.setdefault("iterations", int(aam.meta.get("iterations", 30)))
        options.setdefault("starts", int(aam.meta.get("starts", 1)))
        self.fitter = make_fitter(fitter or aam.meta.get("fitter", "icia"), aam, **options)
        self.results = []

    @classmethod
    def load(cls, path, fitter=None, **options):
        """The landmarker of an AAM file."""
        return cls(load_aam(path), fitter, **options)

    def detect(self, image, box):
        """Landmarks ``(68, 2)`` px for a landmark box (x0, y0, x1, y1): the fit's, or the start's
        where the fit diverged."""
        return self.detect_checked(check_image(image), box)

    def detect_checked(self, image, box):
        """:meth:`detect` of an image already through :func:`~d3dmm.fit.canonical.check_image`."""
        return self.fit_from(image, self.aam.start_in_box(box))

    def fit_from(self, image, start):
        """Landmarks ``(68, 2)`` px from a start shape (68, 2): the fit's, or ``start`` where the fit
        diverged (its result appended to :attr:`results`)."""
        result = self.fitter.fit(image, start)
        self.results.append(result)
        return np.array(result.shape if result.converged else result.initial_shape, dtype=float)
