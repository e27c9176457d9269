"""The cascade's training rows streamed: features in chunks, reduced on the fly, none held.

Holding every training image's binned gradients costs 0.6 MB a sample (4 GB at 6500), so
above ``[cascade] stream_above`` samples :class:`StreamedRows` stands in for the
in-memory feature matrix of :func:`d3dmm.optim.descent.learn`. The first pass warps each
sample's image to its canonical frame and writes it to a scratch file (``(S, S)`` float32,
64 KB a sample at the default 128 px); every pass re-bins a chunk of them, read back by
position (plain reads, not a memory map, so the file's pages never count as the process's
memory), so no image is held and none is re-read after the first pass. With at least as
many training rows as features a stage's pass reduces the chunks to ridge moments
(:class:`d3dmm.optim.ridge.Moments`, ``d x d``: memory does not grow with the samples) and a
second pass applies the stage chosen from them; with fewer, the ``(n, d)`` matrix is at
most about ``d x d`` and is assembled from the chunks for the dual solve, and the stage
applied to it whole, as in memory (bit-identical: a product in chunks rounds differently).
Each sample's current parameters and update live in memory-mapped arrays in a temporary
directory, removed afterwards.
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
                      f"state and canonical images, {free / 2**20:.1f} MB free (free some, or pass the trainer "
                      "another scratch_dir)")


class StreamedRows:
    """``features(current)`` for :func:`d3dmm.optim.descent.learn`, streamed.

    Use as a context manager: the memory-mapped state and the canonical images' file live
    in a temporary directory inside ``scratch_dir`` until it exits.

    Parameters
    ----------
    canonical : callable
        ``canonical(i) -> (size, size) float32``: sample ``i``'s image warped to its canonical
        frame (called once per sample, in the first pass, in order).
    bin : callable
        ``bin(canonical) -> feature source`` (its gradients binned).
    row : callable
        ``row(source, params (p,), i) -> (d,) float``: sample ``i``'s features at ``params``.
    goal : (n, p) float
        The targets; a row's regression target is ``goal - current``.
    train, held : (n,) bool
    d : int
        Features per row.
    size : int
        The canonical images' side, px.
    names : sequence of str
        Per sample, how an error names it.
    scratch_dir : str or Path or None
        Where the temporary directory goes (None: the system's).
    chunk : int
    n_jobs : int
        Threads that warp and bin a chunk (OpenCV and numpy release the GIL).
    progress : bool
        A progress bar per pass.
    dtype : numpy dtype
        The rows' precision, as the in-memory ``features`` gives them.
    """

    def __init__(self, canonical, bin, row, goal, train, held, d, size, names, scratch_dir=None, chunk=CHUNK,
                 n_jobs=1, progress=False, dtype=np.float32):
        self.canonical, self.bin, self.row = canonical, bin, row
        self.goal = np.asarray(goal, dtype=np.float64)
        self.train, self.held = np.asarray(train, dtype=bool), np.asarray(held, dtype=bool)
        self.d, self.size, self.names = int(d), int(size), list(names)
        self.scratch_dir = tempfile.gettempdir() if scratch_dir is None else os.fspath(scratch_dir)
        self.chunk, self.n_jobs, self.progress, self.dtype = int(chunk), max(1, int(n_jobs)), progress, dtype
        self.passes = 0  # passes over the samples so far
        self._matrix = self._last = None

    @property
    def dual(self):
        """Whether fewer training rows than features: the matrix is assembled for the dual solve."""
        return int(self.train.sum()) < self.d

    def needed_bytes(self):
        """Scratch disk the state takes: the parameters and updates (float64) and the canonical images (float32)."""
        n, p = self.goal.shape
        return 2 * n * p * 8 + n * self.size**2 * 4 + 2**20

    def __enter__(self):
        n, p = self.goal.shape
        check_free_space(self.scratch_dir, self.needed_bytes())
        self._dir = tempfile.TemporaryDirectory(prefix="d3dmm-stream-", dir=self.scratch_dir)
        self.current = np.lib.format.open_memmap(os.path.join(self._dir.name, "current.npy"), "w+", np.float64, (n, p))
        self.update = np.lib.format.open_memmap(os.path.join(self._dir.name, "update.npy"), "w+", np.float64, (n, p))
        self._images = open(os.path.join(self._dir.name, "canonical.f32"), "w+b")
        self._cached = 0  # samples whose canonical image is in the file
        self._pool = ThreadPoolExecutor(self.n_jobs)
        return self

    def __exit__(self, *exc):
        self._pool.shutdown()
        self._images.close()
        del self.current, self.update  # the maps close before their files go
        self._matrix = self._last = None
        self._dir.cleanup()
        return False

    def __call__(self, current):
        """The features at ``current`` (n, p): the (n, d) matrix in the dual case, else a
        :class:`d3dmm.optim.descent.Streamed` of the training and held-out rows' moments."""
        self.current[:] = current
        # The last stage's features are done with (learn asks for the next stage's only after
        # applying it): overwrite its matrix, drop its moments, rather than hold two.
        if self.dual:
            if self._matrix is None:
                self._matrix = np.empty((len(self.goal), self.d), dtype=self.dtype)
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
        """(rows, (c, d) features at ``self.current``, in ``self.dtype``) per chunk, in order."""
        self.passes += 1
        n = len(self.goal)
        for start in tqdm(range(0, n, self.chunk), desc=f"pass {self.passes} ({what})", unit="chunk",
                          disable=not self.progress, leave=False):
            rows = slice(start, min(n, start + self.chunk))
            idx = range(rows.start, rows.stop)
            sources = list(self._pool.map(self.bin, self._canonical_chunk(rows)))
            params = np.asarray(self.current[rows])
            # The rows in this thread, as before: small numpy steps, in the pool they took more processor time.
            yield rows, np.array([self.row(s, q, i) for s, q, i in zip(sources, params, idx)], dtype=self.dtype)

    def _canonical_chunk(self, rows):
        """The chunk's canonical images, (c, S, S) float32: warped and written (first pass) or read back."""
        shape, nbytes = (rows.stop - rows.start, self.size, self.size), self.size**2 * 4
        if rows.start < self._cached:
            data = os.pread(self._images.fileno(), shape[0] * nbytes, rows.start * nbytes)
            if len(data) != shape[0] * nbytes:
                raise OSError(f"{self._images.name}: canonical images of samples {rows.start}-{rows.stop - 1} "
                              f"could not be read back ({len(data)} of {shape[0] * nbytes} bytes); training stopped")
            return np.frombuffer(data, np.float32).reshape(shape)
        images = np.array(list(self._pool.map(self._read, range(rows.start, rows.stop))), dtype=np.float32)
        if images.shape != shape:
            raise ValueError(f"streamed training: canonical images of shape {images.shape[1:]}, expected {shape[1:]}")
        os.pwrite(self._images.fileno(), images.tobytes(), rows.start * nbytes)
        self._cached = rows.stop
        return images

    def _read(self, i):
        try:
            return self.canonical(i)
        except Exception as exc:  # any failure: the sample named, training stopped
            raise ValueError(f"training sample {i} ({self.names[i]}): could not be read and warped "
                             f"({type(exc).__name__}: {exc}); training stopped") from exc
