"""The iBUG / Multi-PIE 68-point markup: index groups (0-based), and the check of a landmark array."""

import numpy as np

N_LANDMARKS = 68
# The fewest landmarks a model may define. A weak-perspective pose has 6 degrees of
# freedom and its fit needs 4 points; 6 leave the detector, the pose start and the
# landmark fits over-determined with a few points lost to a hole or a failed detection.
MIN_LANDMARKS = 6

JAW = tuple(range(0, 17))
RIGHT_BROW = tuple(range(17, 22))  # the subject's right, image left in a frontal view
LEFT_BROW = tuple(range(22, 27))
NOSE_BRIDGE = tuple(range(27, 31))
NOSE_TIP = 30
NOSTRILS = tuple(range(31, 36))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))
OUTER_LIPS = tuple(range(48, 60))
INNER_LIPS = tuple(range(60, 68))
MOUTH = OUTER_LIPS + INNER_LIPS
OUTER_EYE_CORNERS = (36, 45)
BROWS = RIGHT_BROW + LEFT_BROW
EYES = RIGHT_EYE + LEFT_EYE


def check_landmarks(landmarks, where="landmarks", infinite=None, wrong_shape="expected shape (68, 2), got"):
    """The landmarks as a ``(68, 2)`` float array (x, y px; NaN where unknown), checked.

    Parameters
    ----------
    landmarks : array_like
    where : str
        Names them in the messages.
    infinite : str, optional
        Refuse infinite values too, with ``"{where}: {infinite}"``.
    wrong_shape : str
        The message for another shape is ``"{where}: {wrong_shape} {shape}"``.

    Returns
    -------
    (68, 2) float

    Raises
    ------
    ValueError
    """
    landmarks = np.asarray(landmarks, dtype=float)
    if landmarks.shape != (N_LANDMARKS, 2):
        raise ValueError(f"{where}: {wrong_shape} {landmarks.shape}")
    if infinite is not None and np.isinf(landmarks).any():
        raise ValueError(f"{where}: {infinite}")
    return landmarks
