"""Online adaptation of the AAM path's gradient (update) matrix to the video (``d3dmm track --method aam --adapt``).

The inverse compositional fitter (``icia``, :class:`d3dmm.aam.fitters.InverseCompositional`) steps
by the fixed update matrix ``R = (J^T J)^-1 J^T`` of its gradient matrix ``J`` (CP, K), the
steepest-descent images of the mean appearance ``A0`` projected out of the appearance basis: the
residual ``r(x)`` is taken to change by ``J d`` when the warp is composed with an increment ``d``.
That holds for a face that looks like ``A0``; the video's face does not (its own texture, its
pose, its lighting), and the fit's fixed point (``J^T r = 0``) then lies off the face: from the true
shape of the synthetic video's frames the trained fitter drifts to a landmark error of 0.12 of the
face's size at 30-45 degrees of yaw, 0.07 with ``J`` re-estimated on that frame (100 displacements).

As in the related text (adaptive AAM: after each successful fit the parameters are displaced, the
residuals recorded, and the gradient matrix re-estimated by the regression of residuals on
displacements, Sherman-Morrison updates of the small ``(dC dC^T)^-1``), after each fit per pyramid
level the gradient matrix becomes ``J = J_prev + (C / sigma)^T``, with ``C`` (K, CP) the ridge
solution (:class:`d3dmm.track.adapt.OnlineRidge`, one rank-one update per displacement, its
inverse K x K: 24, 14 and 9 for the benchmark's three-level AAM) of

- features ``z = d / sigma``: a displacement ``d`` (K,) of the parameters ``x*`` at the frame's
  centre shape, drawn normal with the spread ``sigma`` (K,) per parameter (:func:`spread`), in
  antithetic pairs ``+-d`` (their second-order terms cancel);
- targets ``y = P (r(x* o d) - r(x*)) - J_prev d``: what the residual changed by at the displaced
  warp ``x* o d`` (:func:`d3dmm.aam.fitters.compose` of ``x*`` with ``-d``, whose inverse
  composition with ``d`` is ``x*`` again to first order), projected out of the appearance basis
  (``P``), minus what the matrix so far predicts.

The ridge's zero prior (penalty ``lam``, in displacements of unit spread) keeps the matrix so far --
at first the trained ``J0`` -- until the frame teaches otherwise; each frame's ridge starts afresh
about the last matrix, so older frames fade (the related text accumulates every frame: on the
synthetic videos the regression pooled over the frames' poses made the fits from the previous
frame's true shape worse, 0.06-0.11 to 0.23-0.42 of the face's size). The level's update
(``J^T``, ``J^T J``) is formed anew for the next frame. The fitter's objective, and so the
tracker's failure check on it, do not change.
"""

from __future__ import annotations

import numpy as np

from d3dmm.aam.fitters import MODE_LIMIT, InverseCompositional, compose
from d3dmm.aam.image import fitting_frame
from d3dmm.track.adapt import OnlineRidge

# The displacements' spread: scale and rotation (fractions: 4 %, about 4 degrees), translation (of the
# face's size in the frame) and shape modes (of their standard deviations): about a frame's motion
# and a tracked fit's error, where the next frame's fit starts.
SPREAD_SCALE, SPREAD_ROTATION, SPREAD_SHIFT, SPREAD_MODES = 0.04, 0.07, 0.04, 0.5


class AdaptiveUpdate:
    """The gradient (update) matrices of an ``icia`` fitter, re-estimated frame by frame.

    Parameters
    ----------
    fitter : d3dmm.aam.fitters.InverseCompositional
        Its per-level update (``fitter._prepared``) is replaced after each :meth:`learn`.
    lam : float
        The ridge's penalty: the matrix so far is worth ``lam`` displacements of unit spread.
    pairs : int
        Antithetic pairs of displacements learned per frame.
    seed : int
    """

    def __init__(self, fitter, lam=5.0, pairs=10, seed=0):
        if not isinstance(fitter, InverseCompositional):
            raise ValueError(f"--adapt with --method aam: only the icia fitter has a fixed update matrix to adapt, "
                             f"not {fitter.name!r}")
        if int(pairs) < 1:
            raise ValueError(f"AAM adaptation pairs: expected at least 1, got {pairs}")
        self.fitter, self.aam = fitter, fitter.aam
        self.lam, self.pairs = float(lam), int(pairs)
        self._rng = np.random.default_rng(seed)
        self._trained = dict(fitter._prepared)
        self.reset()

    def reset(self):
        """Back to the trained update matrices (the face was lost: what was learned of it may be why)."""
        self.fitter._prepared.update(self._trained)
        # Per level: the gradient matrix so far (CP, K; at first the trained one, projected out), the spread.
        self.levels = {l: (np.ascontiguousarray(p["sd_t"].T), spread(self.aam.levels[l]))
                       for l, p in self._trained.items()}
        self.n_frames = 0

    def samples(self, level, features, params, sd, sigma):
        """One frame's displacements at a level: ``(z (2 pairs, K), y (2 pairs, CP))`` (module docstring).

        Parameters
        ----------
        level : d3dmm.aam.model.AAMLevel
        features : (C, H, W) float
            The level's feature image of the fitting frame.
        params : (K,) float
            The centre ``x* = [q, p]`` at the level.
        sd : (CP, K) float
            The gradient matrix so far.
        sigma : (K,) float
            The displacements' spread.
        """
        basis = level.basis

        def residual(x):
            r = self.fitter.sample(level, features, x)[0] - level.appearance_mean
            return r - basis @ (basis.T @ r)

        d = self._rng.normal(size=(self.pairs, len(sigma))) * sigma
        d = np.concatenate([d, -d])
        r0 = residual(params)
        changes = np.array([residual(compose(level, params, -step)) - r0 for step in d])
        return d / sigma, changes - d @ sd.T

    def learn(self, image, shape):
        """Learn one frame about the centre ``shape`` (n, 2) image px; the fitter's update matrices are
        then the adapted ones.

        Raises
        ------
        ValueError
            Where the fitting frame round ``shape`` cannot be made (its crop under 2 px: a shape at
            the image's edge).
        """
        aam = self.aam
        frame = fitting_frame(image, shape, aam.shape.mean, len(aam.levels), aam.features)
        at = frame.to_frame(shape)
        for l, (sd, sigma) in self.levels.items():
            level = aam.levels[l]
            params = level.shape.clamp(level.shape.project(at * level.scale), MODE_LIMIT)
            ridge = OnlineRidge(len(sigma), len(level.appearance_mean), self.lam)
            ridge.partial_fit(*self.samples(level, frame.levels[l], params, sd, sigma))
            sd = sd + (ridge.coef_ / sigma[:, None]).T
            self.levels[l] = (sd, sigma)
            self.fitter._prepared[l] = self.fitter.update_of(sd)
        self.n_frames += 1

    def summary(self):
        """What ``track.json`` says of the adaptation: the frames learned, their displacements, the
        parameters per level (the ridge's features)."""
        return {"frames": self.n_frames, "samples": 2 * self.pairs * self.n_frames,
                "features": {str(l): len(sigma) for l, (_, sigma) in self.levels.items()}}

    def gradient_matrix(self, l):
        """(CP, K): level ``l``'s gradient matrix so far."""
        return self.levels[l][0]


def spread(level):
    """(K,) the displacements' spread of ``level``'s parameters ``[q (4), p]`` (see ``SPREAD_*``)."""
    s = level.shape
    size = float(np.ptp(s.mean, axis=0).max())
    # q: (scale - 1) and sin(angle) times the mean's norm, the translations times sqrt(n) (ShapeModel.similarity).
    q = [SPREAD_SCALE * s.norm, SPREAD_ROTATION * s.norm, SPREAD_SHIFT * size * np.sqrt(s.n_points),
         SPREAD_SHIFT * size * np.sqrt(s.n_points)]
    return np.concatenate([q, SPREAD_MODES * np.sqrt(s.variances)])
