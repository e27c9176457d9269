"""``eos``: eos-py fitting the same model to the same landmarks (the peer implementation)."""

from __future__ import annotations

from .base import RegularisedMethod

INSTALL = "pip install 'd3dmm[evaluation]' (eos-py)"


class EosMethod(RegularisedMethod):
    """eos's ``fit_shape_and_pose`` (:class:`d3dmm.training.eos_baseline.EosFitter`), as many
    components as the cascade regresses, with its contour fitting when the data's landmarks
    are ``annotated``; ``lambda_`` is eos's ``lambda_identity``, chosen from
    ``[evaluation] eos_lambdas``."""

    name = "eos"
    label = "eos-py"
    grid = "eos_lambdas"

    @classmethod
    def unavailable(cls):
        from importlib.util import find_spec

        return None if find_spec("eos") is not None else f"eos-py is not installed: {INSTALL}"

    def __init__(self, model, config):
        from ..eos_baseline import EosFitter

        super().__init__(model, config)
        # With annotated landmarks, eos's contour fitting re-chooses the jaw's vertices on the
        # model's outline (from its own topology); with vertex landmarks there is nothing to choose.
        self.eos = EosFitter(model, min(config.cascade.shape_components, model.n_components),
                             contour=config.data.landmarks == "annotated")

    def fit_with(self, landmarks, image_shape, value):
        return self.eos.fit(landmarks, image_shape, lambda_identity=value)
