"""Two distributions from one repository: the edge package (the box) and the workstation
tools (tools/, guidelube-tools), built as wheels and sdists and installed apart."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tarfile
import zipfile
from email.parser import Parser
from importlib import metadata
from pathlib import Path

import guidelube
import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parent.parent
FORBIDDEN = {"scipy", "matplotlib", "scikit-fuzzy", "rich", "networkx", "psycopg"}
TOOL_COMMANDS = {"train", "sim", "fleet", "demo"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def runtime_closure() -> set[str]:
    """Every distribution the edge package's requirements pull in."""
    seen: set[str] = set()
    todo = [Requirement(r) for r in metadata.requires("guidelube") or []]
    todo = [r for r in todo if r.marker is None or r.marker.evaluate({"extra": ""})]
    while todo:
        req = todo.pop()
        name = _norm(req.name)
        if name in seen:
            continue
        seen.add(name)
        for r in metadata.requires(req.name) or []:
            sub = Requirement(r)
            if sub.marker is None or sub.marker.evaluate({"extra": ""}):
                todo.append(sub)
    return seen


def test_runtime_install_brings_no_scipy_matplotlib_or_scikit_fuzzy():
    closure = runtime_closure()
    assert {"numpy", "pymodbus", "paho-mqtt", "pydantic", "pyserial"} <= closure
    assert not closure & FORBIDDEN, closure & FORBIDDEN


# the optional extras DESIGN.md names, each for a separate process or an opt-in feature
EDGE_EXTRAS = {"sparkplug": {"protobuf"}, "opcua": {"asyncua", "defusedxml"},
               "mtconnect": {"defusedxml"}}


def test_edge_package_has_only_the_named_extras_and_no_tools_requirement():
    reqs = [Requirement(r) for r in metadata.requires("guidelube") or []]
    base = [r for r in reqs if r.marker is None]
    extras: dict[str, set[str]] = {}
    for r in reqs:
        if r.marker is not None:
            m = re.search(r'extra == "([^"]+)"', str(r.marker))
            assert m, str(r)
            extras.setdefault(m.group(1), set()).add(_norm(r.name))
    assert extras == EDGE_EXTRAS, extras
    assert not {_norm(r.name) for r in reqs} & (FORBIDDEN | {"guidelube-tools"})
    # the runtime itself pulls none of the extras' libraries
    assert not {_norm(r.name) for r in base} & {"protobuf", "asyncua", "defusedxml"}


def test_tools_distribution_declares_what_scikit_fuzzy_forgets_and_pins_the_edge_release():
    reqs = {_norm(Requirement(r).name): Requirement(r) for r in metadata.requires("guidelube-tools")}
    assert {"scikit-fuzzy", "scipy", "networkx", "packaging", "matplotlib", "rich"} <= set(reqs)
    assert str(reqs["guidelube"].specifier) == f"=={guidelube.__version__}"
    assert metadata.version("guidelube-tools") == guidelube.__version__


def test_tool_commands_come_from_the_entry_point_group():
    eps = {ep.name: ep.value for ep in metadata.entry_points(group="guidelube.commands")}
    assert set(eps) == TOOL_COMMANDS
    assert all(v.startswith("guidelube_tools.commands.") for v in eps.values())
    # the edge package's code never imports the tools package, not even by a string name
    pattern = re.compile(r"(import|from)\s+guidelube_tools|[\"']guidelube_tools[.\"']")
    for path in (REPO / "firmware_py").rglob("*.py"):
        assert not pattern.search(path.read_text("utf-8")), path


def test_cli_start_imports_no_workstation_library():
    code = (
        "import sys; from guidelube.cli import build_parser; build_parser(); "
        "bad = [m for m in ('scipy', 'matplotlib', 'skfuzzy', 'rich') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Wheels and sdists of both distributions, built as a packager would (isolated)."""
    out = tmp_path_factory.mktemp("dist")
    for src in (REPO, REPO / "tools"):
        subprocess.run([sys.executable, "-m", "build", "--sdist", "--wheel", "--outdir",
                        str(out), str(src)], check=True, capture_output=True, text=True,
                       timeout=300)
    found = {p.name: p for p in out.iterdir()}
    pick = {
        "edge_wheel": next(p for n, p in found.items() if n.startswith("guidelube-") and n.endswith(".whl")),
        "tools_wheel": next(p for n, p in found.items() if n.startswith("guidelube_tools-") and n.endswith(".whl")),
        "edge_sdist": next(p for n, p in found.items() if n.startswith("guidelube-") and n.endswith(".tar.gz")),
        "tools_sdist": next(p for n, p in found.items() if n.startswith("guidelube_tools-") and n.endswith(".tar.gz")),
    }
    return pick


def test_edge_wheel_carries_the_firmware_and_its_data_but_no_tools_module(built):
    names = zipfile.ZipFile(built["edge_wheel"]).namelist()
    assert not [n for n in names if n.startswith("guidelube_tools")], "tools code in the edge wheel"
    for needed in ("guidelube/cli.py", "guidelube/models/friction_default.json",
                   "guidelube/profiles/wago-750-352-lube.json", "guidelube/py.typed"):
        assert needed in names, needed
    meta = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    text = zipfile.ZipFile(built["edge_wheel"]).read(meta).decode()
    assert "guidelube = guidelube.cli:main" in text
    assert "guidelube.commands" not in text


def test_tools_wheel_carries_the_tools_their_data_and_the_command_entry_points(built):
    zf = zipfile.ZipFile(built["tools_wheel"])
    names = zf.namelist()
    assert not [n for n in names if n.startswith("guidelube/")], "firmware code in the tools wheel"
    for needed in ("guidelube_tools/commands/train.py", "guidelube_tools/sim/data/table_6_levels.csv",
                   "guidelube_tools/sim/data/table_4_6_friction.csv"):
        assert needed in names, needed
    ep = zf.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
    assert "[guidelube.commands]" in ep
    meta = Parser().parsestr(zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode())
    assert f"guidelube=={guidelube.__version__}" in meta.get_all("Requires-Dist")


def test_edge_sdist_carries_deploy_and_schemas_but_not_the_tools(built):
    names = tarfile.open(built["edge_sdist"]).getnames()
    rel = {n.split("/", 1)[1] for n in names if "/" in n}
    for needed in ("deploy/guidelube.service", "deploy/install.sh", "deploy/constraints.txt",
                   "schemas/config.schema.json", "schemas/fis.schema.json", "LICENSE"):
        assert needed in rel, needed
    assert not [n for n in rel if n.startswith(("tools/", "tests/"))]


@pytest.fixture(scope="module")
def wheelhouse(built, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What a workstation prepares for a cabinet without internet: the edge wheel and the
    wheels of its pinned dependencies, nothing of the tools."""
    wh = tmp_path_factory.mktemp("wheelhouse")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "-w", str(wh), "-c",
                    str(REPO / "deploy/constraints.txt"), str(built["edge_wheel"])],
                   check=True, capture_output=True, text=True, timeout=600)
    return wh


# an offline pip install into a new venv: 5 s on a quiet machine, past the suite's 120 s
# default on a loaded one (its own commands have their time-outs)
@pytest.mark.timeout(600)
def test_install_sh_wheelhouse_installs_the_box_offline_and_it_runs_without_the_tools(
        wheelhouse, tmp_path):
    root = tmp_path / "root"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    # no index reachable: a proxy that does not exist; --no-index must not need one
    env.update(PIP_INDEX_URL="http://127.0.0.1:9/simple", PIP_NO_CACHE_DIR="1")
    r = subprocess.run(["bash", str(REPO / "deploy/install.sh"), "--destdir", str(root),
                        "--wheelhouse", str(wheelhouse), "--python", sys.executable],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    venv = root / "opt/guidelube/venv"
    exe, py = venv / "bin/guidelube", venv / "bin/python"
    ok = subprocess.run([str(exe), "decide", "--friction", "520", "--current", "3.0",
                         "--dry-current", "3.0", "--json"], capture_output=True, text=True,
                        env=env, timeout=60, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert '"pri_s": 15' in ok.stdout.replace(".0", ""), ok.stdout
    pinned = dict(line.split("==") for line in (REPO / "deploy/constraints.txt").read_text().split()
                  if "==" in line)
    versions = subprocess.run([str(py), "-c", "import pymodbus, numpy; print(pymodbus.__version__, numpy.__version__)"],
                              capture_output=True, text=True, env=env, cwd=tmp_path).stdout.split()
    assert versions == [pinned["pymodbus"], pinned["numpy"]]
    no_tools = subprocess.run([str(py), "-c", "import guidelube_tools"], capture_output=True,
                              text=True, env=env, cwd=tmp_path)
    assert no_tools.returncode != 0
    train = subprocess.run([str(exe), "train", "--data", "x.csv"], capture_output=True, text=True,
                           env=env, timeout=60, cwd=tmp_path)
    assert train.returncode == 1, train.stderr  # what docs/install.md says
    assert train.stderr.strip().count("\n") == 0, train.stderr
    assert "guidelube-tools is not installed" in train.stderr
    assert "-m pip install ./tools" in train.stderr and str(venv) in train.stderr  # how
    assert "pip install guidelube-tools" not in train.stderr
    helptext = subprocess.run([str(exe), "--help"], capture_output=True, text=True, env=env,
                              timeout=60, cwd=tmp_path).stdout
    assert "train" in helptext and "not installed" in helptext


def test_install_sh_refuses_a_wheelhouse_without_the_guidelube_wheel(tmp_path):
    empty = tmp_path / "wh"
    empty.mkdir()
    r = subprocess.run(["bash", str(REPO / "deploy/install.sh"), "--destdir", str(tmp_path / "r"),
                        "--wheelhouse", str(empty)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "has no guidelube-*.whl" in r.stderr
    assert not (tmp_path / "r" / "opt").exists()


def test_edge_command_list_is_exactly_what_the_edge_modules_register():
    from guidelube.cli import EDGE_COMMANDS, TOOL_COMMANDS, build_parser

    assert set(build_parser(with_tools=False).guidelube_commands) == EDGE_COMMANDS
    assert set(build_parser().guidelube_commands) == EDGE_COMMANDS | set(TOOL_COMMANDS)


def test_every_constraint_pin_is_inside_the_edge_packages_declared_ranges():
    """deploy/constraints.txt pins exact versions; each must be one pyproject.toml allows
    (a stale pin outside a raised range would make install.sh fail on every box)."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    ranges = {canonicalize_name(r.name): r.specifier for r in map(Requirement, deps)}
    pins = dict(line.split("==") for line in (REPO / "deploy/constraints.txt").read_text().split()
                if "==" in line)
    for name, spec in ranges.items():
        pinned = {canonicalize_name(k): v for k, v in pins.items()}
        assert name in pinned, f"{name} is not pinned in deploy/constraints.txt"
        assert spec.contains(pinned[name]), f"{name}=={pinned[name]} is outside {spec}"


def test_tool_command_without_the_tools_exits_1_with_a_checkout_install_hint(
        monkeypatch, capsys):
    """The box install (no guidelube-tools): the exit code and the hint are what
    docs/install.md says, and the hint is one a user can follow (no index has the tools)."""
    import guidelube.cli as cli

    monkeypatch.setattr(cli, "_tool_entry_points", lambda: [])
    rc = cli.main(["train", "--data", "x.csv"])
    err = capsys.readouterr().err.strip()
    doc = " ".join((REPO / "docs/install.md").read_text().split())
    assert rc == 1 and "`fleet`, `demo`) exits 1 with one line" in doc
    assert err.count("\n") == 0
    assert f"{sys.executable} -m pip install ./tools" in err
    assert "pip install guidelube-tools" not in err and "pip install guidelube-tools" not in doc
    shown = err.replace(sys.executable, "/opt/guidelube/venv/bin/python")
    assert " ".join(shown.split()) in doc.replace("`", "")
