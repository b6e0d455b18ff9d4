"""Rendered images out: 8-bit RGB PNG (zlib only) and float .npy, atomically and durably.

The render and demo commands write these files; the HTML report inlines `png_bytes`.
"""

from __future__ import annotations

import io
import os
import struct
import zlib

import numpy as np

from ghap_jax.io._common import write_bytes_atomic


def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) float image in [0, 1] (clipped) as 8-bit RGB PNG bytes."""
    img = np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"png_bytes expects an (H, W, 3) image, got shape {img.shape}")
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))  # filter 0 on every row

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3) float image in [0, 1] as an 8-bit RGB PNG, atomically."""
    write_bytes_atomic(path, png_bytes(image))


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write an array as a NumPy .npy file, atomically."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    write_bytes_atomic(path, buffer.getvalue())
