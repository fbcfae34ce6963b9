"""The edge package's walls, read from the code (ast), not from a running import.

What DESIGN.md says of the layers: dependencies point one way (no import cycle between
the packages of firmware_py/guidelube); the pure core imports nothing of io, state, mqtt
or the controller; state knows no network (no mqtt); io does not condition signals (it
imports nothing of the core); and no class is a room of its own over 450 lines.

Every import counts: at module level, inside functions (lazy ones) and under
TYPE_CHECKING, because each is a dependency a reader has to follow.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "firmware_py" / "guidelube"
MAX_CLASS_LINES = 450


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> Iterator[tuple[str, int]]:
    """The guidelube modules `name` imports, each with its line."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("guidelube"):
                    yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("guidelube"):
                continue
            yield mod, node.lineno
            for alias in node.names:  # `from guidelube import state`: the module itself
                if f"{mod}.{alias.name}" in MODULES:
                    yield f"{mod}.{alias.name}", node.lineno


def package(module: str) -> str:
    """The room a module lives in: guidelube.controller.loop -> controller; a module of
    the ground floor (guidelube.signals) is its own room."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _edges() -> dict[tuple[str, str], list[str]]:
    """(from package, to package) -> where ("file:line imports module")."""
    edges: dict[tuple[str, str], list[str]] = {}
    for name, path in MODULES.items():
        for mod, line in _imports(name, path):
            a, b = package(name), package(mod)
            if a != b and b != "guidelube":
                where = f"{path.relative_to(ROOT.parent)}:{line} imports {mod}"
                edges.setdefault((a, b), []).append(where)
    return edges


EDGES = _edges()


def _cycles(edges: dict[tuple[str, str], list[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one package (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _explain(group: list[str]) -> str:
    return "; ".join(w for (a, b), where in sorted(EDGES.items())
                     if a in group and b in group for w in where[:2])


def _forbidden(src: str, *targets: str) -> list[str]:
    return [w for (a, b), where in sorted(EDGES.items())
            if a == src and b in targets for w in where]


def test_the_reader_sees_the_imports_it_must_judge():
    # the graph is not empty by accident: the controller imports the core, mqtt the
    # controller's command contract, and a lazy import inside a function is seen too
    assert ("controller", "core") in EDGES
    assert ("mqtt", "controller") in EDGES
    assert any("commands/run.py" in w for w in EDGES[("commands", "controller")])


def test_a_cycle_is_found_where_there_is_one():
    fake = {("a", "b"): ["a->b"], ("b", "c"): ["b->c"], ("c", "a"): ["c->a"],
            ("c", "d"): ["c->d"]}
    assert _cycles(fake) == [["a", "b", "c"]]


def test_no_import_cycle_between_the_packages():
    groups = _cycles(EDGES)
    assert groups == [], "import cycles: " + " | ".join(
        f"{g}: {_explain(g)}" for g in groups)


def test_the_core_imports_nothing_of_io_state_mqtt_or_the_controller():
    assert _forbidden("core", "io", "state", "mqtt", "controller", "hmi", "commands") == []


def test_state_knows_no_network():
    assert _forbidden("state", "mqtt", "hmi", "controller") == []


def test_the_controller_depends_on_no_network_package():
    # the command contract (controller/api.py, commands.py) is MQTT-free; the link uses it
    assert _forbidden("controller", "mqtt", "hmi", "sparkplug", "scada") == []


def test_io_does_not_condition_signals():
    assert _forbidden("io", "core", "controller") == []


def _classes() -> Iterator[tuple[str, int]]:
    for path in MODULES.values():
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                assert node.end_lineno is not None
                yield (f"{path.relative_to(ROOT.parent)}:{node.lineno} {node.name}",
                       node.end_lineno - node.lineno + 1)


def test_no_class_over_450_lines():
    big = [f"{where}: {n} lines" for where, n in _classes() if n > MAX_CLASS_LINES]
    assert big == []


def test_the_controller_is_a_facade_of_at_most_450_lines():
    sizes = dict(_classes())
    [(where, n)] = [(w, n) for w, n in sizes.items() if w.endswith(" Controller")]
    assert "controller/loop.py" in where and n <= MAX_CLASS_LINES
