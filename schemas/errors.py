"""The root of the project's exceptions.

Every public exception of ``schemas``, ``datagen``, ``loaders`` and ``models`` derives from
:class:`WarehouseSTLError`, most also from the builtin they were before (``ValueError``,
``RuntimeError``, ``OSError``), so ``except WarehouseSTLError`` catches any error the project
reports on purpose and lets a bug's exception through.
"""

from __future__ import annotations

__all__ = ["ConfigError", "WarehouseSTLError"]


class WarehouseSTLError(Exception):
    """An error the project reports on purpose: bad input, a damaged file, a failed transfer."""


class ConfigError(WarehouseSTLError, ValueError):
    """A configuration value is out of range or inconsistent with another one."""
