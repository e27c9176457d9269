"""The cascade's training rows streamed: features in chunks, reduced on the fly, none held.

Holding every training image's binned gradients costs 0.6 MB a sample (4 GB at 6500), so
above ``[cascade] stream_above`` samples :class:`StreamedRows` stands in for the
in-memory feature matrix of :func:`d3dmm.optim.descent.learn`: each pass re-warps and
re-bins the sample images a chunk at a time. With at least as many training rows as
features a stage's pass reduces the chunks to ridge moments
(:class:`d3dmm.optim.ridge.Moments`, ``d x d``: memory does not grow with the samples) and a
second pass applies the stage chosen from them; with fewer, the ``(n, d)`` single-precision
matrix is at most ``d x d`` and is assembled from the chunks for the dual solve, as in
memory. Each sample's current parameters and update live in memory-mapped arrays in a
temporary directory, removed afterwards.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tqdm import tqdm

from d3dmm.optim.descent import Streamed
from d3dmm.optim.ridge import Moments

CHUNK = 256  # samples per chunk: about 10 MB of features at the default 9928


def check_free_space(directory, needed):
    """Refuse to start when ``directory``'s disk has less than ``needed`` bytes free.

    Raises
    ------
    OSError
        Naming the directory, the megabytes needed and those free.
    """
    free = shutil.disk_usage(directory).free
    if free < needed:
        raise OSError(f"{directory}: streamed training needs {needed / 2**20:.1f} MB of disk for its memory-mapped "
                      f"state, {free / 2**20:.1f} MB free (free some, or pass the trainer another scratch_dir)")


class StreamedRows:
    """``features(current)`` for :func:`d3dmm.optim.descent.learn`, streamed.

    Use as a context manager: the memory-mapped state lives in a temporary directory
    inside ``scratch_dir`` until it exits.

    Parameters
    ----------
    source : callable
        ``source(i) -> feature source`` of sample ``i`` (its canonical image warped and binned).
    row : callable
        ``row(source, params (p,), i) -> (d,) float``: sample ``i``'s features at ``params``.
    goal : (n, p) float
        The targets; a row's regression target is ``goal - current``.
    train, held : (n,) bool
    d : int
        Features per row.
    names : sequence of str
        Per sample, how an error names it.
    scratch_dir : str or Path or None
        Where the temporary directory goes (None: the system's).
    chunk : int
    n_jobs : int
        Threads that warp and bin a chunk (OpenCV and numpy release the GIL).
    progress : bool
        A progress bar per pass.
    """

    def __init__(self, source, row, goal, train, held, d, names, scratch_dir=None, chunk=CHUNK, n_jobs=1,
                 progress=False):
        self.source, self.row = source, row
        self.goal = np.asarray(goal, dtype=np.float64)
        self.train, self.held = np.asarray(train, dtype=bool), np.asarray(held, dtype=bool)
        self.d, self.names = int(d), list(names)
        self.scratch_dir = tempfile.gettempdir() if scratch_dir is None else os.fspath(scratch_dir)
        self.chunk, self.n_jobs, self.progress = int(chunk), max(1, int(n_jobs)), progress
        self.passes = 0  # passes over the samples so far
        self._matrix = self._last = None

    @property
    def dual(self):
        """Whether fewer training rows than features: the matrix is assembled for the dual solve."""
        return int(self.train.sum()) < self.d

    def __enter__(self):
        n, p = self.goal.shape
        check_free_space(self.scratch_dir, 2 * n * p * 8 + 2**20)
        self._dir = tempfile.TemporaryDirectory(prefix="d3dmm-stream-", dir=self.scratch_dir)
        self.current = np.lib.format.open_memmap(os.path.join(self._dir.name, "current.npy"), "w+", np.float64, (n, p))
        self.update = np.lib.format.open_memmap(os.path.join(self._dir.name, "update.npy"), "w+", np.float64, (n, p))
        self._pool = ThreadPoolExecutor(self.n_jobs)
        return self

    def __exit__(self, *exc):
        self._pool.shutdown()
        del self.current, self.update  # the maps close before their files go
        self._matrix = self._last = None
        self._dir.cleanup()
        return False

    def __call__(self, current):
        """The features at ``current`` (n, p): the (n, d) float32 matrix in the dual case, else a
        :class:`d3dmm.optim.descent.Streamed` of the training and held-out rows' moments."""
        self.current[:] = current
        # The last stage's features are done with (learn asks for the next stage's only after
        # applying it): overwrite its matrix, drop its moments, rather than hold two.
        if self.dual:
            if self._matrix is None:
                self._matrix = np.empty((len(self.goal), self.d), dtype=np.float32)
            for rows, chunk in self._pass("features"):
                self._matrix[rows] = chunk
            return self._matrix
        if self._last is not None:
            self._last.train = self._last.held = None
        p = self.goal.shape[1]
        train, held = Moments(self.d, p), Moments(self.d, p)
        for rows, chunk in self._pass("moments"):
            y = self.goal[rows] - self.current[rows]
            t, h = self.train[rows], self.held[rows]
            train.add(chunk[t], y[t])
            held.add(chunk[h], y[h])
        self._last = Streamed(train, held, self._predict)
        return self._last

    def _predict(self, stage):
        for rows, chunk in self._pass("apply"):
            self.update[rows] = stage.predict(chunk)
        return np.asarray(self.update)

    def _pass(self, what):
        """(rows, (c, d) float32 features at ``self.current``) per chunk, in order."""
        self.passes += 1
        n = len(self.goal)
        for start in tqdm(range(0, n, self.chunk), desc=f"pass {self.passes} ({what})", unit="chunk",
                          disable=not self.progress, leave=False):
            rows = slice(start, min(n, start + self.chunk))
            idx = range(rows.start, rows.stop)
            sources = list(self._pool.map(self._read, idx))
            params = np.asarray(self.current[rows])
            yield rows, np.array([self.row(s, q, i) for s, q, i in zip(sources, params, idx)], dtype=np.float32)

    def _read(self, i):
        try:
            return self.source(i)
        except Exception as exc:  # any failure: the sample named, training stopped
            raise ValueError(f"training sample {i} ({self.names[i]}): could not be read and binned "
                             f"({type(exc).__name__}: {exc}); training stopped") from exc
