"""`guidelube fis check|eval|convert`: look at, evaluate and convert FIS parameter files.

Registration is argparse only; guidelube.fis (pydantic, numpy) is imported in the
handlers. The MQTT part adds `fis sign` and `fis verify` from
guidelube.commands.fis_signing when that module exists.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from guidelube.errors import DataFileError, InputError

if TYPE_CHECKING:
    from guidelube.fis import Evaluator, FisModel

# Points of the coverage scan in `fis check`: an even grid of about this many points
# (20,000 points on one input, 141 x 141 on two, 27^3 on three, 11^4 on four).
_SCAN_POINTS_TOTAL = 20_000


def register(sub: Any) -> None:
    fis = sub.add_parser(
        "fis",
        help="check, evaluate and convert FIS model files",
        description="FIS parameter files (guidelube-fis JSON, or MATLAB .fis by extension).",
    )
    fis_sub = fis.add_subparsers(dest="fis_command", metavar="SUBCOMMAND")
    fis_sub.required = True

    c = fis_sub.add_parser(
        "check",
        help="validate a model file and scan its input ranges",
        description="Validate a model file (.json or .fis): format, version, shapes, "
        "membership functions, identity; then evaluate it over a grid of its input ranges "
        "and refuse it if any point there has no rule firing or a non-finite output, or if "
        "its output leaves the training targets' span (output.range) by more than half that "
        "span (exit 1). With --data CSV --target COL, also measure it against data.",
    )
    c.add_argument("file", type=Path, metavar="FILE")
    c.add_argument("--data", type=Path, metavar="CSV",
                   help="measure the model against this CSV (held-out data): rows, MAPE, "
                   "max error, RMSE and, for a friction model, levels right / too low / too high")
    c.add_argument("--target", metavar="COL", help="the CSV column holding the measured output")
    c.add_argument("--inputs", metavar="A,B,C",
                   help="the CSV columns holding the model's inputs (default: their names)")
    c.add_argument("--config", type=Path,
                   help="take the friction levels and margin from this config's [control] "
                   "(default: the built-in levels, no margin)")
    c.add_argument("--max-mape", type=float, metavar="PCT",
                   help="refuse (exit 1) when the MAPE on --data is above PCT")
    c.add_argument("--allow-lubricated", action="store_true",
                   help="measure a dry-current model against a current measured with "
                   "lubrication (--target IZ_lubricated_A from `export cuts`) anyway, with a "
                   "warning: the two are not the same quantity")
    c.add_argument("--json", action="store_true", help="machine-readable output")
    c.set_defaults(func=run_check)

    e = fis_sub.add_parser(
        "eval",
        help="evaluate a model at one point or over a CSV",
        description="Evaluate a model at one point (VALUES in the model's input order, "
        "e.g. speed_rpm doc_mm feed_mm_rev), or with --data over every row of a CSV, "
        "written to stdout (or --output) with a `prediction` column added (replaced if "
        "present). Inputs outside a model's range are clamped and reported.",
    )
    e.add_argument("file", type=Path, metavar="FILE")
    e.add_argument("values", nargs="*", type=str, metavar="VALUE", help="one value per input")
    e.add_argument("--data", type=Path, metavar="CSV", help="evaluate every row of this CSV")
    e.add_argument(
        "--inputs",
        metavar="A,B,C",
        help="the CSV columns holding the model's inputs, in the model's input order "
        "(default: the model's input names)",
    )
    e.add_argument("--output", type=Path, metavar="CSV", help="write the CSV here, not stdout")
    e.add_argument(
        "--extrapolated-column",
        action="store_true",
        help="also add a column `extrapolated` (1 where an input was clamped)",
    )
    e.add_argument("--json", action="store_true", help="machine-readable output (one point)")
    e.set_defaults(func=run_eval)

    v = fis_sub.add_parser(
        "convert",
        help="convert between guidelube JSON and MATLAB .fis",
        description="Convert IN to OUT; the direction comes from the extensions "
        "(.fis <-> .json). .fis has no place for units, role, axis or provenance: they are "
        "dropped going to .fis and filled from names and options coming from it.",
    )
    v.add_argument("input", type=Path, metavar="IN")
    v.add_argument("output", type=Path, metavar="OUT")
    v.add_argument("--role", help="role of a model read from .fis (default: from its output name)")
    v.add_argument("--axis", choices=("z", "x"), default="z", help="axis of a model read from .fis")
    v.add_argument("--json", action="store_true", help="machine-readable output")
    v.set_defaults(func=run_convert)

    try:
        signing = importlib.import_module("guidelube.commands.fis_signing")
    except ModuleNotFoundError as exc:
        if exc.name != "guidelube.commands.fis_signing":
            raise
    else:
        signing.register(fis_sub)


# --- helpers ---------------------------------------------------------------------------


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in (".json", ".fis"):
        raise InputError(
            f"{path}: unknown model file type {path.suffix or '(none)'!r} (use .json or .fis)"
        )
    return s


def _load(path: Path, role: str | None = None, axis: str = "z") -> FisModel:
    from guidelube.fis import load_fis
    from guidelube.fis.matlab import parse_matlab_fis

    if _suffix(path) == ".fis" and (role is not None or axis != "z"):
        from guidelube.fis.io import read_model_bytes

        data = read_model_bytes(path)
        return parse_matlab_fis(data, str(path), role=role, axis=axis)
    return load_fis(path)


def _scan(model: FisModel) -> dict[str, Any]:
    """Evaluate over an even grid of the input ranges: output span, weakest coverage.

    The grid's cost is bounded whatever the model (guidelube.limits.MODEL_CHECK_CELLS:
    fewer points per input for a wide model) and it is evaluated chunk by chunk."""
    import numpy as np

    from guidelube.fis import Evaluator, FisEvaluationError, FisFileError
    from guidelube.limits import MODEL_CHECK_CELLS

    ev = Evaluator(model)
    n = ev.n_inputs
    per_input = max(2, int(_SCAN_POINTS_TOTAL ** (1.0 / n) + 1e-9))
    while per_input > 2 and per_input**n * ev.n_rules * n > MODEL_CHECK_CELLS:
        per_input -= 1
    axes = [np.linspace(i.range[0], i.range[1], per_input) for i in model.inputs]
    X = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)
    try:
        values, _ = ev.evaluate_batch(X)
    except FisEvaluationError as exc:
        raise FisFileError(f"{model.name}: coverage scan: {exc}") from None
    step = ev.chunk_rows()
    firing = np.concatenate(
        [ev.firing_strengths(X[k : k + step]).sum(axis=1) for k in range(0, len(X), step)]
    )
    if not np.isfinite(values).all():
        k = int(np.argmax(~np.isfinite(values)))
        at = ", ".join(f"{name}={x:g}" for name, x in zip(ev.input_names, X[k], strict=True))
        raise FisFileError(f"{model.name}: coverage scan: output is not finite at {at}")
    return {
        "points": int(X.shape[0]),
        "output_min": float(values.min()),
        "output_max": float(values.max()),
        "weakest_firing_total": float(firing.min()),
    }


def _summary(path: Path, model: FisModel) -> dict[str, Any]:
    from guidelube.fis import GridRules

    return {
        "file": str(path),
        "name": model.name,
        "format_version": model.format_version,
        "role": model.role,
        "axis": model.axis,
        "identity": model.identity,
        "inputs": [
            {
                "name": i.name,
                "unit": i.unit,
                "range": list(i.range),
                "mfs": len(i.mfs),
                "mf_types": sorted({m.type for m in i.mfs}),
            }
            for i in model.inputs
        ],
        "output": {"name": model.output.name, "unit": model.output.unit},
        "order": model.order,
        "rules": model.n_rules,
        "rules_form": "grid" if isinstance(model.rules, GridRules) else "list",
        "and_method": model.and_method,
        "provenance": model.provenance.model_dump(mode="json", exclude_none=True),
    }


# --- check -----------------------------------------------------------------------------


def run_check(args: argparse.Namespace) -> int:
    from guidelube.fis import FisEvaluationError, FisFileError
    from guidelube.fis.gate import GateFailed, check_output_span

    if args.data is None and any(
        v is not None for v in (args.target, args.config, args.max_mape, args.inputs)
    ):
        raise InputError("fis check: --target, --config, --max-mape and --inputs go with --data")
    if args.data is not None and not args.target:
        raise InputError("fis check: --data needs --target COL (the measured output)")
    model = _load(args.file)
    lubricated = _lubricated_against_dry(model, args.target)
    if lubricated and not args.allow_lubricated:
        raise InputError(lubricated + "; record a dry-running campaign (docs/trainer.md), or "
                         "give --allow-lubricated to measure it anyway")
    if lubricated:
        print(f"guidelube: warning: {lubricated}: the figures below compare different "
              "quantities", file=sys.stderr)
    info = _summary(args.file, model)
    info["scan"] = _scan(model)
    try:
        span = check_output_span(model)
    except FisEvaluationError as exc:
        raise FisFileError(f"{args.file}: span scan: {exc}") from None
    info["span"] = span.to_dict() if span is not None else None
    problems = [f"{args.file}: {span.problem()}"] if span is not None and not span.ok else []
    from guidelube.fis.plausible import plausibility_problem

    if not problems and (implausible := plausibility_problem(model)) is not None:
        problems.append(f"{args.file}: not plausible: {implausible}")
    if args.data is not None:
        # the gate's numbers at the top level: rows, mape_pct, max_ape_pct, rmse, levels
        info.update(_check_data(args, model))
        mape = info["mape_pct"]
        if args.max_mape is not None and not mape <= args.max_mape:
            problems.append(
                f"{args.file}: MAPE {mape:.4g} % on {args.data} is above --max-mape "
                f"{args.max_mape:g} %"
            )
    if args.json:
        print(json.dumps({"ok": not problems, **info, "problems": problems}))
        if problems:
            raise GateFailed("; ".join(problems))
        return 0
    if problems:
        raise GateFailed("; ".join(problems))
    unit = f" {model.output.unit}" if model.output.unit else ""
    grid = " x ".join(str(i["mfs"]) for i in info["inputs"])
    print(f"{args.file}: ok")
    print(f"  name       {model.name} (role {model.role}, axis {model.axis})")
    print(f"  identity   {model.identity}")
    for i in info["inputs"]:
        lo, hi = i["range"]
        print(
            f"  input      {i['name']} [{lo:g}, {hi:g}] {i['unit']}  "
            f"{i['mfs']} MF ({', '.join(i['mf_types'])})"
        )
    print(f"  output     {model.output.name}{unit}")
    print(
        f"  rules      {model.n_rules} ({info['rules_form']} {grid}), order {model.order}, "
        f"AND {model.and_method}"
    )
    scan = info["scan"]
    print(
        f"  scan       {scan['points']} points: output {scan['output_min']:.6g} .. "
        f"{scan['output_max']:.6g}{unit}, weakest firing total {scan['weakest_firing_total']:.3g}"
    )
    span = info["span"]
    if span is None:
        print("  span       not checked: the file declares no output range (training targets)")
    else:
        lo, hi = span["target_span"]
        print(f"  span       output within {span['allowed'][0]:.6g} .. {span['allowed'][1]:.6g}"
              f"{unit} (targets {lo:.6g} .. {hi:.6g}, {span['points']} points): ok")
    if model.validation is not None:
        v = model.validation
        q = v.residual_quantiles
        print(f"  validation {v.method}, {v.folds} folds, {v.rows} rows: MAPE {v.mape_pct:.3g} %, "
              f"residual p90 {q.p90:.4g}{unit}, max {q.max:.4g}{unit}")
    if model.training_domain is not None:
        print(f"  domain     {len(model.training_domain.points)} trained conditions")
    if "data" in info:
        _print_data(info, unit)
    prov = model.provenance
    made = f"{prov.trainer} {prov.trainer_version}".strip()
    print(f"  made by    {made}" + (f", {prov.created}" if prov.created else ""))
    if prov.data_sha256:
        print(f"  data       sha256:{prov.data_sha256}")
    return 0


def _lubricated_against_dry(model: FisModel, target: str | None) -> str | None:
    """Why measuring this model against `target` compares unlike things, or None: a current
    model predicts the dry current (I_dry), a column `export cuts` labels lubricated
    (IZ_lubricated_A) is the current on oiled guideways, lower by what the film saves (the
    same refusal as `guidelube train`, unless the model was itself trained on one)."""
    if not target or "lubricated" not in target.lower() or model.role != "current":
        return None
    options = model.provenance.options if model.provenance is not None else None
    if isinstance(options, dict) and options.get("lubricated_target"):
        return None
    return (f"--target {target}: this current was measured with lubrication; "
            f"{model.name or 'the model'} predicts the dry current (I_dry)")


def _check_data(args: argparse.Namespace, model: FisModel) -> dict[str, Any]:
    return measure_against_data(model, args.data, args.target, args.inputs, args.config)


def measure_against_data(
    model: FisModel,
    data: Path,
    target: str,
    inputs: str | None = None,
    config: Path | None = None,
    command: str = "fis check",
) -> dict[str, Any]:
    """Accuracy of the model on the CSV, and friction levels under the config's [control]
    (the validation gate of `fis check --data` and `fleet push-fis --gate-data`)."""
    import numpy as np

    from guidelube.fis import Evaluator
    from guidelube.fis.gate import TrainingDomainIndex, accuracy

    ev = Evaluator(model)
    columns = _input_columns(inputs, ev, command)
    X, y = read_xy(data, columns, target)
    predicted = np.empty(len(y))
    clamped = np.zeros(len(y), dtype=bool)
    for start in range(0, len(y), CSV_CHUNK_ROWS):
        part = slice(start, start + CSV_CHUNK_ROWS)
        predicted[part], clamped[part] = ev.evaluate_batch(X[part])
    if not np.isfinite(predicted).all():
        k = int(np.argmax(~np.isfinite(predicted)))
        raise DataFileError(f"{data}: row {k + 1}: the model's output is not finite")
    report: dict[str, Any] = {"data": str(data), "target": target, **accuracy(predicted, y)}
    domain = TrainingDomainIndex.of(model)
    outside = domain.outside(X) if domain is not None else np.zeros(len(y), dtype=bool)
    report["extrapolated_rows"] = int((clamped | outside).sum())
    report["levels"] = _levels(config, model, predicted, y) if model.role == "friction" \
        else None
    return report


def _levels(config: Path | None, model: FisModel, predicted: Any, target: Any) -> dict[str, Any]:
    """Levels picked from the predictions (with the config's margin) against the levels of
    the measured friction: right, too low (less oil than needed), too high."""
    import numpy as np

    from guidelube.config import Config, load_config
    from guidelube.core.control_law import resolve_friction_margin

    control = (load_config(config) if config else Config()).control
    quantiles = (model.validation.residual_quantiles.model_dump()
                 if model.validation is not None else None)
    margin, margin_source = resolve_friction_margin(control, quantiles)
    bounds = np.asarray(control.friction_levels_n, dtype=float)
    # searchsorted "left" is friction_level's bisect_left: half-open, lower bound excluded
    picked = np.searchsorted(bounds, predicted + margin, side="left") + 1
    true = np.searchsorted(bounds, target, side="left") + 1
    low = picked < true
    return {
        "right": int((picked == true).sum()),
        "too_low": int(low.sum()),
        "too_high": int((picked > true).sum()),
        "worst_too_low_by": int((true - picked).max(initial=0)),
        "friction_levels_n": [float(b) for b in bounds],
        "friction_margin_n": margin,
        "margin": margin_source,
    }


def _print_data(data: dict[str, Any], unit: str) -> None:
    print(f"  data       {data['rows']} rows of {data['data']} ({data['target']}): "
          f"MAPE {data['mape_pct']:.4g} %, max {data['max_ape_pct']:.4g} %, "
          f"RMSE {data['rmse']:.4g}{unit}, max error {data['max_abs_error']:.4g}{unit}")
    if data["extrapolated_rows"]:
        print(f"  extrapol.  {data['extrapolated_rows']} rows outside the input ranges or the "
              "training domain")
    lv = data["levels"]
    if lv is not None:
        margin = f", margin {lv['friction_margin_n']:g} N" if lv["friction_margin_n"] else ""
        print(f"  levels     right {lv['right']}, too low {lv['too_low']} (by up to "
              f"{lv['worst_too_low_by']}), too high {lv['too_high']}{margin}")


# The smallest |target| a percentage error is taken against: errors are at most ~2e9
# (values within +-1e9), so the quotient stays finite far beyond any real measurement.
MIN_TARGET_ABS = 1e-9


def read_xy(path: Path, columns: list[str], target: str) -> tuple[Any, Any]:
    """The model inputs (N x n) and the target column of a CSV, as float arrays; every
    value must be a finite number (guidelube.csvread) and every target non-zero (MAPE
    divides by it)."""
    import numpy as np

    from guidelube.csvread import NumericTable

    xs: list[list[float]] = []
    ys: list[float] = []
    with NumericTable(path, [*columns, target]) as table:
        for line, _, values in table.rows():
            if values[-1] == 0:
                raise DataFileError(
                    f"{path}: line {line}, column {target}: target 0 leaves the percentage "
                    "error undefined"
                )
            if abs(values[-1]) < MIN_TARGET_ABS:  # an error over it overflows to inf
                raise DataFileError(
                    f"{path}: line {line}, column {target}: target {values[-1]!r} is too "
                    f"close to 0 for a percentage error (at least {MIN_TARGET_ABS:g} in "
                    "magnitude)"
                )
            xs.append(values[:-1])
            ys.append(values[-1])
    if not ys:
        raise DataFileError(f"{path}: no data rows after the header")
    return np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)


# --- eval ------------------------------------------------------------------------------


def run_eval(args: argparse.Namespace) -> int:
    model = _load(args.file)
    from guidelube.fis import Evaluator
    from guidelube.fis.gate import TrainingDomainIndex

    ev = Evaluator(model)
    domain = TrainingDomainIndex.of(model)
    if args.data is not None:
        if args.values:
            raise InputError("fis eval: give either VALUES or --data CSV, not both")
        columns = _input_columns(args.inputs, ev)
        _eval_csv_to(args.data, ev, columns, args.extrapolated_column, args.output, domain)
        return 0
    if args.inputs or args.output or args.extrapolated_column:
        raise InputError("fis eval: --inputs, --output and --extrapolated-column go with --data")
    if len(args.values) != ev.n_inputs:
        raise InputError(
            f"fis eval: {model.name} needs {ev.n_inputs} values "
            f"({' '.join(ev.input_names)}), got {len(args.values)}"
        )
    xs = []
    for name, raw in zip(ev.input_names, args.values, strict=True):
        try:
            x = float(raw)
        except ValueError:
            raise InputError(f"fis eval: {name} = {raw!r}: not a number") from None
        if not math.isfinite(x):
            raise InputError(f"fis eval: {name} = {raw}: must be finite")
        xs.append(x)
    result = ev.evaluate(xs)
    if not math.isfinite(result.value):
        # the file model's limits keep every output finite; this says so should one not be
        raise InputError(f"fis eval: {model.name}: the output is not a finite number here")
    outside = domain.outside_one(xs) if domain is not None else False
    if args.json:
        print(
            json.dumps(
                {
                    "output": model.output.name,
                    "unit": model.output.unit,
                    "value": result.value,
                    "extrapolated": bool(result.extrapolated or outside),
                    "outside_training_domain": outside,
                    "clamped": result.clamped,
                    "firing_total": result.firing_total,
                    "inputs": dict(zip(ev.input_names, xs, strict=True)),
                    "identity": model.identity,
                },
                allow_nan=False,
            )
        )
        return 0
    unit = f" {model.output.unit}" if model.output.unit else ""
    print(f"{model.output.name} = {result.value:.6g}{unit}")
    for name, given in result.clamped.items():
        lo, hi = model.inputs[ev.input_names.index(name)].range
        print(f"  extrapolated: {name} = {given:g} is outside [{lo:g}, {hi:g}], clamped")
    if outside:
        print("  extrapolated: outside the training domain (no trained condition within half "
              "a step of the trained values on every input)")
    return 0


def _input_columns(spec: str | None, ev: Evaluator, command: str = "fis eval") -> list[str]:
    if spec is None:
        return list(ev.input_names)
    cols = [c.strip() for c in spec.split(",")]
    if len(cols) != ev.n_inputs or not all(cols):
        raise InputError(
            f"{command}: --inputs needs {ev.n_inputs} column names for "
            f"{', '.join(ev.input_names)}, got {spec!r}"
        )
    return cols


# Rows evaluated per batch: memory stays bounded by one chunk whatever the file's size.
CSV_CHUNK_ROWS = 8192


def _eval_csv_to(
    path: Path,
    ev: Evaluator,
    columns: list[str],
    flag_column: bool,
    output: Path | None,
    domain: Any = None,
) -> None:
    """Evaluate the CSV into a temporary file first, so a bad row half-way through leaves
    neither a half-written --output nor half a table on stdout."""
    import os
    import shutil
    import tempfile

    directory = output.parent if output is not None else None
    try:
        tmp = tempfile.NamedTemporaryFile(
            "w", encoding="utf-8", newline="", dir=directory, suffix=".tmp", delete=False
        )
    except OSError as exc:
        where = output if output is not None else "temporary file"
        raise DataFileError(f"{where}: cannot write ({exc.strerror})") from None
    try:
        with tmp:
            rows, outside, off_domain = write_predictions(
                path, ev, columns, tmp, flag_column, domain
            )
            tmp.flush()
            os.fsync(tmp.fileno())
        if output is not None:
            try:
                os.replace(tmp.name, output)
            except OSError as exc:
                raise DataFileError(f"{output}: cannot write ({exc.strerror})") from None
        else:
            with open(tmp.name, encoding="utf-8", newline="") as fh:
                shutil.copyfileobj(fh, sys.stdout)
    finally:
        if os.path.exists(tmp.name):
            os.unlink(tmp.name)
    if outside:
        print(
            f"guidelube: note: {outside} of {rows} rows of {path} lie outside the model's "
            "input ranges; their inputs were clamped",
            file=sys.stderr,
        )
    if off_domain:
        print(
            f"guidelube: note: {off_domain} of {rows} rows of {path} lie outside the model's "
            "training domain (extrapolated)",
            file=sys.stderr,
        )


def write_predictions(
    path: Path,
    ev: Evaluator,
    columns: list[str],
    out: Any,
    flag_column: bool = False,
    domain: Any = None,
) -> tuple[int, int, int]:
    """Write the CSV at `path` to `out` with a `prediction` column (and optionally
    `extrapolated`: clamped or outside the training `domain`), chunk by chunk. Returns
    (rows, rows with clamped inputs, rows outside the training domain)."""
    from guidelube.csvread import NumericTable

    with NumericTable(path, columns) as table:
        added = ["prediction"] + (["extrapolated"] if flag_column else [])
        kept = [i for i, c in enumerate(table.header) if c not in added]
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow([table.header[i] for i in kept] + added)
        chunk: list[tuple[int, list[str], list[float]]] = []
        total = outside = off_domain = 0
        for line, fields, values in table.rows():
            chunk.append((line, [fields[i] for i in kept], values))
            if len(chunk) == CSV_CHUNK_ROWS:
                clamped, off = _flush(path, ev, chunk, writer, flag_column, domain)
                outside, off_domain, total = outside + clamped, off_domain + off, total + len(chunk)
                chunk = []
        if chunk:
            clamped, off = _flush(path, ev, chunk, writer, flag_column, domain)
            outside, off_domain, total = outside + clamped, off_domain + off, total + len(chunk)
    if total == 0:
        raise DataFileError(f"{path}: no data rows after the header")
    return total, outside, off_domain


def _flush(
    path: Path,
    ev: Evaluator,
    chunk: list[tuple[int, list[str], list[float]]],
    writer: Any,
    flag_column: bool,
    domain: Any = None,
) -> tuple[int, int]:
    import numpy as np

    from guidelube.fis import FisEvaluationError

    X = np.array([xs for _, _, xs in chunk], dtype=np.float64)
    try:
        predictions, extrapolated = ev.evaluate_batch(X)
    except FisEvaluationError:
        for line, _, xs in chunk:  # find and name the row, then say why
            try:
                ev.evaluate(xs)
            except FisEvaluationError as exc:
                raise DataFileError(f"{path}: line {line}: {exc}") from None
        raise
    off = domain.outside(X) if domain is not None else np.zeros(len(chunk), dtype=bool)
    flags = (extrapolated | off).tolist()
    for (_, fields, _), p, e in zip(chunk, predictions.tolist(), flags, strict=True):
        writer.writerow([*fields, repr(p), *(("1" if e else "0",) if flag_column else ())])
    return int(extrapolated.sum()), int(off.sum())


# --- convert ---------------------------------------------------------------------------


def _octave_warnings(model: Any) -> list[str]:
    """What GNU Octave's fuzzy-logic-toolkit (0.4.6) refuses in a .fis file MATLAB reads:
    a gbellmf whose slope b is not an integer."""
    bad = [f"{inp.name}/{mf.name} (b = {mf.params[1]:g})" for inp in model.inputs
           for mf in inp.mfs if mf.type == "gbellmf" and not float(mf.params[1]).is_integer()]
    if not bad:
        return []
    shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
    return [f"GNU Octave's fuzzy-logic-toolkit (0.4.6) refuses a gbellmf whose b is not an "
            f"integer (MATLAB accepts it): {shown}"]


def run_convert(args: argparse.Namespace) -> int:
    from guidelube.fis import save_fis

    src, dst = _suffix(args.input), _suffix(args.output)
    if args.input.resolve() == args.output.resolve():
        raise InputError(f"fis convert: IN and OUT are the same file ({args.input})")
    if src == ".json" and (args.role is not None or args.axis != "z"):
        raise InputError("fis convert: --role and --axis apply to a .fis input only")
    model = _load(args.input, role=args.role, axis=args.axis)
    save_fis(model, args.output)
    dropped = dst == ".fis" and src == ".json"
    lost = ["units", "role", "axis", "description", "provenance"]
    lost += [k for k in ("validation", "training_domain") if getattr(model, k) is not None]
    warnings = _octave_warnings(model) if dst == ".fis" else []
    for text in warnings:
        print(f"guidelube: warning: {args.output}: {text}", file=sys.stderr)
    if args.json:
        print(
            json.dumps(
                {
                    "input": str(args.input),
                    "output": str(args.output),
                    "identity": model.identity,
                    "dropped": lost if dropped else [],
                    "warnings": warnings,
                }
            )
        )
        return 0
    print(f"wrote {args.output} from {args.input} ({model.name}, {model.identity})")
    if dropped:
        print(f"  note: .fis has no place for {', '.join(lost[:-1])} or {lost[-1]}")
    return 0
