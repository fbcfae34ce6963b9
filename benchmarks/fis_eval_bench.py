"""Edge evaluation speed of guidelube.fis against its floor and scikit-fuzzy, in one run.

`--shipped` (issue 29's table): every model the package ships, single sample (the
controller's call), on the same random samples inside the input ranges:
- guidelube `Evaluator.evaluate`;
- the floor: benchmarks/fis_plain_loop.py, two straightforward plain-Python loops with the
  same contract (finite-input check, clamping with the given values reported, the log
  transform, the firing total returned); the cheaper of the two per model is the floor;
- `evaluate` as it was before issue 29 (tests/fis_evaluator_before.py), to show the change;
- scikit-fuzzy's own parts: `skfuzzy.gbellmf` per MF and a numpy weighted average
  (scikit-fuzzy has no Sugeno evaluator; its control system is Mamdani only).
All are first checked to give the same numbers (relative 1e-12).

Without `--shipped`: a synthetic 3-input [4 3 4] bell grid of 48 first-order rules: the
single-sample paths, batches of 10,000, model load and import times, batch memory.

`--instructions` counts CPU instructions per evaluation under valgrind's callgrind (a
run of N evaluations minus a run of 0, divided by N), which does not depend on what else
the machine is doing; valgrind is installed with apt-get when missing.

Run: .venv/bin/python benchmarks/fis_eval_bench.py [--shipped] [--quick] [--instructions]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fis_evaluator_before import EvaluatorBefore  # noqa: E402
from fis_helpers import lathe_grid_model  # noqa: E402
from fis_plain_loop import lean_loop_factory, nested_loop_factory, plain_loop_factory  # noqa: E402
from guidelube.fis import (  # noqa: E402
    Evaluator,
    FisEvaluationError,
    FisModel,
    dump_fis_bytes,
    parse_fis_bytes,
)

LO = np.array([250.0, 0.5, 0.1])
HI = np.array([1000.0, 1.5, 0.5])


SHIPPED = ("friction_default", "current_default", "friction_faithful", "current_faithful")


def shipped_model(name: str) -> FisModel:
    from importlib import resources

    from guidelube.fis import load_fis

    return load_fis(str(resources.files("guidelube") / "models" / f"{name}.json"))


def skfuzzy_parts_factory(model: FisModel) -> Callable[[list[float]], tuple[float, ...]]:
    """scikit-fuzzy's own parts for a Sugeno grid of bells: `skfuzzy.gbellmf` for every
    MF (one call per MF, on the input as a one-element array, as its API takes), the
    grid's firing strengths as an outer product, and a numpy weighted average of the
    first-order consequents; the same contract as the floor (finite check, clamping with
    the given values reported, the log transform, the firing total returned)."""
    import skfuzzy as fuzz

    names = [i.name for i in model.inputs]
    lo = np.array([i.range[0] for i in model.inputs], dtype=float)
    hi = np.array([i.range[1] for i in model.inputs], dtype=float)
    log = np.array([i.transform == "log" for i in model.inputs])
    if any(mf.type != "gbellmf" for inp in model.inputs for mf in inp.mfs):
        raise ValueError(f"{model.name}: the scikit-fuzzy peer is written for bell MFs")
    mfs = [[tuple(float(p) for p in mf.params) for mf in inp.mfs] for inp in model.inputs]
    cons = np.array(model.rules.consequents, dtype=float)  # type: ignore[union-attr]
    coef, const = (cons[:, :-1], cons[:, -1]) if model.order == 1 else (None, cons[:, 0])
    gbellmf = fuzz.gbellmf

    def evaluate(values: list[float]) -> tuple[float, ...]:
        x = np.asarray(values, dtype=float)
        if not np.isfinite(x).all():
            raise FisEvaluationError("inputs must be finite")
        out = (x < lo) | (x > hi)
        clamped = {names[i]: float(x[i]) for i in np.flatnonzero(out)}
        u = np.clip(x, lo, hi)
        u[log] = np.log(u[log])
        w = np.ones(1)
        for i, params in enumerate(mfs):
            ui = u[i : i + 1]
            mu = np.concatenate([gbellmf(ui, a, b, c) for a, b, c in params])
            w = np.multiply.outer(w, mu).ravel()  # the grid's rule order, last input fastest
        total = float(w.sum())
        if not total > 0.0:
            raise FisEvaluationError("no rule fires")
        z = const if coef is None else coef @ u + const
        return float(np.average(z, weights=w)), bool(clamped), clamped, total  # type: ignore[return-value]

    return evaluate


def per_call_us(
    fns: dict[str, Callable[[list[float]], object]], samples: list[list[float]], repeats: int
) -> dict[str, float]:
    """Median over repeats of the mean time per call across the samples, microseconds.
    The candidates take turns within each repeat, so a load spike from another process
    on this shared machine hits all of them rather than one."""
    results: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for s in samples:
                fn(s)
            results[name].append((time.perf_counter() - t0) / len(samples) * 1e6)
    return {name: statistics.median(v) for name, v in results.items()}


COUNTED = ("evaluate", "evaluate_numpy", "lean", "nested", "plain", "before")


def batch_peak_memory() -> list[tuple[str, int, float, float]]:
    """Peak traced allocation of evaluate_batch beyond its inputs (tracemalloc sees numpy's
    buffers): (rule form, N, peak MB, of which results MB). The chunking should make the
    part beyond the results independent of N."""
    import tracemalloc

    from fis_helpers import explicit_rules_from_grid

    rows = []
    for form, data in (
        ("grid", lathe_grid_model()),
        ("rule list", explicit_rules_from_grid(lathe_grid_model())),
    ):
        ev = Evaluator(FisModel.model_validate(data))
        for n in (10_000, 1_000_000):
            X = np.random.default_rng(1).uniform(LO, HI, size=(n, 3))
            tracemalloc.start()
            values, mask = ev.evaluate_batch(X)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            rows.append((form, n, peak / 1e6, (values.nbytes + mask.nbytes) / 1e6))
    return rows


def candidates(model: FisModel) -> dict[str, Callable[[list[float]], object]]:
    """Every single-sample candidate for one model, by its short name."""
    ev = Evaluator(model)
    out: dict[str, Callable[[list[float]], object]] = {
        "evaluate": ev.evaluate,
        "before": EvaluatorBefore(model).evaluate,
        "plain": plain_loop_factory(model),
        "nested": nested_loop_factory(model),
        "lean": lean_loop_factory(model),
        "evaluate_numpy": ev.evaluate_numpy,
    }
    try:
        out["skfuzzy_parts"] = skfuzzy_parts_factory(model)
    except ImportError:  # scikit-fuzzy comes with guidelube-tools, not with the box
        pass
    return out


def count_run(candidate: str, n: int, model_name: str = "") -> None:
    """Set up, then evaluate n samples with one candidate inside functools.reduce, the
    only part callgrind counts (--toggle-collect=functools_reduce)."""
    import functools
    import gc

    model = shipped_model(model_name) if model_name else FisModel.model_validate(lathe_grid_model())
    if candidate == "empty":  # the driver alone: reduce calling a function that returns
        def fn(s: list[float]) -> object:
            return s
    elif candidate == "skfuzzy_parts":
        fn = skfuzzy_parts_factory(model)
    else:
        fn = {
            "evaluate": lambda: Evaluator(model).evaluate,
            "evaluate_numpy": lambda: Evaluator(model).evaluate_numpy,
            "before": lambda: EvaluatorBefore(model).evaluate,
            "plain": lambda: plain_loop_factory(model),
            "nested": lambda: nested_loop_factory(model),
            "lean": lambda: lean_loop_factory(model),
        }[candidate]()
    lo = [i.range[0] for i in model.inputs]
    hi = [i.range[1] for i in model.inputs]
    samples = np.random.default_rng(7).uniform(lo, hi, size=(max(n, 1), len(lo))).tolist()
    fn(samples[0])  # warm: first-call costs belong to set-up, not to the per-call count
    # what set-up built is frozen, so a garbage collection during the loop scans only the
    # loop's own objects
    gc.collect()
    gc.freeze()
    functools.reduce(lambda _, s: fn(s), samples[:n], None)


def ensure_valgrind() -> None:
    """valgrind for the instruction counts: installed from the system packages if missing
    (a benchmark's tool, not the project's)."""
    import shutil

    if shutil.which("valgrind"):
        return
    apt = ["apt-get", "install", "-y", "valgrind"]
    if os.geteuid() != 0:
        apt = ["sudo", *apt]
    print("valgrind missing: " + " ".join(apt), file=sys.stderr)
    subprocess.run(apt, check=True)


def instructions_per_call(candidate: str, n: int = 300, model_name: str = "") -> float:
    """Instructions per call of one candidate: callgrind counting only inside the loop's
    functools.reduce, divided by n, less the driver's own cost (the same loop calling a
    function that returns its argument)."""
    driver = 0.0 if candidate == "empty" else _driver_per_call(n, model_name)
    return _collected(candidate, n, model_name) / n - driver


_DRIVER: dict[tuple[int, str], float] = {}


def _driver_per_call(n: int, model_name: str) -> float:
    if (n, model_name) not in _DRIVER:
        _DRIVER[(n, model_name)] = _collected("empty", n, model_name) / n
    return _DRIVER[(n, model_name)]


def _collected(candidate: str, n: int, model_name: str) -> int:
    import re
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            [
                "valgrind",
                "--tool=callgrind",
                "--collect-atstart=no",
                "--toggle-collect=functools_reduce",
                f"--callgrind-out-file={tmp}/cg.out",
                sys.executable,
                __file__,
                "--count",
                candidate,
                str(n),
                *([model_name] if model_name else []),
            ],
            capture_output=True,
            text=True,
            check=True,
            # a fixed hash seed: dict and set layouts, hence the counts, repeat
            env={**os.environ, "PYTHONHASHSEED": "0"},
        )
    m = re.search(r"Collected : (\d+)", out.stderr)
    if not m:
        raise RuntimeError(f"no instruction count from callgrind: {out.stderr[-400:]}")
    return int(m.group(1))


def _same_numbers(fns: dict[str, Callable[[list[float]], object]], samples: list[list[float]],
                  name: str) -> None:
    for s in samples:
        want = fns["evaluate"](s)
        for cand, fn in fns.items():
            got = fn(s)
            for k in (0, 3):  # the value and the firing total
                assert math.isclose(got[k], want[k], rel_tol=1e-12), (name, cand, s)  # type: ignore[index]


SHIPPED_COUNTED = ("evaluate", "lean", "nested", "plain", "before")
FLOORS = ("lean", "nested", "plain")


def shipped_table(repeats: int, instructions: bool, with_skfuzzy: bool) -> int:
    """Every model the package ships: the controller's evaluate against its floor (the
    cheaper plain loop), the evaluate before issue 29 and scikit-fuzzy's parts."""
    if instructions:
        ensure_valgrind()
    print(f"load at start: {os.getloadavg()}")
    print("every shipped model, single sample (samples inside the ranges):")
    for name in SHIPPED:
        model = shipped_model(name)
        fns = candidates(model)
        fns.pop("evaluate_numpy")
        if not with_skfuzzy:
            fns.pop("skfuzzy_parts", None)
        lo = [i.range[0] for i in model.inputs]
        hi = [i.range[1] for i in model.inputs]
        samples = np.random.default_rng(11).uniform(lo, hi, size=(2000, len(lo))).tolist()
        _same_numbers(fns, samples[:200], name)
        t = per_call_us(fns, samples, repeats)
        floor = min(t[f] for f in FLOORS)
        print(f"  {name}: wall us per call (median of {repeats}, in turns): "
              + ", ".join(f"{k} {v:.2f}" for k, v in t.items())
              + f"; evaluate / floor x{t['evaluate'] / floor:.2f}"
              + (f"; skfuzzy_parts / evaluate x{t['skfuzzy_parts'] / t['evaluate']:.1f}"
                 if "skfuzzy_parts" in t else ""))
        if instructions:
            k = {c: instructions_per_call(c, 300, name) for c in SHIPPED_COUNTED}
            if with_skfuzzy and "skfuzzy_parts" in fns:
                k["skfuzzy_parts"] = instructions_per_call("skfuzzy_parts", 100, name)
            kfloor = min(k[f] for f in FLOORS)
            print(f"  {name}: instructions per call: "
                  + ", ".join(f"{c} {v:,.0f}" for c, v in k.items())
                  + f"; evaluate / floor x{k['evaluate'] / kfloor:.3f}"
                  + f"; before / floor x{k['before'] / kfloor:.3f}"
                  + (f"; skfuzzy_parts / evaluate x{k['skfuzzy_parts'] / k['evaluate']:.1f}"
                     if "skfuzzy_parts" in k else ""))
        sys.stdout.flush()
    print(f"load at end: {os.getloadavg()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument(
        "--instructions", action="store_true", help="also count instructions (valgrind)"
    )
    parser.add_argument("--count", nargs="+", metavar="ARG", help=argparse.SUPPRESS)
    parser.add_argument("--shipped", action="store_true",
                        help="only: every shipped model's evaluate against its floor and peers")
    parser.add_argument("--no-skfuzzy", action="store_true",
                        help="--shipped without the scikit-fuzzy peer (its import is slow "
                        "under valgrind)")
    parser.add_argument("--memory-only", action="store_true", help="only the batch memory table")
    args = parser.parse_args()
    if args.count:
        count_run(args.count[0], int(args.count[1]), *args.count[2:3])
        return 0
    if args.shipped:
        return shipped_table(3 if args.quick else 7, args.instructions, not args.no_skfuzzy)
    print("evaluate_batch peak memory beyond the input array (tracemalloc):")
    for form, n, peak, results in batch_peak_memory():
        print(f"  {form:9s} N={n:>9,}  peak {peak:6.1f} MB, of which results {results:5.1f} MB")
    if args.memory_only:
        return 0
    repeats = 3 if args.quick else 7

    model = FisModel.model_validate(lathe_grid_model())
    ev = Evaluator(model)
    rng = np.random.default_rng(2026)
    X = rng.uniform(LO, HI, size=(10_000, 3))
    samples = X[:2000].tolist()
    fns = candidates(model)
    _same_numbers(fns, samples[:200], "lathe grid")
    single = per_call_us(fns, samples, repeats)
    batch_ms = (
        statistics.median(timeit.repeat(lambda: ev.evaluate_batch(X), number=1, repeat=repeats))
        * 1e3
    )
    text = dump_fis_bytes(model)
    load_ms = (
        statistics.median(
            timeit.repeat(lambda: parse_fis_bytes(text, "m.json"), number=20, repeat=repeats)
        )
        / 20
        * 1e3
    )
    import_ms = statistics.median(
        float(
            subprocess.run(
                [
                    sys.executable,
                    "-c",
                    "import time; t=time.perf_counter(); import guidelube.fis; "
                    "print((time.perf_counter()-t)*1e3)",
                ],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        )
        for _ in range(5)
    )

    ours = single["evaluate"]
    print("single sample, 48-rule 3-input model (median of repeats, per call):")
    for name, us in single.items():
        print(f"  {name:20s} {us:10,.2f} us   x{us / ours:.2f} of evaluate")
    print("10,000 samples:")
    print(f"  evaluate_batch       {batch_ms:10.1f} ms   x1.00")
    for name, us in single.items():
        ms = us * 10_000 / 1e3
        print(f"  {name:20s} {ms:10.1f} ms   x{ms / batch_ms:.1f} (10,000 single calls)")
    print(f"model file load (parse + validate, 48 rules)    {load_ms:10.2f} ms")
    print(f"import guidelube.fis (fresh interpreter)        {import_ms:10.1f} ms")
    if args.instructions:
        print("instructions per single evaluation (callgrind, load-independent):")
        ensure_valgrind()
        counted = {c: instructions_per_call(c) for c in COUNTED}
        for c, k in counted.items():
            print(f"  {c:45s} {k:14,.0f}   x{k / counted['evaluate']:.2f} of evaluate")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
