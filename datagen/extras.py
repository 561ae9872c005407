"""The optional dependencies a verb needs, checked before it starts work.

A verb that needs an extra (``warehouse-stl[gen]``, …) calls :func:`require_extra` first, so
that an install without it (the consumer install, ``[hub]`` only) gets one line naming the
extra instead of a traceback from deep inside the generator or one of its worker processes.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence

from schemas.errors import WarehouseSTLError

#: The modules the generator imports beyond the core, all installed by the ``[gen]`` extra.
GEN_MODULES = ("cv2", "trimesh", "ompl", "pybullet")
#: What decoding and checking episodes (``datagen verify``, and ``datagen publish`` before it
#: sends) imports beyond the core.
VERIFY_MODULES = ("cv2",)


class MissingExtraError(WarehouseSTLError, ImportError):
    """An optional dependency a verb needs is not installed."""


def require_extra(extra: str, modules: Sequence[str], purpose: str, instead: str = "") -> None:
    """Raise :class:`MissingExtraError` naming ``extra`` when one of ``modules`` is not installed.

    Args:
        extra: the ``warehouse-stl[...]`` extra that installs the modules.
        modules: top-level module names that must be installed.
        purpose: what needs them, e.g. ``"building a corpus"``.
        instead: what works without them, appended as ``", or ..."`` when given.
    """
    for name in modules:
        if not _installed(name):
            alternative = f", or {instead}" if instead else ""
            raise MissingExtraError(
                f"{purpose} needs the [{extra}] extra ({name} is not installed): "
                f"pip install 'warehouse-stl[{extra}]'{alternative}"
            ) from None


def _installed(name: str) -> bool:
    """Whether top-level module ``name`` can be found, without importing it: importing pybullet
    prints a banner, and the heavy modules would slow every verb's start."""
    if name in sys.modules:
        return sys.modules[name] is not None  # None: blocked on purpose
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False
