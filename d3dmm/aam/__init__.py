"""Active appearance models at run time: the model and its file, the warp, the four fitters.

Built by ``d3dmm aam`` (``d3dmm.training.aam``); used as a landmarker by ``d3dmm fit
--landmarker aam --aam AAM.npz`` (:class:`d3dmm.aam.landmarker.AAMLandmarker`).
"""

from .fitters import FITTERS, AAMResult, make_fitter
from .model import AAM, AAM_FORMAT_VERSION, load_aam, save_aam

__all__ = ["AAM", "AAM_FORMAT_VERSION", "AAMResult", "FITTERS", "load_aam", "make_fitter", "save_aam"]
