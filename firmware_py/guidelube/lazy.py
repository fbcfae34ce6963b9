"""A module imported on first use: numpy stays out of the controller process until a batch
evaluation (or a tool) needs it; the box's once-per-cycle path is plain math.

    np = lazy_import("numpy", globals(), "np")

binds `np` to a stand-in; the first attribute read imports numpy and rebinds the name in
that namespace to the real module, so later reads cost nothing extra. Type checkers see
the real import under TYPE_CHECKING.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import sys
import threading
import types
from typing import Any


class _LazyModule(types.ModuleType):
    def __init__(self, name: str, namespace: dict[str, Any], alias: str) -> None:
        super().__init__(name)
        self.__dict__["_lazy_target"] = (name, namespace, alias)

    def __getattr__(self, attr: str) -> Any:
        name, namespace, alias = self.__dict__["_lazy_target"]
        module = importlib.import_module(name)
        if namespace.get(alias) is self:
            namespace[alias] = module
        return getattr(module, attr)


def lazy_import(name: str, namespace: dict[str, Any], alias: str) -> Any:
    """A stand-in for module `name`, bound as `alias` in `namespace` (see the module doc)."""
    return _LazyModule(name, namespace, alias)


class _DeferredModule(types.ModuleType):
    """sys.modules' stand-in for a module nobody has used yet (see defer_import)."""

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__") and attr.endswith("__"):
            # probing imports nothing: inspect.getmodule reads every module's __file__, the
            # import system `from m import f` reads __path__ (a package's is set)
            raise AttributeError(attr)
        return getattr(_load_deferred(self), attr)


_deferred_lock = threading.Lock()


def _load_deferred(stub: _DeferredModule) -> types.ModuleType:
    name = stub.__name__
    with _deferred_lock:
        if sys.modules.get(name) is stub:
            del sys.modules[name]
        # the real module: in sys.modules and as its package's attribute from now on
        return importlib.import_module(name)


def _forwarder(stub: _DeferredModule, attr: str) -> Any:
    def forward(*args: Any, **kwargs: Any) -> Any:
        return getattr(_load_deferred(stub), attr)(*args, **kwargs)

    forward.__name__ = forward.__qualname__ = attr
    return forward


def defer_import(name: str, functions: tuple[str, ...] = ()) -> bool:
    """Put a stand-in for module `name` in sys.modules (and on its package), unless it is
    imported already (then False): a later `import name` gets the stand-in, and the first
    attribute read imports the real module, which replaces the stand-in. `from name import
    f` reads the attribute at once, so it imports the real module; for the `functions` named
    here it binds a forwarder instead, which imports the real module when first called.

    For a library that imports a module at its top only to use it in a rare path
    (pydantic's plugin loader and importlib.metadata: the controller disables plugins)."""
    if name in sys.modules:
        return False
    stub = _DeferredModule(name)
    parent, _, child = name.rpartition(".")
    spec = importlib.machinery.PathFinder.find_spec(
        child, importlib.import_module(parent).__path__ if parent else None)
    if spec is not None and spec.submodule_search_locations is not None:
        stub.__path__ = list(spec.submodule_search_locations)  # its submodules import
    for attr in functions:
        setattr(stub, attr, _forwarder(stub, attr))
    sys.modules[name] = stub
    if parent:
        setattr(importlib.import_module(parent), child, stub)
    return True
