"""Decoding of episode images: JPEGs by libjpeg-turbo (``simplejpeg``), at a reduced DCT
scale when the output is small enough, other formats (PNG) by OpenCV."""

from __future__ import annotations

from typing import Any

import numpy as np

from schemas.jpeg import jpeg_size

__all__ = ["REDUCTION_FACTORS", "decode_rgb", "opencv", "reduction_factor"]

_MODULES: dict[str, Any] = {}


def _imported(module: str, package: str, purpose: str) -> Any:
    """``module``, or an ImportError that says which package to install for ``purpose``
    (looked up once: this runs for every decoded image)."""
    found = _MODULES.get(module)
    if found is not None:
        return found
    import importlib

    try:
        found = _MODULES[module] = importlib.import_module(module)
    except ImportError:  # pragma: no cover - exercised only without the package
        raise ImportError(f"{purpose} needs {package}: pip install {package}") from None
    return found


def opencv() -> Any:
    """The ``cv2`` module (OpenCV), or an ImportError that says what to install."""
    return _imported("cv2", "opencv-python-headless", "decoding episode images")


def _simplejpeg() -> Any:
    return _imported("simplejpeg", "simplejpeg", "decoding episode JPEGs")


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
        return _simplejpeg().decode_jpeg(
            data, "RGB", min_height=h, min_width=w, min_factor=factor, buffer=out
        )
    if factor != 1:
        raise ValueError("reduced decoding needs a JPEG")
    cv2 = opencv()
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
