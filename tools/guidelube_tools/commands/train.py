"""`guidelube train`: the ANFIS trainer (workstation tool, needs the tools extra).

Registration is argparse only; numpy, scikit-fuzzy, matplotlib and rich are imported by
the handler. Ctrl-C stops training cleanly and writes the best model so far (a second
Ctrl-C aborts at once, writing nothing).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import math
import os
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Any

from guidelube.errors import InputError, MissingExtraError


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None


def _name_list(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected names separated by commas")
    return names


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train an ANFIS model (dry current or friction) from a CSV (tools)",
        description=(
            "Train a first- or zero-order Takagi-Sugeno model (least squares for the "
            "consequents, Levenberg-Marquardt or MATLAB's step rule for the premise) and "
            "write a FIS parameter file. By default the set-up (MF counts, MF type, order, "
            "ridge, iterations, or a linear or quadratic regression) is chosen by grouped "
            "cross-validation that holds out whole interior levels of the inputs; "
            "--faithful uses the source's [4 3 4] gbellmf first-order set-up for 50 epochs."
        ),
    )
    p.add_argument("--data", required=True, help="training CSV")
    p.add_argument("--inputs", required=True, type=_name_list,
                   help="input columns, e.g. speed_rpm,doc_mm,feed_mm_rev")
    p.add_argument("--target", required=True, help="target column, e.g. IZ_A or FKZ_N")
    p.add_argument("--output", required=True, help="FIS JSON file to write")
    p.add_argument("--report", metavar="DIR", help="write the report (plots, metrics) here")
    p.add_argument("--faithful", action="store_true",
                   help="the source's set-up: [4 3 4] gbellmf, first order, 50 epochs")
    p.add_argument("--check", metavar="CSV",
                   help="checking data: keep the parameters of minimum checking error")
    p.add_argument("--epochs", type=int,
                   help="training epochs (default: 10 LM iterations, 50 with --faithful)")
    p.add_argument("--optimiser", choices=("lm", "matlab"),
                   help="premise optimiser: lm (Levenberg-Marquardt, default) or matlab "
                        "(MATLAB's step rule, as --faithful)")
    p.add_argument("--mfs", type=_int_list, help="MFs per input for a grid, e.g. 4,3,4")
    p.add_argument("--mf-type", choices=("gbellmf", "gaussmf"), help="MF type to use")
    p.add_argument("--order", type=int, choices=(0, 1), help="consequent order")
    p.add_argument("--ridge", type=float, help="relative ridge of the least squares")
    p.add_argument("--init", choices=("grid", "fcm"),
                   help="grid partition (genfis1) or fuzzy c-means clusters")
    p.add_argument("--clusters", type=int, help="rules for --init fcm")
    p.add_argument("--folds", type=int, default=8, help="cross-validation folds (default 8)")
    p.add_argument("--no-racing", dest="racing", action="store_false",
                   help="score every set-up of the default search at every LM iteration "
                        "count (by default one over twice the best after 3 iterations stops)")
    p.add_argument("--search", choices=("auto", "full"), default="auto",
                   help="auto (default): the fuzzy set-ups only when one of a few probes "
                        "comes within 1.3x of the best regression; full: always")
    p.add_argument("--cv-epochs", type=int, help="epochs per CV fit (default: --epochs)")
    p.add_argument("--seed", type=int, default=0, help="seed of folds and FCM (default 0)")
    p.add_argument("--role", help="model role: current or friction (inferred for IZ_A, FKZ_N)")
    p.add_argument("--output-name", help="output variable name, e.g. dry_current_a")
    p.add_argument("--input-names", type=_name_list,
                   help="names of the inputs in the model (default: the column names)")
    p.add_argument("--name", help="model name (default: <role>_default or <role>_faithful)")
    p.add_argument("--allow-lubricated", action="store_true",
                   help="train the dry-current model on a current measured with lubrication "
                   "(e.g. IZ_lubricated_A from `guidelube export cuts`); it is not the dry "
                   "current, and the file says so")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=handle_train)


def _require_tools() -> None:
    # installed is enough: importing scipy, scikit-fuzzy and matplotlib here cost more than
    # half of a default training's CPU time; each is imported where it is used
    for module in ("numpy", "skfuzzy", "matplotlib", "rich", "scipy"):
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a parent that fails, or a module set to None
            found = False
        if not found:
            raise MissingExtraError("train", module)


class _StopFlag:
    """First Ctrl-C asks the trainer to stop at the next chunk; a second aborts."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self) -> bool:
        return self.requested

    def handler(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("guidelube: stopping after this step; Ctrl-C again to abort", file=sys.stderr)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


# `guidelube export cuts` labels its currents `IZ_lubricated_A` / `IX_lubricated_A`: they were
# measured on oiled guideways, while the current model is I_dry (BRIEF section 5). Trained on
# them, "I_dry" is the oiled current itself, R = IM / I_dry sits near 1 whatever the film
# does, and the ratio that was to scale the oil to the film measures nothing.
LUBRICATED_AXES = {"IZ_lubricated_A": ("z", "dry_current_a"),
                   "IX_lubricated_A": ("x", "dry_current_x_a")}


def is_lubricated_target(column: str) -> bool:
    return column in LUBRICATED_AXES or "lubricated" in column.lower()


def _lubricated_options(args: argparse.Namespace) -> None:
    """Refuse a lubricated current as the target unless --allow-lubricated; when allowed,
    fill the role and output name the export's column names imply."""
    if not is_lubricated_target(args.target):
        return
    if not args.allow_lubricated:
        raise InputError(
            f"--target {args.target}: this current was measured with lubrication; the "
            "current model predicts the dry current (I_dry) that R = IM / I_dry compares it "
            "with. Record a dry-running campaign (docs/trainer.md), or give --allow-lubricated"
        )
    axis, out_name = LUBRICATED_AXES.get(args.target, ("z", "dry_current_a"))
    if args.role is None:
        args.role = "current"
    if args.output_name is None and args.role == "current":
        args.output_name = out_name


def _mark_lubricated(fis: Any, target: str) -> Any:
    """The model file says its target was a lubricated current (provenance.options)."""
    from guidelube.fis import FisModel

    data = fis.content()
    data["provenance"]["options"]["lubricated_target"] = True
    note = f" Trained on {target}, a current measured with lubrication, not dry."
    data["description"] = (data.get("description") or "") + note
    return FisModel.model_validate(data)


def _live_bar() -> Any:
    """rich's progress bar on stderr, a terminal (rich is imported only for it)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=Console(stderr=True), transient=True)


def handle_train(args: argparse.Namespace) -> int:
    _lubricated_options(args)
    _require_tools()
    # The trainer's matrices are small (a few hundred square at most, batched over the
    # folds): BLAS threads only add contention, and CPU time (twice as much on 48 rows).
    # Set before numpy loads; a caller's own setting wins.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if args.output and Path(args.output).suffix.lower() not in (".json", ".fis"):
        raise InputError(f"--output {args.output}: must end in .json (or .fis for MATLAB)")
    from guidelube.fis import save_fis

    from guidelube_tools.anfis.trainer import Progress as Hooks
    from guidelube_tools.anfis.trainer import TrainOptions, run_training

    opt = TrainOptions(
        data=args.data, inputs=args.inputs, target=args.target, faithful=args.faithful,
        check=args.check, epochs=args.epochs, mfs=args.mfs, mf_type=args.mf_type,
        order=args.order, ridge=args.ridge, init=args.init, clusters=args.clusters,
        seed=args.seed, folds=args.folds, cv_epochs=args.cv_epochs, role=args.role,
        output_name=args.output_name, input_names=args.input_names, name=args.name,
        optimiser=args.optimiser, racing=args.racing, full_search=args.search == "full",
    )
    stop = _StopFlag()
    previous = signal.signal(signal.SIGINT, stop.handler)
    bar = _live_bar() if not args.no_progress and sys.stderr.isatty() else None
    task: list[Any] = []

    plain = not args.no_progress and bar is None
    done = [0, 0]  # steps done in this stage, its total

    def stage(name: str, total: int) -> None:
        if plain:  # no live bar off a terminal: one line per stage instead
            print(f"guidelube: {name} ({total} steps)", file=sys.stderr, flush=True)
        done[:] = [0, total]
        if bar is None:
            return
        if task:
            bar.update(task[0], visible=False)
            task.clear()
        task.append(bar.add_task(name, total=total))

    def advance() -> None:
        if bar is not None and task:
            bar.advance(task[0])
        done[0] += 1
        # off a terminal: a line at steps 1, 10, 100, ... and at the end, not one per step
        if plain and (done[0] == done[1] or math.log10(done[0]).is_integer()):
            print(f"guidelube:   {done[0]}/{done[1]}", file=sys.stderr, flush=True)

    import numpy as np

    try:
        # the search meets overflowing set-ups on purpose (a diverging candidate scores
        # inf and loses); what comes out is checked, so numpy's warnings are not the user's
        with bar if bar is not None else contextlib.nullcontext(), np.errstate(all="ignore"):
            outcome = run_training(opt, Hooks(stage=stage, advance=advance), should_stop=stop)
    finally:
        signal.signal(signal.SIGINT, previous)
    if is_lubricated_target(args.target):
        outcome.fis = _mark_lubricated(outcome.fis, args.target)
        outcome.notes.append(
            f"{args.target} was measured with lubrication: this is not a dry-current model "
            "(--allow-lubricated)"
        )
    save_fis(outcome.fis, args.output)
    report_dir = None
    if args.report:
        from guidelube_tools.anfis import report as report_mod

        report_dir = str(report_mod.write_report(outcome, args.report))
    m = outcome.metrics
    if args.json:
        print(json.dumps(_jsonable({
            "output": args.output, "report": report_dir, "identity": outcome.fis.identity,
            "interrupted": outcome.interrupted, "notes": outcome.notes, "metrics": m,
        }), indent=2))
    else:
        def f(v: Any) -> str:
            return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

        print(f"wrote {args.output} ({outcome.fis.identity[:19]}...)")
        print(f"  set-up      {m['setup']} ({m['rules']} rules)")
        print(f"  training    RMSE {f(m['train_rmse'])}  MAPE {f(m['train_mape_pct'])} %  "
              f"max APE {f(m['train_max_ape_pct'])} %")
        print(f"  grouped CV  RMSE {f(m['grouped_cv_rmse'])}  MAPE {f(m['grouped_cv_mape_pct'])} %  "
              f"({f(m['grouped_cv_folds'])} folds holding out interior levels)")
        print(f"  random CV   RMSE {f(m['cv_rmse'])}  MAPE {f(m['cv_mape_pct'])} %  "
              f"({f(m['cv_folds'])}-fold; {m['setups']} set-ups, {m['setups_searched']} scores, ranked by "
              f"{m['selected_by'] or '-'})")
        if "check_rmse" in m:
            print(f"  checking    RMSE {f(m['check_rmse'])}  MAPE {f(m['check_mape_pct'])} %")
        print(f"  epochs      {m['epochs_run']} of {m['epochs']}, kept epoch {m['best_epoch']}")
        if report_dir:
            print(f"  report      {report_dir}")
        for note in outcome.notes:
            print(f"  note        {note}")
    return 0
