"""PNG encoding with zlib and struct alone (no imaging library, no torch)."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from mdcore.atomic import atomic_write_bytes
from mdcore.errors import MdError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type (grey, RGB, RGBA)


def to_uint8(image) -> np.ndarray:
    """uint8 pixels from floats in [0, 1] (clipped) or from uint8; numpy or torch."""
    if hasattr(image, "detach"):  # a torch tensor, converted without importing torch here
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def encode_png(image) -> bytes:
    """PNG bytes of an [H, W] grey, [H, W, 3] RGB or [H, W, 4] RGBA image (8 bits per channel).

    :param image: floats in [0, 1] or uint8.
    """
    pixels = to_uint8(image)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.ndim != 3 or pixels.shape[2] not in _COLOUR_TYPES or 0 in pixels.shape:
        raise MdError(f"cannot write an image of shape {list(pixels.shape)}: need [H, W, 1|3|4]")
    height, width, channels = pixels.shape
    rows = np.concatenate(  # filter type 0 (none) before every row
        [np.zeros((height, 1), np.uint8), pixels.reshape(height, width * channels)], axis=1
    )
    header = struct.pack(">IIBBBBB", width, height, 8, _COLOUR_TYPES[channels], 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(np.ascontiguousarray(rows).tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def write_png(path: str | os.PathLike, image) -> Path:
    """Write ``image`` (see :func:`encode_png`) to ``path`` atomically; parents are created.

    Concurrent writers of one path each use their own temp file, so a reader sees one whole
    image. :raises WriteError: naming the path and the fix.
    """
    return atomic_write_bytes(Path(path), encode_png(image))
