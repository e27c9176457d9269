"""``ours``: the discriminative cascade (the paper's method) behind the family's interface."""

from __future__ import annotations

from .base import FittingMethod


class CascadeMethod(FittingMethod):
    """Landmark detector and cascade of regressors (:class:`d3dmm.fit.fitter.Fitter`).

    ``fit`` trains the cascade from the fold's landmark detector (``fitter_``, with the
    training report in ``report_``); ``fit_image`` runs it from the start's landmarks, or
    warm-starts from its alpha and pose when the start has them.
    """

    name = "ours"
    label = "ours (cascade)"
    in_figure = True
    split_error = True

    def fit(self, samples):
        from ..train import train_fitter

        self.fitter_, self.report_ = train_fitter(self.model, samples.images, samples.targets, self.config.cascade,
                                                  progress=False, detector=samples.detector,
                                                  detector_report=samples.detector_report)
        samples.shared[self.name] = self  # ours+mff and ours_joint use this fold's cascade, not a second one
        return self

    def from_fitter(self, fitter):
        self.fitter_ = fitter
        return self

    def fit_image(self, image, start):
        if start.alpha is not None and start.pose is not None:
            return self.fitter_.fit_from(image, start.alpha, start.pose, start.landmarks)
        return self.fitter_.fit(image, landmarks=start.landmarks)


class FoldCascade:
    """For a method built on the fold's cascade (``ours+mff``, ``ours_joint``): ``fit`` takes the
    one ``ours`` trained on the fold (training it when ``ours`` is not run), as ``cascade_``."""

    def fit(self, samples):
        cascade = samples.shared.get(CascadeMethod.name)
        self.cascade_ = cascade if cascade is not None else CascadeMethod(self.model, self.config).fit(samples)
        return self

    def from_fitter(self, fitter):
        self.cascade_ = CascadeMethod(self.model, self.config).from_fitter(fitter)
        return self
