"""A tracker's input: a video file (OpenCV) or a directory of image frames, all of one size."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from d3dmm.io.image_io import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
IGNORED = (".lock",)


class FrameSource:
    """The frames of ``path``: ``len()``, ``size`` (W, H) and :meth:`frames`.

    Parameters
    ----------
    path : str or Path
        A video file OpenCV can open, or a directory of images (taken in name order; hidden
        files are ignored).

    Raises
    ------
    ValueError
        Naming the path: missing, a video OpenCV cannot open or that holds no frame, a
        directory without images or with files that are not images.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise ValueError(f"{self.path}: no such video file or frame directory")
        if self.path.is_dir():
            files = sorted(p for p in self.path.iterdir() if not p.name.startswith("."))
            others = [p.name for p in files if p.suffix.lower() not in IMAGE_SUFFIXES or not p.is_file()]
            if others:
                raise ValueError(f"{self.path}: not image files: {', '.join(others[:5])}"
                                 f"{' ...' if len(others) > 5 else ''} (a frame directory holds images only: "
                                 f"{', '.join(IMAGE_SUFFIXES)})")
            if not files:
                raise ValueError(f"{self.path}: no image frames in the directory")
            self.files = files
            self.names = [p.name for p in files]
            first = read_image(files[0])
            self.size = (first.shape[1], first.shape[0])
        else:
            import cv2

            capture = cv2.VideoCapture(str(self.path))
            ok, frame = capture.read() if capture.isOpened() else (False, None)
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
            self.fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
            capture.release()
            if not ok:
                raise ValueError(f"{self.path}: not a video OpenCV can open (or it holds no frame); give a video "
                                 "file or a directory of image frames")
            self.files = None
            self.size = (frame.shape[1], frame.shape[0])
            self._count = count
            self.names = None

    def __len__(self):
        return len(self.files) if self.files is not None else self._count

    def frames(self, start=0):
        """Yield ``(index, (H, W, 3) or (H, W) uint8)`` from frame ``start`` on.

        Raises
        ------
        ValueError
            For a frame of another size than the first, naming it.
        """
        if self.files is not None:
            for i in range(start, len(self.files)):
                image = read_image(self.files[i])
                yield i, self._check(image, self.files[i].name)
            return
        import cv2

        capture = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, frame = capture.read()
                if not ok:
                    return
                if i >= start:
                    yield i, self._check(np.ascontiguousarray(frame[..., ::-1]), f"frame {i}")
                i += 1
        finally:
            capture.release()

    def _check(self, image, name):
        if (image.shape[1], image.shape[0]) != self.size:
            raise ValueError(f"{self.path}: {name} is {image.shape[1]}x{image.shape[0]} px, the first frame "
                             f"{self.size[0]}x{self.size[1]}; every frame must have one size")
        return image
