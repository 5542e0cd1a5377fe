"""Reading photos from files, with errors a user can act on."""

from __future__ import annotations

import os

import numpy as np

from .errors import InputError


def read_image(path) -> np.ndarray:
    """The image in a file, as OpenCV reads it: (H, W) gray or (H, W, 3|4) BGR(A).

    8- and 16-bit images keep their depth. Raises InputError for a missing file, a
    folder, or a file that is not an image OpenCV can decode.
    """
    import cv2

    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"no such image file: {path}")
    if os.path.isdir(path):
        raise InputError(f"{path} is a folder, not an image file")
    image = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None:
        raise InputError(f"cannot read {path} as an image (OpenCV reads PNG, JPEG, TIFF, BMP, ...)")
    return image
