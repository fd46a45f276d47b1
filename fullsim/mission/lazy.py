"""Lazy public surfaces: a package exports names that are imported on first use.

In: a package's module name and ``{name: module}``.  Out: the package's ``__getattr__`` and
``__dir__`` (PEP 562), so that ``import fullsim`` stays cheap and the mission layer never pulls
in torch until a simulator is asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable, Callable]:
    """``(__getattr__, __dir__)`` for ``package`` exporting ``exports`` (name → module)."""

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(exports[name]), name)

    def __dir__() -> list[str]:
        return sorted(exports)

    return __getattr__, __dir__
