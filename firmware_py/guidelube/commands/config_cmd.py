"""`guidelube config check FILE`: validate a config with clear messages;
`guidelube config schema`: the config's JSON Schema, for editors and other validators."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("config", help="configuration files", description="Configuration files.")
    csub = p.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    csub.required = True
    c = csub.add_parser(
        "check",
        help="validate a config file",
        description="Validate a config file: unknown keys, wrong types and values out of "
        "range are reported with the file, section, key, value and bound.",
    )
    c.add_argument("file", type=Path, metavar="FILE")
    c.add_argument("--json", action="store_true", help="print the validated config as JSON")
    c.set_defaults(func=run_check)
    s = csub.add_parser(
        "schema",
        help="print the config's JSON Schema",
        description="Print the JSON Schema of the config file (the same as "
        "schemas/config.schema.json), for an editor: save it beside the config and point "
        "the file's first line at it (#:schema ./config.schema.json).",
    )
    s.set_defaults(func=run_schema)


def run_check(args: argparse.Namespace) -> int:
    from guidelube.config import load_config
    from guidelube.config.roles import check_controller

    cfg = load_config(args.file)
    # what `run` would refuse, refused here (roles against [io], when the file has [io])
    check_controller(cfg, Path(args.file).name, wiring_only=True)
    from guidelube.io.watchdog import watchdog_notes

    notes = watchdog_notes(cfg.io)  # what the box cannot set itself: the user must
    if args.json:
        print(json.dumps({"ok": True, "file": str(args.file), "notes": notes,
                          "config": cfg.model_dump(mode="json")}))
    else:
        print(f"{args.file}: ok")
        for note in notes:
            print(f"note: {note}")
    return 0


def run_schema(args: argparse.Namespace) -> int:
    from guidelube.config.schema import schema_text

    print(schema_text(), end="")
    return 0
