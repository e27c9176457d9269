"""Reading photographs for fitting: any common file as uint8 grey or RGB, upright, bounded in size.

Pillow decodes; the size is read from the header and checked against ``MAX_PIXELS``
before any pixel is decoded (a small file can declare a huge image). The EXIF
orientation is applied, so a phone photo is upright. Modes become grey (``L``, ``LA``,
1-bit, 16- and 32-bit integer, float) or RGB (``RGB``, ``RGBA``, palette, ``CMYK``,
``YCbCr``...): alpha is dropped (the colour under it is kept), 16-bit grey is divided
by 257 (full scale to full scale), 32-bit integer and float greys by their own maximum.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from d3dmm.io.fileio import check_regular_file

# 100 megapixels (a 12000 x 8000 photo): about 300 MB decoded as RGB.
MAX_PIXELS = 100_000_000


def check_image_file(path, max_pixels=MAX_PIXELS):
    """Check an image file from its header only (no pixel decoded): readable, at most ``max_pixels``.

    Returns
    -------
    (width, height) : int

    Raises
    ------
    ValueError
        Naming the file (see :func:`read_image`).
    """
    from PIL import Image

    path = Path(path)
    if path.exists():  # a FIFO would block Pillow's open, a device never end
        check_regular_file(path, "an image file")
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise ValueError(f"{path}: not a readable image (no such file)") from None
    except Exception as exc:  # noqa: BLE001 - Pillow's decoders raise many kinds on corrupt bytes
        raise ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = previous
    if w * h > max_pixels:
        raise ValueError(f"{path}: {w}x{h} px exceeds the limit of {max_pixels} pixels (raise it with --max-pixels)")
    return w, h


def read_image(path, max_pixels=MAX_PIXELS, checked=False):
    """Read an image file for fitting.

    Parameters
    ----------
    path : str or Path
    max_pixels : int
        Refuse images declaring more pixels than this (checked from the header).
    checked : bool
        The file's header already passed :func:`check_image_file` with this ``max_pixels``,
        which is then not read for it again.

    Returns
    -------
    (H, W) or (H, W, 3) uint8

    Raises
    ------
    ValueError
        Naming the file: not an image, truncated or corrupt, too large, too small.
    """
    from PIL import Image, ImageOps

    path = Path(path)
    if not checked:
        check_image_file(path, max_pixels)
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # our own limit, checked from the header above
    try:
        with Image.open(path) as im:
            im.load()
            im = ImageOps.exif_transpose(im)
            array = _to_uint8(im)
    except ValueError as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: not a readable image ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - truncated or corrupt data: Pillow raises OSError, SyntaxError, ...
        raise ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = previous
    if min(array.shape[:2]) < 8:
        raise ValueError(f"{path}: image too small ({array.shape[1]}x{array.shape[0]} px; at least 8x8)")
    return array


def _to_uint8(im):
    if im.mode in ("1", "L"):
        return np.asarray(im.convert("L"))
    if im.mode in ("LA", "La"):
        return np.asarray(im.getchannel("L"))
    if im.mode.startswith("I;16"):
        return np.rint(np.asarray(im, dtype=np.float64) / 257.0).astype(np.uint8)  # 65535 -> 255
    if im.mode in ("I", "F"):
        grey = np.asarray(im, dtype=np.float64)
        top = grey.max()
        return np.zeros(grey.shape, np.uint8) if top <= 0 else np.rint(np.clip(grey, 0, None) / top * 255).astype(np.uint8)
    return np.asarray(im.convert("RGB"))
