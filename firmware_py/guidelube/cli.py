"""The `guidelube` console script: one argparse tree, each command registered by its module.

Registration modules import only argparse and light parts of the package, so that
`guidelube --help` and the controller start fast; a command's heavy imports happen in its
handler. Errors a user can cause print one line on stderr and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from importlib import metadata

# guidelube uses no pydantic plugin; without this pydantic scans every installed
# distribution's entry points for one when the first model is built (start-up on a Pi).
# A caller's own setting wins.
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")

from guidelube import __version__  # noqa: E402
from guidelube.errors import GuidelubeError, tools_install_hint  # noqa: E402

# Each module defines register(subparsers) and sets `func` on its parsers.
COMMAND_MODULES: tuple[str, ...] = (
    "guidelube.commands.decide",
    "guidelube.commands.config_cmd",
    "guidelube.commands.fis",
    "guidelube.commands.io",
    "guidelube.commands.run",
    "guidelube.commands.cnc",
)
# Workstation commands come from the guidelube-tools distribution through this entry-point
# group (name = command, value = a module with register(subparsers)); the box does not
# install it, so the edge package never imports guidelube_tools by name.
TOOL_COMMAND_GROUP = "guidelube.commands"
TOOL_COMMANDS: dict[str, str] = {
    "train": "train an ANFIS model",
    "sim": "simulated lathe serving Modbus",
    "fleet": "fleet status, oil reports, model roll-out",
    "demo": "simulated lathe + controller, fast clock",
}


def fatal(text: str) -> None:
    """A command's last word on stderr, one line; at journald priority 3 (err) when stderr
    is the service's journal stream, so `journalctl -u guidelube -p err` shows why a start
    failed (without the prefix journald files every line at 6, info)."""
    from guidelube.logsetup import stream_is_journal

    prefix = "<3>" if stream_is_journal(sys.stderr) else ""
    print(prefix + text.replace("\n", " "), file=sys.stderr)


class _Parser(argparse.ArgumentParser):
    """argparse, whose usage errors are fatal lines like every other (priority 3 under the
    journal)."""

    def error(self, message: str) -> Any:
        from guidelube.logsetup import stream_is_journal

        if stream_is_journal(sys.stderr):
            fatal(f"{self.prog}: error: {message}")
            sys.exit(2)
        super().error(message)


def command_names(parser: argparse.ArgumentParser) -> list[str]:
    """The top-level commands that build_parser() registered."""
    return list(getattr(parser, "guidelube_commands", []))


def _tool_entry_points() -> list[metadata.EntryPoint]:
    from importlib import metadata  # only when the tools are asked for: it costs start-up

    return sorted(metadata.entry_points(group=TOOL_COMMAND_GROUP), key=lambda ep: ep.name)


class MissingToolsError(GuidelubeError):
    """A workstation command on an install without the tools: exit 1 (docs/install.md)."""

    exit_code = 1


def _missing_tool(name: str, why: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        raise MissingToolsError(f"'guidelube {name}' is a workstation tool: {why}")
    return run


def _register_missing_tool(sub: Any, name: str, why: str) -> None:
    p = sub.add_parser(name, help=f"{TOOL_COMMANDS.get(name, name)} (tools: not installed)",
                       add_help=False, description=why)
    p.set_defaults(func=_missing_tool(name, why), takes_any_arguments=True)


def _innermost(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The (sub)parser of the command the user named, however deep (`fleet status`)."""
    while True:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                chosen = getattr(args, action.dest, None) if action.dest else None
                if isinstance(chosen, str) and chosen in action.choices:
                    parser = action.choices[chosen]
                    break
        else:
            return parser


# the top-level commands the edge modules above register (tests/test_packaging.py checks)
EDGE_COMMANDS = frozenset({"decide", "friction", "config", "fis", "io", "pump", "run", "status",
                           "export", "cnc"})
# `guidelube run ...` (the service) registers only the module of `run`: the other commands'
# modules (and what they import) never load in the controller process.
RUN_MODULE = "guidelube.commands.run"


def _defer_metadata() -> None:
    """importlib.metadata (with email, zipfile, csv, importlib.resources: 1.5 MiB of the
    controller's RSS, measured) stays out of the controller until something uses it. Only
    pydantic's plugin loader imports it there, at the first validator build, for
    entry_points(), which PYDANTIC_DISABLE_PLUGINS=__all__ above never calls."""
    from guidelube.lazy import defer_import

    defer_import("importlib.metadata", functions=("entry_points",))


def build_parser(*, with_tools: bool = True, modules: Sequence[str] = COMMAND_MODULES,
                 tool: str | None = None) -> argparse.ArgumentParser:
    """The whole command tree; with_tools=False leaves the workstation commands out (the
    box's own commands need no scan of the installed distributions' entry points),
    `modules` narrows the edge commands to those modules' (main() does, for `run`) and
    `tool` the workstation commands to that one (main() does, for `guidelube train ...`)."""
    parser = _Parser(
        prog="guidelube",
        description="Friction-aware lubrication of CNC linear guideways.",
    )
    parser.add_argument("--version", action="version", version=f"guidelube {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in modules:
        importlib.import_module(name).register(sub)
    for ep in _tool_entry_points() if with_tools else ():
        if ep.name in sub.choices or (tool is not None and ep.name != tool):
            continue  # an edge command is never shadowed by a plug-in
        try:
            module = ep.load()
            module.register(sub)
        except Exception as exc:  # a broken tools install must not take the box's CLI down
            if ep.name not in sub.choices:
                _register_missing_tool(
                    sub, ep.name,
                    f"its module {ep.value} does not load ({type(exc).__name__}: {exc}); "
                    f"reinstall them {tools_install_hint()}")
    for name in TOOL_COMMANDS if with_tools else ():
        if name not in sub.choices and tool in (None, name):
            _register_missing_tool(
                sub, name, f"guidelube-tools is not installed; install it {tools_install_hint()}")
    parser.guidelube_commands = list(sub.choices)  # type: ignore[attr-defined]
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    first = next((w for w in words if not w.startswith("-")), None)
    if words[:1] == ["run"]:
        # the controller: only its own command (a top-level option before it, such as
        # `guidelube -h run`, gets the whole tree as before)
        _defer_metadata()
        parser = build_parser(with_tools=False, modules=(RUN_MODULE,))
    elif words[:1] == [first] and first in TOOL_COMMANDS:
        # a workstation command (`guidelube train ...`): that command only, none of the
        # box's modules nor the other tools' (a tenth of a default 48-row training's CPU)
        parser = build_parser(with_tools=True, modules=(), tool=first)
    else:
        # `guidelube status` starts faster without the entry-point scan; --help lists all
        parser = build_parser(with_tools=first not in EDGE_COMMANDS)
    args, unknown = parser.parse_known_args(words)
    if unknown and not getattr(args, "takes_any_arguments", False):
        # the command's own usage, not the top level's (`decide --frction` shows decide's)
        _innermost(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        result = args.func(args)
    except GuidelubeError as exc:
        fatal(f"guidelube: {exc}")
        return exc.exit_code
    except KeyboardInterrupt:
        fatal("guidelube: interrupted")
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug, not a user error: one line unless asked for more
        if os.environ.get("GUIDELUBE_DEBUG"):
            raise
        fatal(f"guidelube: internal error: {type(exc).__name__}: {exc} "
              "(set GUIDELUBE_DEBUG=1 for the traceback)")
        return 1
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
