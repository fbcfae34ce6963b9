"""guidelube.lazy.defer_import: a module in sys.modules that imports on first real use.

Each test runs in a fresh interpreter: the stand-in replaces a module in sys.modules."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_from_import_of_a_named_function_binds_a_forwarder_and_imports_nothing():
    out = _run("""
        import sys
        from guidelube.lazy import defer_import
        assert defer_import("importlib.metadata", functions=("entry_points",))
        from importlib.metadata import entry_points  # as pydantic's plugin loader does
        import importlib.metadata, inspect
        inspect.getmodule(inspect)  # reads every module's __file__: no import for that
        print(type(sys.modules["importlib.metadata"]).__name__,
              "importlib.metadata._meta" in sys.modules, "zipfile" in sys.modules)
        eps = entry_points(group="console_scripts")  # the first call imports the real one
        print(type(sys.modules["importlib.metadata"]).__name__, hasattr(eps, "select"))
    """)
    assert out.split("\n")[:2] == ["_DeferredModule False False", "module True"]


def test_the_first_attribute_read_gives_the_real_module_to_everyone():
    out = _run("""
        import importlib, sys
        from guidelube.lazy import defer_import
        defer_import("importlib.metadata")
        import importlib.metadata as early  # bound to the stand-in
        from importlib.metadata import PackageNotFoundError  # a class: the real one
        real = sys.modules["importlib.metadata"]
        print(type(real).__name__, importlib.metadata is real,
              PackageNotFoundError is real.PackageNotFoundError,
              early.version is real.version)
    """)
    assert out.strip() == "module True True True"


def test_a_submodule_imports_under_the_stand_in_and_an_imported_module_is_kept():
    out = _run("""
        import sys, json
        from guidelube.lazy import defer_import
        defer_import("importlib.metadata")
        import importlib.metadata._text  # the stand-in has the package's __path__
        print(type(sys.modules["importlib.metadata"]).__name__, defer_import("json"),
              sys.modules["json"] is json)
    """)
    assert out.strip() == "_DeferredModule False True"
