"""The root of the project's exceptions.

Every public exception of ``schemas``, ``datagen``, ``loaders`` and ``models`` derives from
:class:`WarehouseSTLError`, most also from the builtin they were before (``ValueError``,
``RuntimeError``, ``OSError``), so ``except WarehouseSTLError`` catches any error the project
reports on purpose and lets a bug's exception through.
"""

from __future__ import annotations

import errno

__all__ = ["ConfigError", "DiskFullError", "WarehouseSTLError", "is_disk_full"]

#: The errnos of a device or a quota that has no room left.
_DISK_FULL = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})
_DISK_FULL_TEXT = ("No space left on device", "Disk quota exceeded")


class WarehouseSTLError(Exception):
    """An error the project reports on purpose: bad input, a damaged file, a failed transfer."""


class ConfigError(WarehouseSTLError, ValueError):
    """A configuration value is out of range or inconsistent with another one."""


class DiskFullError(WarehouseSTLError, OSError):
    """A write found no room on its device (``ENOSPC``) or in its quota (``EDQUOT``)."""


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc``, or an exception it was raised from, is a full disk or quota: an
    ``OSError`` with that errno, or a library's error (pyarrow, torch) that quotes it."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in _DISK_FULL:
            return True
        if any(text in str(current) for text in _DISK_FULL_TEXT):
            return True
        current = current.__cause__ or current.__context__
    return False
