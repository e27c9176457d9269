"""``eos``: eos-py fitting the same model to the same landmarks (the peer implementation)."""

from __future__ import annotations

from .base import FittingMethod, choose_by_face_rmse

INSTALL = "pip install 'd3dmm[evaluation]' (eos-py)"


class EosMethod(FittingMethod):
    """eos's ``fit_shape_and_pose`` (:class:`training.eos_baseline.EosFitter`), as many
    components as the cascade regresses.

    ``fit`` chooses eos's ``lambda_identity`` (``lambda_``) from ``[evaluation] eos_lambdas``
    by the face RMSE on the selection samples.
    """

    name = "eos"
    label = "eos-py"

    @classmethod
    def unavailable(cls):
        try:
            import eos  # noqa: F401
        except ImportError:
            return f"eos-py is not installed: {INSTALL}"
        return None

    def __init__(self, model, config):
        from ..eos_baseline import EosFitter

        super().__init__(model, config)
        self.eos = EosFitter(model, min(config.cascade.shape_components, model.n_components))

    def fit(self, samples):
        self.lambda_, self.lambda_scores_ = choose_by_face_rmse(
            self.config.evaluation.eos_lambdas, lambda lm, size, v: self.eos.fit(lm, size, lambda_identity=v),
            samples.selection, self.model)
        return self

    def from_fitter(self, fitter):
        grid = self.config.evaluation.eos_lambdas
        self.lambda_ = float(fitter.meta.get("eos_lambda", grid[len(grid) // 2]))
        self.lambda_scores_ = None
        return self

    def fit_image(self, image, start):
        return self.result(*self.eos.fit(start.landmarks, image.shape[:2], lambda_identity=self.lambda_), start)
