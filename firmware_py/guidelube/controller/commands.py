"""The command contract: what a command may carry, how it is run, what its reply looks like.

MQTT-free (DESIGN.md: the controller depends on an MQTT-free command contract that the link
also uses). Every caller, the MQTT link, the local web page, a test, goes the same way:

    args = parse_args(name, data, machine=...)     # or CommandRefused: one-line reason
    queue.put(Command(name, args, reply))          # from any thread; or queue.call(...)
    ... the control loop drains the queue once per tick and runs each command with
    run_command(controller, command)               # the one path: never raises

and every reply has one shape:

    {"ok": true, "result": {...}}   or   {"ok": false, "error": "one line saying why"}

A refused command changes nothing. Any exception a handler raises becomes an error reply
(a GuidelubeError is a refusal with its own text; anything else is answered as an internal
error and logged with its traceback), and the loop goes on.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal, Protocol

from guidelube.errors import GuidelubeError, InputRefused
from pydantic import BaseModel, ConfigDict, Field, ValidationError

log = logging.getLogger("guidelube.commands")

Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class CommandRefused(InputRefused):
    """A command that must not run; str() is the reason sent back."""


# -- what each command carries ---------------------------------------------------------------
class _Cmd(BaseModel):
    # strict: "625" or true is not a spindle speed; a command is typed by its sender.
    # defer_build: a command's validator is built when the first such command arrives, not
    # at start-up (a box without MQTT or web page may never get one)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, defer_build=True)

    # optional: when given it must name this machine (a command misrouted by a bridge or a
    # misconfigured tool is refused rather than applied to the wrong lathe)
    machine: Name | None = None
    # correlation for MQTT 3.1.1 clients, which have no correlation data
    request_id: str | None = Field(None, min_length=1, max_length=128)


class JobCommand(_Cmd):
    speed_rpm: float = Field(gt=0, le=100_000, allow_inf_nan=False)
    doc_mm: float = Field(gt=0, le=100, allow_inf_nan=False)
    feed_mm_rev: float = Field(gt=0, le=100, allow_inf_nan=False)
    material: str | None = Field(None, min_length=1, max_length=64)
    job_id: str | None = Field(None, min_length=1, max_length=128)


class ModeCommand(_Cmd):
    mode: Literal["smart", "ordinary", "shadow"]


class LubeNowCommand(_Cmd):
    # the bound that matters is the box's own `[pump] max_on_s` (checked by the handler);
    # 600 s is the largest max_on_s a config may set
    seconds: float | None = Field(None, gt=0, le=600, allow_inf_nan=False)


class AlarmAckCommand(_Cmd):
    # one alarm code; absent: every active alarm
    code: str | None = Field(None, min_length=1, max_length=64)


class ReservoirRefilledCommand(_Cmd):
    # the reservoir is full again; optionally with a new capacity (a bigger tank fitted)
    capacity_ml: float | None = Field(None, gt=0, le=1_000_000, allow_inf_nan=False)


class FisUpdateCommand(_Cmd):
    envelope: dict[str, Any]


class FisRollbackCommand(_Cmd):
    slot: Literal["friction_z", "current_z", "friction_x", "current_x"]


COMMAND_MODELS: dict[str, type[_Cmd]] = {
    "job": JobCommand,
    "mode": ModeCommand,
    "lube-now": LubeNowCommand,
    "alarm-ack": AlarmAckCommand,
    "reservoir-refilled": ReservoirRefilledCommand,
    "fis-update": FisUpdateCommand,
    "fis-rollback": FisRollbackCommand,
}
COMMAND_NAMES = tuple(COMMAND_MODELS)


def short(text: str, limit: int = 160) -> str:
    """One line of plain text, whatever a hostile client put in its field names."""
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe_validation_error(exc: ValidationError) -> str:
    """One line: the first problems, each as `field: message`."""
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "payload"
        kind = err.get("type", "")
        if kind == "extra_forbidden":
            parts.append(f"{loc}: unknown field")
        elif kind == "missing":
            parts.append(f"{loc}: required field missing")
        else:
            parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    more = len(exc.errors()) - 3
    if more > 0:
        parts.append(f"and {more} more")
    return short("; ".join(parts), 300)


def parse_args(name: str, data: Mapping[str, Any], *, machine: str | None = None) -> dict[str, Any]:
    """Validate one command's fields; return its arguments or raise CommandRefused.

    `machine`: this box's id; a command naming another machine is refused.
    """
    if name not in COMMAND_MODELS:
        raise CommandRefused(
            f"unknown command {short(name, 40)!r}; known: {', '.join(COMMAND_MODELS)}"
        )
    target = data.get("machine")
    if target is not None and machine is not None and target != machine:
        raise CommandRefused(
            f"command is for machine {short(str(target), 64)!r}, this is {machine!r}"
        )
    try:
        model = COMMAND_MODELS[name].model_validate(dict(data))
    except ValidationError as exc:
        raise CommandRefused(
            short(f"invalid {name}: {describe_validation_error(exc)}", 300)
        ) from None
    except RecursionError:
        raise CommandRefused("payload nested too deeply") from None
    return model.model_dump(exclude_none=True, exclude={"machine", "request_id"}) | (
        {"request_id": model.request_id} if model.request_id else {}
    )


# -- running one ----------------------------------------------------------------------------
class CommandHandler(Protocol):
    """What runs commands (the Controller): the dispatch by name.

    Returns the result (a dict; an "ok" key in it is ignored) or raises
    guidelube.errors.GuidelubeError with the reason. Never partially applies.
    """

    def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]: ...


def ok_reply(result: Mapping[str, Any] | None) -> dict[str, Any]:
    body = {k: v for k, v in dict(result or {}).items() if k != "ok"}
    return {"ok": True, "result": body}


def error_reply(reason: str) -> dict[str, Any]:
    return {"ok": False, "error": short(reason, 300)}


def execute(handler: CommandHandler, name: str, args: Mapping[str, Any]) -> dict[str, Any]:
    """Run one command; return its reply body. Never raises (a bug in a handler must not
    stop the control loop or the link)."""
    plain = {k: v for k, v in args.items() if k != "request_id"}
    try:
        return ok_reply(handler.handle_command(name, plain))
    except GuidelubeError as exc:
        return error_reply(str(exc))
    except Exception as exc:
        # the traceback as text: a record holding the exception would keep every frame of
        # the command's thread alive (the MQTT client's sockets among them) for as long as
        # a log handler keeps the record
        log.error("command %s failed:\n%s", name, traceback.format_exc().rstrip())
        return error_reply(f"internal error: {type(exc).__name__}: {exc}")


def run_command(handler: CommandHandler, command: Any) -> dict[str, Any]:
    """The one command path: run `command` (a guidelube.controller.api.Command), send its
    reply, return the reply body. Never raises."""
    body = execute(handler, command.name, command.args)
    safe_reply(command.reply, body)
    return body


def safe_reply(reply: Callable[[dict[str, Any]], None], body: dict[str, Any]) -> None:
    try:
        reply(body)
    except Exception:  # the link may be closing; the command's effect stands
        log.warning("could not send a command reply", exc_info=True)
