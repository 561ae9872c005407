"""The optional dependencies a verb needs, checked before it starts work.

A verb that needs an extra (``warehouse-stl[gen]``, …) calls :func:`require_extra` first, so
that an install without it (the consumer install, ``[hub]`` only) gets one line naming the
extra instead of a traceback from deep inside the generator or one of its worker processes.
"""

from __future__ import annotations

import importlib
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
    """Raise :class:`MissingExtraError` naming ``extra`` when one of ``modules`` cannot be
    imported.

    Args:
        extra: the ``warehouse-stl[...]`` extra that installs the modules.
        modules: top-level module names to import.
        purpose: what needs them, e.g. ``"building a corpus"``.
        instead: what works without them, appended as ``", or ..."`` when given.
    """
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            alternative = f", or {instead}" if instead else ""
            raise MissingExtraError(
                f"{purpose} needs the [{extra}] extra ({name} is not installed): "
                f"pip install 'warehouse-stl[{extra}]'{alternative}"
            ) from None
