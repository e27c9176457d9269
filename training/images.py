"""Training images left in their files: read on access, so no set's pixels are all held.

A training set of 20000 renders holds 18 GB of pixels (0.9 MB an image), more than this
machine has; :func:`d3dmm.training.train.load_training_set` with ``hold_images=False``
gives :class:`StoredTrainingImage` s instead, whose ``image`` is read from the sample file
each time it is asked for (the few last ones kept: augmented copies of one image come
together). The learners read each image once per pass, in order (the detector's crops,
the starts, the cascade's canonical images), so memory stays flat in the set's size.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from d3dmm.io.sample import load_image_and_landmarks


@lru_cache(maxsize=4)  # a handful: the threads of a pass read neighbouring samples, mostly of one image
def _read_image(path, modified):
    return load_image_and_landmarks(path)[0]


@dataclass(frozen=True, eq=False)
class StoredTrainingImage:
    """A :class:`d3dmm.training.train.TrainingImage` whose image stays in its sample file.

    Attributes
    ----------
    landmarks : (68, 2) float, px
    identity : str
    path : Path
        The sample file; ``image`` reads it (raising its ``ValueError``, which names the
        file and field, if it no longer reads).
    """

    landmarks: np.ndarray
    identity: str
    path: object

    @property
    def image(self):
        """(H, W) or (H, W, 3) uint8: read from ``path`` (shared by the last few reads: not to be modified)."""
        return _read_image(self.path, os.stat(self.path).st_mtime_ns)  # a rewritten file is read again


class SampleImages(Sequence):
    """The images of ``samples[i]`` for ``i`` in ``indices``, each read when asked for.

    What the learners take for their list of images: with held images the same arrays,
    with :class:`StoredTrainingImage` s a read per access instead of a list of them all.

    Parameters
    ----------
    samples : sequence of TrainingImage or StoredTrainingImage
    indices : sequence of int or None
        None: every sample, in order.
    """

    def __init__(self, samples, indices=None):
        self.samples = samples
        self.indices = range(len(samples)) if indices is None else list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return SampleImages(self.samples, self.indices[k])
        return self.samples[self.indices[k]].image
