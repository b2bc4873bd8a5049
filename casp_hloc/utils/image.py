"""Image rules: which files are images, how they are decoded and written, and the network input
size.

Pixel centres are at integer coordinates (see :mod:`casp_hloc.utils.pixels`).
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from . import io

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
NETWORK_FACTOR = 32  # each network input side is a multiple of this
MIN_NETWORK_SIDE = 64  # smallest network input side CasP accepts


def is_image_file(path: str | Path) -> bool:
    """Whether ``path`` names an image by its extension (case-insensitive)."""
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


def list_images(image_dir: str | Path) -> list[str]:
    """Sorted relative POSIX names of the image files below ``image_dir`` (recursive)."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image directory does not exist: {image_dir}")
    names = sorted(p.relative_to(image_dir).as_posix() for p in image_dir.rglob("*")
                   if p.is_file() and is_image_file(p))
    if not names:
        raise ValueError(f"No images ({', '.join(IMAGE_EXTENSIONS)}) found in {image_dir}")
    return names


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as stored, ignoring any EXIF orientation (as COLMAP does, so sizes match the
    intrinsics lists and models; hloc's reader lets OpenCV apply it). Raises naming the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Image does not exist: {path}")
    io.check_regular(path, "image")
    data = np.fromfile(str(path), np.uint8)
    if data[:3].tobytes() == _JPEG_SOI and not jpeg_is_complete(data.tobytes()):
        raise ValueError(f"Cannot read image (truncated JPEG: the end-of-image marker is "
                         f"missing): {path}")
    mode = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    if data[:3].tobytes() == _JPEG_SOI:
        with libjpeg_messages() as messages:  # libjpeg reports damage only as warnings
            image = cv2.imdecode(data, mode | cv2.IMREAD_IGNORE_ORIENTATION)
        if messages:
            raise ValueError(f"Cannot read image (damaged JPEG data, libjpeg: "
                             f"{messages[0]!r}; re-save or replace the file): {path}")
    else:
        image = cv2.imdecode(data, mode | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise ValueError(f"Cannot read image (corrupt or unsupported format): {path}")
    if not grayscale:
        image = image[:, :, ::-1].copy()  # BGR -> RGB
    return image


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image as :func:`read_image` decodes it: a PNG's from its
    header (no decoding: cheap for the thousands of frames of a video dataset), any other
    format by decoding it. Raises naming the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Image does not exist: {path}")
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head[:8] == _PNG_SIGNATURE:
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise ValueError(f"Cannot read image (truncated or malformed PNG header): {path}")
        width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if width <= 0 or height <= 0:
            raise ValueError(f"Cannot read image (PNG header gives size {width}x{height}): {path}")
        return width, height
    height, width = read_image(path, grayscale=True).shape[:2]
    return width, height


_JPEG_SOI = b"\xff\xd8\xff"
_LIBJPEG_DAMAGE = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid JPEG file",
                   "Bogus", "Huffman", "Not a JPEG file")


@contextlib.contextmanager
def libjpeg_messages() -> Iterator[list[str]]:
    """Collect the damage warnings libjpeg writes to the process's stderr (fd 2) while the
    block runs (OpenCV decodes a damaged JPEG, e.g. with a zeroed block or a truncated scan
    closed by an end marker, with only such a warning); any other text written meanwhile is
    passed on to stderr unchanged."""
    found: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield found
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            text = capture.read().decode("utf-8", "replace")
        other = []
        for line in text.splitlines():
            (found if any(k in line for k in _LIBJPEG_DAMAGE) else other).append(line)
        if other:
            sys.stderr.write("\n".join(other) + "\n")


def write_image(path: str | Path, image: np.ndarray, jpeg_quality: int = 95, rgb: bool = False
                ) -> Path:
    """Encode ``image`` (BGR, or RGB with ``rgb``; grey also) by the extension of ``path`` (JPEG
    at ``jpeg_quality``) and write it atomically and durably (:mod:`casp_hloc.utils.io`)."""
    path = Path(path)
    jpeg = path.suffix.lower() in (".jpg", ".jpeg")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if jpeg else []
    pixels = image[:, :, ::-1] if rgb and image.ndim == 3 else image
    try:
        ok, data = cv2.imencode(path.suffix, np.ascontiguousarray(pixels), params)
    except cv2.error:  # no encoder for the extension
        ok = False
    if not ok:
        raise OSError(f"Could not write image {path} (unsupported extension?)")
    return io.write_bytes(path, data.tobytes())


def jpeg_is_complete(data: bytes) -> bool:
    """Whether a JPEG stream holds its end-of-image marker after the main image's first scan.

    libjpeg decodes a truncated file without an error (the missing part comes out grey). The
    marker segments before the first start-of-scan (SOS) carry their lengths and are skipped
    (EXIF thumbnails inside APP1 end with their own EOI, which must not count); inside
    entropy-coded data a 0xFF byte is always followed by 0x00 or a restart marker, so an EOI
    (FF D9) found after the SOS can only be a real marker.
    """
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return False  # not a marker where one must be: corrupt
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xD9:
            return False  # EOI before any scan: no image data
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            pos += 2
            continue
        length = (data[pos + 2] << 8) | data[pos + 3]
        if marker == 0xDA:  # SOS: the scan data follows its header
            return data.find(b"\xff\xd9", pos + 2 + length) >= 0
        pos += 2 + length
    return False


def to_gray_float(image: np.ndarray) -> np.ndarray:
    """Any (H, W) / (H, W, 1|3|4) uint8 or float image -> (H, W) float32 gray in [0, 1]."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3:
        if image.shape[2] == 4:
            image = image[:, :, :3]
        if image.shape[2] != 3:
            raise ValueError(f"Unsupported image shape {image.shape}; expected (H,W) or (H,W,3)")
        if image.dtype == np.uint8:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        else:
            image = image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    if image.ndim != 2:
        raise ValueError(f"Unsupported image shape {image.shape}; expected (H,W) or (H,W,3)")
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    image = image.astype(np.float32)
    if image.size and image.max() > 1.0 + 1e-3:
        raise ValueError("Float images must be in [0, 1] (got values above 1)")
    return image


def network_size(width: int, height: int, resize_max: int | None, factor: int = NETWORK_FACTOR,
                 resize_force: bool = False) -> tuple[int, int]:
    """Size (W, H) fed to the network: long side scaled to ``resize_max`` (only down unless
    ``resize_force``), then each side floored to a multiple of ``factor`` (official rule)."""
    k = 1.0
    if resize_max is not None and (resize_force or max(width, height) > resize_max):
        k = resize_max / max(width, height)
    new_w = int(round(width * k)) // factor * factor
    new_h = int(round(height * k)) // factor * factor
    return new_w, new_h


def fits_network(size: tuple[int, int], max_side: int) -> bool:
    """Whether a network input of ``size`` (W, H) has every side in
    [``MIN_NETWORK_SIDE``, ``max_side``]."""
    return min(size) >= MIN_NETWORK_SIDE and max(size) <= max_side


def resize_gray(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 -> resized (h, w) float32 with the interpolation appropriate for the scale."""
    w, h = size
    if (image.shape[1], image.shape[0]) == (w, h):
        return image
    shrink = w < image.shape[1] or h < image.shape[0]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)
