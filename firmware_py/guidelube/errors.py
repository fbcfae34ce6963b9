"""The error types a user can cause, each printed as one line by the CLI (no traceback)."""

from __future__ import annotations


class GuidelubeError(Exception):
    """A user-facing error: bad input, bad file, unreachable peer. One line, says what and where."""

    exit_code = 2


class InputRefused(GuidelubeError):
    """Input from outside the program (a file, a message, a command, a device's reply) that
    is refused: malformed, beyond a limit (guidelube.limits) or inconsistent. Every parser
    of untrusted input raises this type (or a subclass) and nothing else, so no hostile
    input can surface as an internal error; the message is one line, bounded in length."""


class ConfigError(InputRefused):
    """A configuration file or value that cannot be used."""


class InputError(InputRefused):
    """A bad value passed to a command or a pure function (NaN, negative, out of order)."""


class DataFileError(InputRefused):
    """A CSV or other data file that cannot be read as asked."""


def tools_install_hint() -> str:
    """How to install the workstation tools: from a checkout, into this interpreter's
    environment (guidelube-tools is not published on a package index)."""
    import sys

    return (f"from a guidelube checkout, in its root: {sys.executable} -m pip install ./tools "
            "(guidelube-tools is not on a package index)")


class MissingExtraError(GuidelubeError):
    """A workstation command whose optional dependencies are not installed. Exit code 1, as
    for a tool command without the tools (docs/install.md): nothing the user typed is wrong."""

    exit_code = 1

    def __init__(self, command: str, module: str) -> None:
        super().__init__(
            f"'guidelube {command}' needs the workstation tools ({module} is missing): "
            f"{tools_install_hint()}"
        )
