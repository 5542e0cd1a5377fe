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
    if _truncated_jpeg(path):
        raise InputError(f"{path} is a truncated JPEG file (its data stops before the image's end): "
                         "copy or download it again")
    image = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None:
        raise InputError(f"cannot read {path} as an image (OpenCV reads PNG, JPEG, TIFF, BMP, ...)")
    return image


def _truncated_jpeg(path: str) -> bool:
    """Whether the file is a JPEG whose end-of-image marker is missing after its first
    scan (OpenCV decodes such a file, grey below where the data stops, with a warning on
    stderr only). Inside a scan a 0xFF byte is followed by 0x00 or a restart marker, so
    the end marker cannot occur there by chance."""
    with open(path, "rb") as file:
        data = file.read()
    return data[:2] == b"\xff\xd8" and data.rfind(b"\xff\xd9") < data.find(b"\xff\xda")
