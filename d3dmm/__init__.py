"""d3dmm: discriminative 3D Morphable Model fitting."""

from ._version import __version__
from .model import MorphableModel
from .model_io import load_model, save_model_npz
from .pose import WeakPerspectivePose

__all__ = ["__version__", "Fitter", "FitResult", "MorphableModel", "WeakPerspectivePose", "load_model",
           "save_model_npz"]


def __getattr__(name):
    # The fitter pulls in OpenCV and open3d; import it only when asked for.
    if name in ("Fitter", "FitResult"):
        from . import fitter

        return getattr(fitter, name)
    raise AttributeError(f"module 'd3dmm' has no attribute {name!r}")
