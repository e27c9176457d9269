"""d3dmm: discriminative 3D Morphable Model fitting."""

from ._version import __version__
from .model import MorphableModel
from .model_io import load_model, save_model_npz
from .pose import WeakPerspectivePose

__all__ = ["__version__", "MorphableModel", "WeakPerspectivePose", "load_model", "save_model_npz"]
