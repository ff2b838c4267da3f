"""Lazy package exports (PEP 562): a package's public names load from their modules on first use.

``__getattr__, __dir__ = lazy_exports(__name__, _WHERE, __all__)`` in a package's
``__init__``, with ``_WHERE`` mapping each public name to the relative module that defines it
(tests/test_imports.py reads ``_WHERE`` as the package's imports). So ``import cds.explain.service``
loads what the service needs, not the training code and torch behind the package's other names.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence


def lazy_exports(package: str, where: Mapping[str, str], names: Sequence[str]) -> tuple[Callable, Callable]:
    """(``__getattr__``, ``__dir__``) for ``package``: each name is imported from ``where[name]``
    once, then kept in the package's namespace."""

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where[name], package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(names))

    return __getattr__, __dir__
