"""What scripts/build-models does with a model it rebuilt: keep the file in place when the
rebuild is the same model, write the rebuild when it is not.

Training is floating-point arithmetic whose sums another CPU or BLAS kernel orders
differently: the source's interpolating set-up (`--faithful`, 50 epochs of steps on 225
parameters) comes out with parameters a few 1e-7 to 1e-6 apart (OpenBLAS's Nehalem kernel
against Haswell on the same machine); the cross-validated default ones, a few 1e-15.
Bit-for-bit equality of the files would hold only on the CPU that built them, so "the same
model" is:

- the same structure: every key, list length, string, integer, boolean and null equal
  (names, units, MF types and counts, rules, set-up, options, data hash, trainer version);
- every number within `PARAM_REL_TOL` of its own magnitude (a number under a millionth of
  the largest in its list is held to that millionth: a coefficient that is zero up to
  rounding carries no relative precision);
- `identity` is derived (the content hash) and `provenance.created` says when, not what:
  neither is compared. A kept file keeps both, so its identity stays what the box knows.

The training summaries (docs/models/metrics-<model>.md) print 4 significant digits; they
are the same when their text is equal outside the numbers and each number is within
`SUMMARY_REL_TOL` (one unit in the 4th digit, which last-digit noise can cross).

    python -m guidelube_tools.anfis.rebuild model REBUILT TARGET
    python -m guidelube_tools.anfis.rebuild summary REBUILT TARGET

copies REBUILT over TARGET unless TARGET exists and is the same; prints one line saying
which, and why.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from pathlib import Path
from typing import Any

# Measured on this project's machine: 1.45e-6 at most (friction_faithful, Nehalem against
# Haswell kernels), so 1e-4 leaves two orders of magnitude for other CPUs and BLAS builds,
# and is still far below anything a model's error notices (docs/trainer.md).
PARAM_REL_TOL = 1e-4
# a near-zero number in a list is held to this fraction of the list's largest
NEAR_ZERO_FRACTION = 1e-6
# the summaries print 4 significant digits: one unit in the last is at most 1e-3 relative
SUMMARY_REL_TOL = 1e-3
IGNORED = {("identity",), ("provenance", "created")}

_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def model_differences(rebuilt: Any, target: Any, rel_tol: float = PARAM_REL_TOL,
                      limit: int = 5) -> tuple[list[str], float]:
    """How two FIS files' JSON data differ beyond the tolerance (at most `limit` lines, a
    path each), and the largest relative difference of their numbers."""
    problems: list[str] = []
    worst = [0.0]

    def walk(a: Any, b: Any, path: tuple[str | int, ...]) -> None:
        if len(problems) >= limit or path in IGNORED:
            return
        where = _path(path)
        if isinstance(a, dict) and isinstance(b, dict):
            if a.keys() != b.keys():
                keys = sorted(set(a) ^ set(b))
                problems.append(f"{where}: keys {keys} in one file only")
                return
            for k in a:
                walk(a[k], b[k], (*path, k))
        elif isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                problems.append(f"{where}: {len(a)} entries, was {len(b)}")
                return
            numbers = [abs(v) for v in a + b if _is_number(v)]
            floor = NEAR_ZERO_FRACTION * max(numbers, default=0.0)
            for i, (u, v) in enumerate(zip(a, b, strict=True)):
                if _is_number(u) and _is_number(v):
                    number(u, v, (*path, i), floor)
                else:
                    walk(u, v, (*path, i))
        elif _is_number(a) and _is_number(b):
            number(a, b, path, 0.0)
        elif a != b or type(a) is not type(b):
            problems.append(f"{where}: {a!r}, was {b!r}")

    def number(a: float, b: float, path: tuple[str | int, ...], floor: float) -> None:
        if isinstance(a, int) and isinstance(b, int) and not isinstance(a, bool):
            if a != b:
                problems.append(f"{_path(path)}: {a}, was {b}")
            return
        if a == b:
            return
        scale = max(abs(a), abs(b), floor)
        rel = abs(a - b) / scale if scale > 0 and math.isfinite(scale) else math.inf
        worst[0] = max(worst[0], rel)
        if not rel <= rel_tol:
            problems.append(f"{_path(path)}: {a!r}, was {b!r} ({rel:.2g} relative, over {rel_tol:g})")

    walk(rebuilt, target, ())
    return problems, worst[0]


def summary_differences(rebuilt: str, target: str, rel_tol: float = SUMMARY_REL_TOL,
                        limit: int = 5) -> list[str]:
    """How two training summaries differ: text outside the numbers, or a number beyond
    the tolerance; one line each (the line number of the rebuilt text), at most `limit`."""
    a_lines, b_lines = rebuilt.splitlines(), target.splitlines()
    if len(a_lines) != len(b_lines):
        return [f"{len(a_lines)} lines, was {len(b_lines)}"]
    problems = []
    for n, (a, b) in enumerate(zip(a_lines, b_lines, strict=True), 1):
        if a == b:
            continue
        a_nums, b_nums = _NUMBER.findall(a), _NUMBER.findall(b)
        if _NUMBER.sub("#", a) != _NUMBER.sub("#", b) or len(a_nums) != len(b_nums):
            problems.append(f"line {n}: {a!r}, was {b!r}")
        else:
            for u, v in zip(a_nums, b_nums, strict=True):
                x, y = float(u), float(v)
                if abs(x - y) > rel_tol * max(abs(x), abs(y)):
                    problems.append(f"line {n}: {u}, was {v}")
                    break
        if len(problems) >= limit:
            break
    return problems


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _path(path: tuple[str | int, ...]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out or "(the file)"


def keep_or_write(kind: str, rebuilt: Path, target: Path) -> str:
    """Copy `rebuilt` over `target` unless `target` is the same (see the module's
    docstring); the line to print."""
    if target.exists():
        if kind == "model":
            try:
                old = json.loads(target.read_text("utf-8"))
            except (OSError, ValueError) as exc:
                problems, worst = [f"unreadable ({exc})"], 0.0
            else:
                problems, worst = model_differences(json.loads(rebuilt.read_text("utf-8")), old)
            if not problems:
                how = (f"largest relative difference {worst:.2g}, tolerance {PARAM_REL_TOL:g}"
                       if worst else "every number identical")
                return f"kept {target} (the rebuild is the same model: {how})"
        else:
            problems = summary_differences(rebuilt.read_text("utf-8"), target.read_text("utf-8"))
            if not problems:
                return f"kept {target} (the rebuild's summary is the same to its printed digits)"
        reason = "differs: " + "; ".join(problems)
    else:
        reason = "new"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(rebuilt, target)
    return f"wrote {target} ({reason})"


def main(argv: list[str]) -> int:
    if len(argv) != 3 or argv[0] not in ("model", "summary"):
        sys.stderr.write("usage: python -m guidelube_tools.anfis.rebuild model|summary "
                         "REBUILT TARGET\n")
        return 2
    try:
        sys.stderr.write(keep_or_write(argv[0], Path(argv[1]), Path(argv[2])) + "\n")
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"build-models: {argv[1]}: {exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
