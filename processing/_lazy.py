"""Lazy exports for a package: names resolved on first use, so importing the package is cheap.

``attach(__name__, {"name": "module.path:attr"})`` returns ``__getattr__``, ``__dir__`` and
``__all__`` for the package's namespace (PEP 562). An exported name never shadows a submodule of
the same package (``from package import submodule`` keeps meaning the module).
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping


def attach(package: str, exports: Mapping[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]], list[str]]:
    names = sorted(exports)

    def __getattr__(name: str) -> object:
        target = exports.get(name)
        if target is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attr = target.partition(":")
        value = getattr(importlib.import_module(module), attr or name)
        globals_of_package = importlib.import_module(package).__dict__
        globals_of_package[name] = value  # the next lookup is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(names) | set(importlib.import_module(package).__dict__))

    return __getattr__, __dir__, names
