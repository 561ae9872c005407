"""JPEG headers read without decoding: the frame size of a JPEG byte string.

Pure Python over the marker segments before the first scan, so readers can check an image
against its camera's calibration (and pick a reduced decoding scale) before any pixel is
decoded.
"""

from __future__ import annotations

import struct

__all__ = ["JPEG_MAGIC", "jpeg_size"]

#: The first bytes of every JPEG file: start of image, then the next marker's 0xFF.
JPEG_MAGIC = b"\xff\xd8\xff"
# JPEG start-of-frame markers (baseline, progressive, lossless, ...): 0xC0..0xCF but not
# DHT (0xC4), JPG (0xC8) and DAC (0xCC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_BE16 = struct.Struct(">H")


def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """The ``(height, width)`` of the frame header of JPEG ``data``.

    Args:
        data: the bytes of an encoded image.

    Returns:
        ``(height, width)`` from the first start-of-frame segment; None for other formats
        and for a JPEG whose header ends, or whose scan starts, before a frame header.
    """
    if bytes(data[:3]) != JPEG_MAGIC:
        return None
    at, n = 2, len(data)
    while at + 9 <= n:
        if data[at] != 0xFF:
            return None
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if marker in _SOF_MARKERS:
            (h,) = _BE16.unpack_from(data, at + 5)
            (w,) = _BE16.unpack_from(data, at + 7)
            return (h, w) if h > 0 and w > 0 else None
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        (length,) = _BE16.unpack_from(data, at + 2)
        at += 2 + length
    return None
