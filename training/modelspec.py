"""The model a ``[model]`` config section names."""

from __future__ import annotations

from d3dmm.builtin import builtin_model
from d3dmm.model_io import load_model


def model_from_config(model_config):
    """Load or build the model of a :class:`d3dmm.config.ModelConfig`.

    Returns
    -------
    model : MorphableModel
    source : str
        ``"builtin"`` or the file path.
    """
    c = model_config
    if c.path == "builtin":
        model = builtin_model(c.seed, c.identities, c.spacing_mm, c.components or None)
        return model, "builtin"
    model = load_model(c.path, landmarks=c.landmarks or None, regions=c.regions or None)
    if c.components:
        model = model.truncated(min(c.components, model.n_components))
    return model, c.path
