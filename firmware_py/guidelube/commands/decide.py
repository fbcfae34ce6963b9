"""`guidelube decide` and `guidelube friction`: the control law and the friction statics by
hand, for commissioning and for building training data."""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path
from typing import Any

from guidelube.errors import ConfigError, InputError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "decide",
        help="the control law for given values",
        description="Pump response interval (PRI) and oil for one cycle, from the dry "
        "friction F_dry, the measured maximum Z current IM and the dry current I_dry "
        "(BRIEF section 6). --ordinary prints the maker's timer instead.",
    )
    p.add_argument("--friction", type=float, metavar="N", help="F_dry, newtons")
    p.add_argument("--current", type=float, metavar="A", help="IM, amperes (peak-to-peak)")
    p.add_argument("--dry-current", type=float, metavar="A", help="I_dry, amperes")
    p.add_argument("--ordinary", action="store_true", help="ordinary mode (the maker's timer)")
    p.add_argument("--config", type=Path, help="take [control] from this config file")
    p.add_argument("--margin", type=float, metavar="N",
                   help="friction margin, newtons (default: [control] friction_margin)")
    p.add_argument("--friction-model", type=Path, metavar="FILE",
                   help='the friction model whose validation residuals give a '
                   'friction_margin = "auto"')
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_decide)

    f = sub.add_parser(
        "friction",
        help="guideway friction forces from cutting forces",
        description="FSX, FKX, FSZ, FKZ (newtons) from the cutting forces FL, Fr, Ft "
        "(BRIEF section 4). With --data, reads a CSV with columns FL_N, Fr_N, Ft_N and "
        "writes it back (to stdout, or --output) with FSX_N, FKX_N, FSZ_N, FKZ_N added or "
        "replaced.",
    )
    f.add_argument("--fl", type=float, metavar="N", help="longitudinal force FL")
    f.add_argument("--fr", type=float, metavar="N", help="radial force Fr")
    f.add_argument("--ft", type=float, metavar="N", help="tangential force Ft")
    f.add_argument("--data", type=Path, metavar="FILE.csv", help="a CSV of forces")
    f.add_argument("--output", type=Path, metavar="FILE.csv", help="write the CSV here")
    f.add_argument("--config", type=Path, help="take [friction] from this config file")
    f.add_argument("--json", action="store_true", help="machine-readable output")
    f.set_defaults(func=run_friction)


def _config(path: Path | None) -> Any:
    from guidelube.config import Config, load_config

    return load_config(path) if path else Config()


def run_decide(args: argparse.Namespace) -> int:
    from guidelube.core.control_law import decide, ordinary_decision

    control = _config(args.config).control
    if args.ordinary:
        d = ordinary_decision(control)
    else:
        missing = [
            flag
            for flag, v in (
                ("--friction", args.friction),
                ("--current", args.current),
                ("--dry-current", args.dry_current),
            )
            if v is None
        ]
        if missing:
            raise InputError(f"decide needs {', '.join(missing)} (or --ordinary)")
        d = decide(args.friction, args.current, args.dry_current, control,
                   _margin(args, control))
    if args.json:
        print(json.dumps({
            "level": d.level,
            "base_pri_s": d.base_pri_s,
            "ratio": d.ratio,
            "pri_s": d.pri_s,
            "oil_ml": d.oil_ml,
            "pause_s": d.pause_s,
            "mode": d.mode,
            "unmargined_level": d.unmargined_level,
            "friction_margin_n": d.friction_margin_n,
            "margin_raised": d.margin_raised,
        }))
    else:
        level = "ordinary" if d.level is None else str(d.level)
        if d.margin_raised:
            level += (f" ({d.unmargined_level} without the {d.friction_margin_n:g} N "
                      "friction margin)")
        print(f"mode        {d.mode}")
        print(f"level       {level}")
        print(f"base PRI    {d.base_pri_s:g} s")
        print(f"ratio R     {d.ratio:.{control.ratio_decimals}f}")
        print(f"PRI         {d.pri_s:g} s")
        print(f"pause       {d.pause_s:g} s")
        print(f"oil/cycle   {d.oil_ml:g} ml")
    return 0


def _margin(args: argparse.Namespace, control: Any) -> float | None:
    """--margin, else a numeric config margin (None: decide takes it), else "auto" from
    --friction-model's validation residuals."""
    from guidelube.core.control_law import resolve_friction_margin

    if args.margin is not None:
        return float(args.margin)
    if control.friction_margin != "auto":
        if args.friction_model is not None:
            raise InputError('decide: --friction-model goes with friction_margin = "auto"')
        return None
    if args.friction_model is None:
        raise InputError(
            'decide: friction_margin = "auto" needs --friction-model FILE (its validation '
            "residuals give the margin), or --margin N"
        )
    from guidelube.fis import load_fis

    model = load_fis(args.friction_model)
    quantiles = (model.validation.residual_quantiles.model_dump()
                 if model.validation is not None else None)
    margin, _ = resolve_friction_margin(control, quantiles)
    return margin


FORCE_COLUMNS = ("FL_N", "Fr_N", "Ft_N")
FRICTION_COLUMNS = ("FSX_N", "FKX_N", "FSZ_N", "FKZ_N")


def run_friction(args: argparse.Namespace) -> int:
    from guidelube.core.friction import friction_forces

    cfg = _config(args.config).friction
    if args.data is not None:
        if any(v is not None for v in (args.fl, args.fr, args.ft)):
            raise InputError("friction: give either --data or --fl/--fr/--ft, not both")
        text = friction_csv(args.data, cfg)
        if args.output:
            args.output.write_text(text)
        else:
            sys.stdout.write(text)
        return 0
    missing = [n for n, v in (("--fl", args.fl), ("--fr", args.fr), ("--ft", args.ft)) if v is None]
    if missing:
        raise InputError(f"friction needs {', '.join(missing)} (or --data FILE.csv)")
    forces = friction_forces(args.fl, args.fr, args.ft, cfg).as_table()
    if args.json:
        print(json.dumps(forces))
    else:
        for name, value in forces.items():
            print(f"{name}  {value:9.2f} N")
    return 0


def friction_csv(path: Path, cfg: Any) -> str:
    """The CSV at `path` with the four friction columns added (or replaced); read by the
    bounded reader (guidelube.csvread: line limit, duplicate names, the file's lines)."""
    from guidelube.core.friction import friction_forces
    from guidelube.csvread import NumericTable

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    with NumericTable(path, FORCE_COLUMNS) as table:
        kept = [i for i, c in enumerate(table.header) if c not in FRICTION_COLUMNS]
        writer.writerow([table.header[i] for i in kept] + list(FRICTION_COLUMNS))
        for _, fields, values in table.rows():
            forces = friction_forces(values[0], values[1], values[2], cfg)
            writer.writerow([fields[i] for i in kept] + [
                f"{v:.2f}" for v in (forces.fsx_n, forces.fkx_n, forces.fsz_n, forces.fkz_n)])
    return buf.getvalue()


__all__ = ["register", "friction_csv", "ConfigError"]
