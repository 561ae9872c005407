"""Decoding of episode images: JPEGs by libjpeg-turbo (``simplejpeg``), at a reduced DCT
scale when the output is small enough, other formats (PNG) by OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

from schemas.jpeg import jpeg_size

__all__ = ["REDUCTION_FACTORS", "decode_rgb", "reduction_factor"]


#: Reduced-size decoding factors of libjpeg's DCT scaling, largest first.
REDUCTION_FACTORS = (8, 4, 2)


def reduction_factor(stored: tuple[int, int], size: tuple[int, int]) -> int:
    """The largest of :data:`REDUCTION_FACTORS` by which a ``stored`` (H, W) JPEG may be
    decoded before the area resize to ``size``: the reduced image must still be at least
    ``size`` in both dimensions. 1 when none fits (no reduced decoding)."""
    for f in REDUCTION_FACTORS:
        if size[0] * f <= stored[0] and size[1] * f <= stored[1]:
            return f
    return 1


def decode_rgb(
    data: bytes | memoryview,
    factor: int = 1,
    *,
    out: np.ndarray | None = None,
    stored: tuple[int, int] | None = None,
) -> np.ndarray:
    """RGB ``[h, w, 3]`` uint8 pixels of one encoded image; a JPEG is decoded at ``1/factor``
    scale (a DCT-domain reduction: ``h = ceil(height / factor)``).

    JPEGs are decoded by libjpeg-turbo through ``simplejpeg``, into ``out`` when given (a
    C-contiguous array of exactly the decoded shape), else into a new array: the same pixels as
    ``cv2.imdecode``. ``stored`` is the JPEG's ``(height, width)`` when
    the caller already has it. Other formats (PNG) go through ``cv2.imdecode`` at full size.
    Raises ``ValueError`` for data that does not decode.
    """
    if stored is None:
        stored = jpeg_size(data)
    if stored is not None:
        h, w = -(-stored[0] // factor), -(-stored[1] // factor)
        if out is not None and (out.shape != (h, w, 3) or not out.flags.c_contiguous):
            raise ValueError(f"output {out.shape} does not fit the decoded {(h, w, 3)}")
        return simplejpeg.decode_jpeg(
            data, "RGB", min_height=h, min_width=w, min_factor=factor, buffer=out
        )
    if factor != 1:
        raise ValueError("reduced decoding needs a JPEG")
    try:
        pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    except cv2.error as exc:
        raise ValueError(str(exc)) from exc
    if pixels is None or pixels.ndim != 3:
        raise ValueError("not a decodable image")
    if out is not None:
        if out.shape != pixels.shape:
            raise ValueError(f"output {out.shape} does not fit the decoded {pixels.shape}")
        out[...] = pixels
        return out
    return pixels
