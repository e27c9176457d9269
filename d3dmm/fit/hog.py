"""HOG descriptors at arbitrary points, with gradients binned once per image.

A cascade samples HOG at new landmark positions at every stage. Recomputing HOG
from pixels each time is too slow for a fit of a few milliseconds, so the image's
gradient orientations are binned once into per-pixel channels and summed with an
integral image; a cell anywhere then costs four lookups per channel. The binning
follows scikit-image's ``hog`` (central differences, unsigned orientations in 9 hard
bins, cell means), and the tests check the cells against it.
"""

from __future__ import annotations

import functools
import threading

import cv2
import numpy as np

N_BINS = 9
# Bin of the integer part of angle * 9 / pi + 9 (0 to 18) for an angle in (-pi, pi].
_FOLD = np.concatenate([np.arange(N_BINS), np.arange(N_BINS), [0]]).astype(np.int32)


def orientation_channels(gray, out=None):
    """Gradient magnitude split into orientation bins.

    Parameters
    ----------
    gray : (H, W) float
    out : (H * W * 9,) float32, optional
        Where to write them (overwritten): a buffer reused between images.

    Returns
    -------
    (H, W, 9) float32
        Channel ``b`` holds the magnitude of pixels whose unsigned orientation is in
        ``[20 b, 20 (b + 1))`` degrees (0 elsewhere); a view of ``out`` when given.
    """
    gray = np.asarray(gray, dtype=np.float32)
    g_row = np.zeros_like(gray)
    g_col = np.zeros_like(gray)
    np.subtract(gray[2:], gray[:-2], out=g_row[1:-1])
    np.subtract(gray[:, 2:], gray[:, :-2], out=g_col[:, 1:-1])
    # sqrt(x^2 + y^2) in place: numpy's hypot (overflow-safe, which gradients of [0, 1] images
    # never need) costs half this function's time by itself, and OpenCV's magnitude rounds a few
    # pixels differently with the arrays' memory alignment (a fit would not repeat itself).
    magnitude = g_row * g_row
    magnitude += g_col * g_col
    np.sqrt(magnitude, out=magnitude)
    # The unsigned orientation's bin, from numpy's arctan2 (scikit-image's; OpenCV's phase is
    # within 0.01 degrees only, enough to move pixels across bin edges): angle * 9 / pi + 9 lies
    # in (0, 18], whose integer part names the bin twice over (and 18, at 180 degrees, bin 0).
    turns = np.arctan2(g_row, g_col)
    turns *= np.float32(N_BINS / np.pi)
    turns += np.float32(N_BINS)
    bins = np.take(_FOLD, turns.astype(np.int32), mode="clip")  # NaN (refused upstream) stays in range
    if out is None:
        out = np.zeros(gray.size * N_BINS, np.float32)
    else:
        out.fill(0.0)
    out[_offsets(gray.size) + bins.reshape(-1)] = magnitude.reshape(-1)
    return out.reshape(gray.shape + (N_BINS,))


_scratch = threading.local()


def _offsets(size):
    """(size,) int: each pixel's first slot in a flat (size * 9) channel buffer, kept per thread."""
    offsets = getattr(_scratch, "offsets", None)
    if offsets is None or offsets.size != size:
        offsets = _scratch.offsets = np.arange(0, size * N_BINS, N_BINS)
    return offsets


def _channel_buffer(size):
    """This thread's buffer for ``size`` orientation values. A fresh one per image costs more than
    the binning itself where the system maps large allocations anew each time (a page fault per 4 kB)."""
    buf = getattr(_scratch, "buffer", None)
    if buf is None or buf.size != size:
        buf = _scratch.buffer = np.zeros(size, np.float32)
    return buf


@functools.lru_cache(maxsize=16)
def _corner_grid(n_cells, cell_px, row):
    """(n + 1, n + 1) int: the flat offsets of a point's cell corners from its first, rows ``row`` long."""
    offsets = np.arange(n_cells + 1) * cell_px
    return offsets[:, None] * row + offsets[None, :]


class HogImage:
    """One image's binned gradients, ready to give cells anywhere.

    Parameters
    ----------
    gray : (H, W) float
    compact : bool
        Keep the integral image in single precision (half the memory).
    """

    def __init__(self, gray, compact=False):
        gray = np.asarray(gray)
        # The channels live only until their integral is taken: one buffer per thread serves every image.
        self._set_channels(orientation_channels(gray, _channel_buffer(gray.size * N_BINS)), compact)

    def _set_channels(self, channels, compact=False):
        h, w = channels.shape[:2]
        self.shape = (h, w)
        # float64 sums: float32 loses about 1e-4 of a small cell in the large totals, which
        # only ``compact`` accepts (a trainer keeping thousands of images across stages).
        self.integral = cv2.integral(channels, sdepth=cv2.CV_64F)
        if compact:
            self.integral = self.integral.astype(np.float32)
        if self.integral.ndim == 2:
            self.integral = self.integral[..., None]
        self._rows = self.integral.reshape(-1, self.integral.shape[2])  # one row per integral pixel, for np.take

    def cells(self, points, cell_px, n_cells):
        """Mean orientation histograms of the ``n_cells x n_cells`` cells centred on each point.

        Parameters
        ----------
        points : (L, 2) float, pixels (x, y)
        cell_px : int
        n_cells : int

        Returns
        -------
        (L, n_cells, n_cells, channels) float
            Cells outside the image count only their pixels inside it (empty cells are 0).
        """
        points = np.asarray(points, dtype=float)
        h, w = self.shape
        half = n_cells * cell_px / 2.0
        span = n_cells * cell_px
        first = np.rint(points - half + 0.5).astype(int)  # (L, 2): each point's first cell edges, x and y
        # Most fits keep every cell inside the image: then each holds cell_px^2 pixels, and the
        # clipping and per-cell areas (a third of this method's time) are skipped, and the corners'
        # flat indices are the first corner's plus a fixed grid (a cascade stage's every landmark).
        low, high = first.min(axis=0), first.max(axis=0)
        inside = low.min() >= 0 and high[0] + span <= w and high[1] + span <= h
        if inside:
            flat = (first[:, 1] * (w + 1) + first[:, 0])[:, None, None] + _corner_grid(n_cells, cell_px, w + 1)
        else:
            offsets = np.arange(n_cells + 1) * cell_px
            x_edges = np.minimum(np.maximum(first[:, 0:1] + offsets, 0), w)
            y_edges = np.minimum(np.maximum(first[:, 1:2] + offsets, 0), h)
            flat = y_edges[:, :, None] * (w + 1) + x_edges[:, None, :]
        # One gather of the (n_cells + 1)^2 cell corners per point, then differences.
        corners = np.take(self._rows, flat, axis=0)  # (L, n+1, n+1, 9); take beats 2-D fancy indexing
        across = corners[:, :, 1:] - corners[:, :, :-1]  # two differences rather than three sums
        sums = across[:, 1:] - across[:, :-1]
        if inside:
            return sums / float(cell_px * cell_px)
        dy = np.diff(y_edges, axis=1)[:, :, None]
        dx = np.diff(x_edges, axis=1)[:, None, :]
        return sums / np.maximum(dy * dx, 1)[..., None]

    def descriptors(self, points, cell_px=6, n_cells=4, eps=1e-6):
        """HOG descriptors ``(L, n_cells^2 * 9)``: the cells round each point, L2-Hys normalised."""
        d = self.cells(points, cell_px, n_cells).reshape(len(points), -1)
        # In place, the squared norms by einsum: a cascade stage samples this at every landmark.
        d /= np.sqrt(np.einsum("ij,ij->i", d, d) + eps**2)[:, None]
        np.minimum(d, 0.2, out=d)
        d /= np.sqrt(np.einsum("ij,ij->i", d, d) + eps**2)[:, None]
        return d


class PatchImage(HogImage):
    """Raw intensity patches instead of HOG: the mean grey level of each cell round a point.

    The same cells as :class:`HogImage` (an integral image of the grey levels), so the
    two feature kinds sample the same support and differ only in what a cell holds.

    Parameters
    ----------
    gray : (H, W) float
    """

    def __init__(self, gray, compact=False):
        self._set_channels(np.asarray(gray, dtype=np.float32), compact)

    def descriptors(self, points, cell_px=6, n_cells=4, eps=1e-6):
        """Patches ``(L, n_cells^2)``: cell means, each patch's mean removed and L2 normalised
        (invariant to the brightness and contrast of the lighting)."""
        d = self.cells(points, cell_px, n_cells).reshape(len(points), -1)
        d = d - d.mean(axis=1, keepdims=True)
        return d / np.sqrt(np.sum(d**2, axis=1, keepdims=True) + eps**2)

