"""HOG descriptors at arbitrary points, with gradients binned once per image.

A cascade samples HOG at new landmark positions at every stage. Recomputing HOG
from pixels each time is too slow for a fit of a few milliseconds, so the image's
gradient orientations are binned once into per-pixel channels and summed with an
integral image; a cell anywhere then costs four lookups per channel. The binning
follows scikit-image's ``hog`` (central differences, unsigned orientations in 9 hard
bins, cell means), and the tests check the cells against it.
"""

from __future__ import annotations

import cv2
import numpy as np

N_BINS = 9
# cos of the inner bin edges 20, 40, ..., 160 degrees (decreasing).
_EDGE_COS = np.cos(np.deg2rad(np.arange(1, N_BINS) * 180.0 / N_BINS))


def orientation_channels(gray):
    """Gradient magnitude split into orientation bins.

    Parameters
    ----------
    gray : (H, W) float

    Returns
    -------
    (H, W, 9) float32
        Channel ``b`` holds the magnitude of pixels whose unsigned orientation is in
        ``[20 b, 20 (b + 1))`` degrees (0 elsewhere).
    """
    gray = np.asarray(gray, dtype=np.float32)
    g_row = np.zeros_like(gray)
    g_col = np.zeros_like(gray)
    g_row[1:-1] = gray[2:] - gray[:-2]
    g_col[:, 1:-1] = gray[:, 2:] - gray[:, :-2]
    magnitude = np.hypot(g_row, g_col)
    # The unsigned orientation, without arctan2: fold each gradient into the upper half
    # plane, where the angle falls as its cosine rises, and count the bin edges passed
    # (cos <= edge, compared as g_col <= edge * magnitude to skip a division).
    flip = (g_row < 0) | ((g_row == 0) & (g_col < 0))
    folded = np.where(flip, -g_col, g_col)
    bins = np.zeros(gray.shape, np.int32)
    for edge in _EDGE_COS.astype(np.float32):
        bins += folded <= edge * magnitude
    # A zero gradient passes every edge; it belongs in bin 0 (its magnitude is 0 anyway).
    bins[magnitude == 0] = 0
    out = np.zeros(gray.size * N_BINS, np.float32)
    out[np.arange(gray.size) * N_BINS + bins.reshape(-1)] = magnitude.reshape(-1)
    return out.reshape(gray.shape + (N_BINS,))


class HogImage:
    """One image's binned gradients, ready to give cells anywhere.

    Parameters
    ----------
    gray : (H, W) float
    compact : bool
        Keep the integral image in single precision (half the memory).
    """

    def __init__(self, gray, compact=False):
        self._set_channels(orientation_channels(gray), compact)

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
        return gather_cells(self._rows[None], self.shape, np.asarray(points, dtype=float)[None], cell_px, n_cells)[0]

    def descriptors(self, points, cell_px=6, n_cells=4, eps=1e-6):
        """HOG descriptors ``(L, n_cells^2 * 9)``: the cells round each point, L2-Hys normalised."""
        return self.normalise(self.cells(points, cell_px, n_cells), eps)

    @staticmethod
    def normalise(cells, eps=1e-6):
        """Cells ``(..., L, n, n, C)`` to descriptors ``(..., L, n * n * C)``, L2-Hys normalised."""
        d = cells.reshape(cells.shape[:-3] + (-1,))
        d = d / np.sqrt(np.sum(d**2, axis=-1, keepdims=True) + eps**2)
        d = np.minimum(d, 0.2)
        return d / np.sqrt(np.sum(d**2, axis=-1, keepdims=True) + eps**2)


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

    @staticmethod
    def normalise(cells, eps=1e-6):
        """Cells ``(..., L, n, n, 1)`` to patches ``(..., L, n * n)``: each patch's mean removed
        and L2 normalised (invariant to the brightness and contrast of the lighting)."""
        d = cells.reshape(cells.shape[:-3] + (-1,))
        d = d - d.mean(axis=-1, keepdims=True)
        return d / np.sqrt(np.sum(d**2, axis=-1, keepdims=True) + eps**2)


FEATURES = {"hog": HogImage, "patches": PatchImage}


def gather_cells(rows, shape, points, cell_px, n_cells):
    """Cell means round points in a stack of integral images, in one gather.

    Parameters
    ----------
    rows : (N, (H + 1) * (W + 1), C) float
        Each image's integral image, one row per integral pixel.
    shape : (int, int)
        The images' size (H, W).
    points : (N, L, 2) float, pixels (x, y)
        The points in each image.
    cell_px, n_cells : int

    Returns
    -------
    (N, L, n_cells, n_cells, C) float
        Cells outside the image count only their pixels inside it (empty cells are 0).
    """
    h, w = shape
    half = n_cells * cell_px / 2.0
    offsets = np.arange(n_cells + 1) * cell_px
    x_edges = np.clip(np.rint(points[..., 0:1] - half + 0.5).astype(int) + offsets, 0, w)  # (N, L, n + 1)
    y_edges = np.clip(np.rint(points[..., 1:2] - half + 0.5).astype(int) + offsets, 0, h)
    # One gather of the (n_cells + 1)^2 cell corners per point, then differences.
    flat = y_edges[..., :, None] * (w + 1) + x_edges[..., None, :]
    flat += (np.arange(len(rows)) * rows.shape[1])[:, None, None, None]
    corners = np.take(rows.reshape(-1, rows.shape[2]), flat, axis=0)  # take beats fancy indexing
    sums = corners[..., 1:, 1:, :] - corners[..., :-1, 1:, :] - corners[..., 1:, :-1, :] + corners[..., :-1, :-1, :]
    dy = np.diff(y_edges, axis=-1)[..., :, None]
    dx = np.diff(x_edges, axis=-1)[..., None, :]
    return sums / np.maximum(dy * dx, 1)[..., None]


class FeatureStack:
    """Many same-sized images' feature sources stacked, to sample them all at once.

    A trainer samples every training image at every stage; one gather for a batch of
    images replaces thousands of small per-image calls.

    Parameters
    ----------
    kind : {"hog", "patches"}
    rows : (N, (H + 1) * (W + 1), C) float32
        The images' integral images (see :meth:`add`).
    shape : (int, int)
        The images' size (H, W).
    """

    def __init__(self, kind, rows, shape):
        self.kind = kind
        self.rows = rows
        self.shape = shape

    @classmethod
    def empty(cls, kind, n, shape):
        channels = N_BINS if kind == "hog" else 1
        return cls(kind, np.empty((n, (shape[0] + 1) * (shape[1] + 1), channels), np.float32), shape)

    def add(self, i, source):
        """Store image ``i``'s source (a :class:`HogImage` or ``PatchImage`` of ``shape``)."""
        if source.shape != self.shape:
            raise ValueError(f"feature stack: image {i} is {source.shape}, expected {self.shape}")
        self.rows[i] = source._rows

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, rows):
        """The stack of the images ``rows`` (a slice: a view, no copy)."""
        return FeatureStack(self.kind, self.rows[rows], self.shape)

    def descriptors(self, points, cell_px=6, n_cells=4, eps=1e-6):
        """Descriptors ``(N, L, d)`` at points ``(N, L, 2)``, as each image's ``descriptors``."""
        cells = gather_cells(self.rows, self.shape, np.asarray(points, dtype=float), cell_px, n_cells)
        return FEATURES[self.kind].normalise(cells, eps)
