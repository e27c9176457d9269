"""d3dmm: discriminative 3D Morphable Model fitting."""

from d3dmm._version import __version__
from d3dmm.core.model import MorphableModel
from d3dmm.io.model_io import save_model_npz
from d3dmm.io.models import load_model
from d3dmm.core.pose import WeakPerspectivePose

__all__ = ["__version__", "Fitter", "FitResult", "MorphableModel", "WeakPerspectivePose", "load_model",
           "save_model_npz"]


def __getattr__(name):
    # The fitter pulls in OpenCV and open3d; import it only when asked for.
    if name in ("Fitter", "FitResult"):
        from d3dmm.fit import fitter

        return getattr(fitter, name)
    raise AttributeError(f"module 'd3dmm' has no attribute {name!r}")
