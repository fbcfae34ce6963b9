"""MATLAB / Octave Sugeno `.fis` text files: read them into FisModel, write them back.

What is read: [System] (Name, Type='sugeno', Version, NumInputs, NumOutputs=1, NumRules,
AndMethod prod|min, OrMethod max|probor, ImpMethod, AggMethod, DefuzzMethod='wtaver'),
[Input<i>] (Name, Range, NumMFs, MF<j>='name':'type',[params] in MATLAB's parameter
order), [Output1] ('linear' [p_1 .. p_n r] or 'constant' [r] MFs, not mixed) and [Rules]
("a_1 .. a_n, o (weight) : connection", MF indices 1-based, 0 unused, negative NOT;
connection 1 AND, 2 OR). Lines starting with % or # are comments.

Exactness: a file in MATLAB's own layout (as writefis and this module write it) converts
to JSON and back to the same text, byte for byte. A genfis1-style rule base (the full grid
in genfis1 order, one output MF `out1mf<k>` per rule, weights 1, AND) becomes a
`{"grid": true}` rule set; any other rule base an explicit list that remembers each
rule's output MF name. The .fis format has no place for units, role, axis or provenance:
converting JSON to .fis drops them, and converting .fis to JSON fills them from the
names (`_rpm` -> rpm, ...) and the options given.

Numbers are written as the shortest text that reads back as the same double (integers
without a decimal point, as MATLAB writes them), so no digit is lost either way.
"""

from __future__ import annotations

import itertools
import math
import re
from typing import Any

from pydantic import ValidationError

from guidelube.fis.errors import FisFileError
from guidelube.fis.io import format_validation_error
from guidelube.fis.model import MF_PARAMS, FisModel, GridRules, Rule
from guidelube.limits import (
    MAX_INPUTS,
    MAX_MFS_PER_INPUT,
    MAX_MODEL_FILE_BYTES,
    MAX_RULES,
    printable_line,
)

# section and MF numbers have at most 4 digits (the limits are far below 9999): a
# thousand-digit "Input" number is not a section, and is reported as such
_SECTION = re.compile(r"^\[(System|Input(\d{1,4})|Output(\d{1,4})|Rules)\]$", re.IGNORECASE)
_KEY = re.compile(r"^([A-Za-z][A-Za-z0-9]*)\s*=\s*(.*)$")
_MF = re.compile(r"^'([^']*)'\s*:\s*'([^']*)'\s*,\s*\[([^\]]*)\]$")
_RULE = re.compile(r"^([-+0-9\s]+),([-+0-9\s]+)\(\s*([^)]*)\)\s*:\s*([0-9]+)$")

# Unit guesses from the naming convention (units in names), for .fis files that carry none.
_UNIT_SUFFIXES = (
    ("_mm_rev", "mm/rev"),
    ("_rpm", "rpm"),
    ("_mm", "mm"),
    ("_a", "A"),
    ("_n", "N"),
    ("_s", "s"),
    ("_c", "degC"),
)


def unit_from_name(name: str) -> str:
    lower = name.lower()
    for suffix, unit in _UNIT_SUFFIXES:
        if lower.endswith(suffix):
            return unit
    return ""


def format_number(x: float) -> str:
    """Shortest text that reads back as the same double; integers as MATLAB writes them."""
    if x == 0:
        return "0"
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _vector(values: list[float] | tuple[float, ...]) -> str:
    return "[" + " ".join(format_number(float(v)) for v in values) + "]"


# --- reading ---------------------------------------------------------------------------


class _Section:
    def __init__(self, title: str, line: int) -> None:
        self.title = title
        self.line = line
        self.keys: dict[str, tuple[str, int]] = {}
        self.mfs: dict[int, tuple[str, int]] = {}
        self.rules: list[tuple[str, int]] = []


def _split_sections(text: str, source: str) -> dict[str, _Section]:
    sections: dict[str, _Section] = {}
    current: _Section | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(("%", "#")):
            continue
        m = _SECTION.match(line)
        if m:
            title = m.group(1)
            title = (
                title[0].upper() + title[1:].lower()
                if not m.group(2) and not m.group(3)
                else (f"Input{int(m.group(2))}" if m.group(2) else f"Output{int(m.group(3))}")
            )
            if title in sections:
                raise FisFileError(f"{source}: line {lineno}: section [{title}] appears twice")
            current = sections[title] = _Section(title, lineno)
            continue
        if current is None:
            raise FisFileError(f"{source}: line {lineno}: text before the first [section]")
        if current.title == "Rules":
            current.rules.append((line, lineno))
            continue
        km = _KEY.match(line)
        if not km:
            shown = printable_line(repr(line), 80)
            raise FisFileError(f"{source}: line {lineno}: expected Key=value, got {shown}")
        key, value = km.group(1), km.group(2).strip()
        mfm = re.fullmatch(r"MF(\d{1,4})", key, re.IGNORECASE)
        if mfm:
            j = int(mfm.group(1))
            if j in current.mfs:
                raise FisFileError(f"{source}: line {lineno}: [{current.title}] MF{j} twice")
            current.mfs[j] = (value, lineno)
            continue
        canon = key[0].upper() + key[1:]
        if canon in current.keys:
            raise FisFileError(f"{source}: line {lineno}: [{current.title}] {key} twice")
        current.keys[canon] = (value, lineno)
    return sections


class _Reader:
    def __init__(self, sections: dict[str, _Section], source: str) -> None:
        self.sections = sections
        self.source = source

    def fail(self, where: str, msg: str, line: int | None = None) -> FisFileError:
        at = f"line {line}: " if line is not None else ""
        return FisFileError(f"{self.source}: {at}{where}: {msg}")

    def raw(self, sec: _Section, key: str, required: bool = True) -> tuple[str, int] | None:
        if key not in sec.keys:
            if required:
                raise self.fail(f"[{sec.title}] {key}", "required key is missing", sec.line)
            return None
        return sec.keys[key]

    def string(self, sec: _Section, key: str, default: str | None = None) -> str:
        got = self.raw(sec, key, required=default is None)
        if got is None:
            assert default is not None
            return default
        value, line = got
        if len(value) >= 2 and value[0] == value[-1] == "'":
            return value[1:-1]
        raise self.fail(f"[{sec.title}] {key}", f"expected a quoted string, got {value}", line)

    def integer(self, sec: _Section, key: str, limit: int) -> int:
        """An integer from 0 to `limit` (guidelube.limits): a count beyond it is refused
        before anything is sized by it."""
        got = self.raw(sec, key)
        assert got is not None
        value, line = got
        try:
            n = int(value) if len(value) <= 18 else None
        except ValueError:
            n = None
        if n is None:
            raise self.fail(
                f"[{sec.title}] {key}",
                f"expected an integer, got {printable_line(value, 40)}",
                line,
            )
        if not 0 <= n <= limit:
            raise self.fail(
                f"[{sec.title}] {key}",
                f"{n}: must be from 0 to {limit} (docs/fis.md, Limits)",
                line,
            )
        return n

    def numbers(self, text: str, where: str, line: int) -> list[float]:
        body = text.strip()
        if body.startswith("[") and body.endswith("]"):
            body = body[1:-1]
        out = []
        for tok in body.replace(",", " ").split():
            try:
                v = float(tok)
            except ValueError:
                raise self.fail(where, f"not a number: {tok!r}", line) from None
            if not math.isfinite(v):
                raise self.fail(where, f"{tok} is not a finite number", line)
            out.append(v)
        return out

    def vector(self, sec: _Section, key: str) -> list[float]:
        got = self.raw(sec, key)
        assert got is not None
        value, line = got
        return self.numbers(value, f"[{sec.title}] {key}", line)

    def mfs(self, sec: _Section, limit: int) -> list[tuple[str, str, list[float], int]]:
        count = self.integer(sec, "NumMFs", limit)
        found = sorted(sec.mfs)
        if found != list(range(1, count + 1)):
            raise self.fail(
                f"[{sec.title}] NumMFs",
                f"says {count}, the section has MF{', MF'.join(str(j) for j in found) or ' none'}",
                sec.keys["NumMFs"][1],
            )
        out = []
        for j in found:
            value, line = sec.mfs[j]
            m = _MF.match(value)
            if not m:
                raise self.fail(
                    f"[{sec.title}] MF{j}",
                    f"expected 'name':'type',[params], got {printable_line(value, 80)}",
                    line,
                )
            params = self.numbers(m.group(3), f"[{sec.title}] MF{j}", line)
            out.append((m.group(1), m.group(2), params, line))
        return out


def _translate(message: str, source: str) -> str:
    # Model locations -> .fis sections, so the message points into the file the user has.
    def input_mf(m: re.Match[str]) -> str:
        return f"[Input{int(m.group(1)) + 1}] MF{int(m.group(2)) + 1}"

    text = re.sub(r"inputs\[(\d+)\]\.mfs\[(\d+)\](\.params|\.name)?", input_mf, message)
    text = re.sub(
        r"inputs\[(\d+)\]\.(name|range)",
        lambda m: f"[Input{int(m.group(1)) + 1}] {m.group(2).capitalize()}",
        text,
    )
    text = re.sub(r"inputs\[(\d+)\]", lambda m: f"[Input{int(m.group(1)) + 1}]", text)
    text = re.sub(r"rules\[(\d+)\]\.?", lambda m: f"[Rules] rule {int(m.group(1)) + 1} ", text)
    text = text.replace("output.name", "[Output1] Name").replace("output.range", "[Output1] Range")
    return text.replace(" :", ":")


def parse_matlab_fis(
    data: bytes,
    source: str,
    *,
    role: str | None = None,
    axis: str = "z",
    provenance: dict[str, Any] | None = None,
) -> FisModel:
    """Read a MATLAB/Octave Sugeno .fis file; errors are one line naming file and place."""
    if len(data) > MAX_MODEL_FILE_BYTES:
        raise FisFileError(
            f"{source}: larger than the limit of {MAX_MODEL_FILE_BYTES} bytes for a model file"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # MATLAB writes the platform's encoding
    sections = _split_sections(text, source)
    rd = _Reader(sections, source)
    if "System" not in sections:
        raise FisFileError(f"{source}: no [System] section (not a MATLAB .fis file)")
    system = sections["System"]
    fis_type = rd.string(system, "Type")
    if fis_type.lower() != "sugeno":
        raise rd.fail(
            "[System] Type", f"'{fis_type}': only Sugeno systems can be converted", system.line
        )
    n_in = rd.integer(system, "NumInputs", MAX_INPUTS)
    n_out = rd.integer(system, "NumOutputs", 16)
    if n_out != 1:
        raise rd.fail("[System] NumOutputs", f"{n_out}: exactly one output is supported")
    and_method = rd.string(system, "AndMethod", "prod")
    or_method = rd.string(system, "OrMethod", "probor")
    defuzz = rd.string(system, "DefuzzMethod", "wtaver")
    for key, value, allowed in (
        ("AndMethod", and_method, ("prod", "min")),
        ("OrMethod", or_method, ("max", "probor")),
        ("DefuzzMethod", defuzz, ("wtaver",)),
    ):
        if value not in allowed:
            raise rd.fail(
                f"[System] {key}",
                f"'{value}' is not supported (use {' or '.join(allowed)})",
                system.keys[key][1],
            )

    agg = rd.string(system, "AggMethod", "sum")
    if agg != "sum":
        # MATLAB's weighted average sums the rules; Octave's toolkit instead combines rules
        # whose outputs coincide by this method. Guessing which was meant is not safe.
        raise rd.fail(
            "[System] AggMethod",
            f"'{agg}' is not supported for a Sugeno system: the output would depend on the "
            "tool (MATLAB sums the rules, Octave combines equal rule outputs by "
            f"'{agg}'); set AggMethod='sum' if the weighted average is meant",
            system.keys["AggMethod"][1],
        )
    inputs = []
    for i in range(1, n_in + 1):
        sec = sections.get(f"Input{i}")
        if sec is None:
            raise rd.fail("[System] NumInputs", f"says {n_in}, there is no [Input{i}] section")
        name = rd.string(sec, "Name")
        rng = rd.vector(sec, "Range")
        if len(rng) != 2:
            raise rd.fail(f"[Input{i}] Range", f"expected [lo hi], got {len(rng)} numbers")
        mfs = []
        for j, (mf_name, mf_type, params, line) in enumerate(
            rd.mfs(sec, MAX_MFS_PER_INPUT), start=1
        ):
            if mf_type not in MF_PARAMS:
                raise rd.fail(
                    f"[Input{i}] MF{j}",
                    f"membership type '{mf_type}' is not supported ({', '.join(MF_PARAMS)})",
                    line,
                )
            mfs.append({"name": mf_name, "type": mf_type, "params": params})
        inputs.append({"name": name, "unit": unit_from_name(name), "range": rng, "mfs": mfs})
    extra = [t for t in sections if t.startswith("Input") and int(t[5:]) > n_in]
    if extra:
        raise rd.fail("[System] NumInputs", f"says {n_in}, the file also has [{extra[0]}]")

    out_sec = sections.get("Output1")
    if out_sec is None:
        raise FisFileError(f"{source}: no [Output1] section")
    out_name = rd.string(out_sec, "Name")
    out_range = rd.vector(out_sec, "Range")
    out_mfs = rd.mfs(out_sec, MAX_RULES)
    kinds = {t for _, t, _, _ in out_mfs}
    if not kinds <= {"linear", "constant"}:
        bad = sorted(kinds - {"linear", "constant"})[0]
        raise rd.fail("[Output1]", f"output MF type '{bad}' is not Sugeno (linear or constant)")
    if len(kinds) > 1:
        raise rd.fail("[Output1]", "mixes linear and constant output MFs; use one kind")
    order = 1 if kinds == {"linear"} else 0
    want = n_in + 1 if order == 1 else 1
    for j, (_, kind, params, line) in enumerate(out_mfs, start=1):
        if len(params) != want:
            raise rd.fail(
                f"[Output1] MF{j}",
                f"{kind} expects {want} parameters, got {len(params)}",
                line,
            )

    rules_sec = sections.get("Rules")
    if rules_sec is None:
        raise FisFileError(f"{source}: no [Rules] section")
    n_rules = rd.integer(system, "NumRules", MAX_RULES)
    if len(rules_sec.rules) != n_rules:
        raise rd.fail("[System] NumRules", f"says {n_rules}, [Rules] has {len(rules_sec.rules)}")
    parsed_rules = []
    for k, (line_text, line) in enumerate(rules_sec.rules, start=1):
        m = _RULE.match(line_text)
        if not m:
            raise rd.fail(
                f"[Rules] rule {k}",
                f"expected 'a1 .. an, out (weight) : connection', got {line_text!r}",
                line,
            )
        try:
            ante = [int(t) for t in m.group(1).split()]
            outs = [int(t) for t in m.group(2).split()]
        except ValueError:
            raise rd.fail(
                f"[Rules] rule {k}", "MF indices must be integers like 1, 0 or -2", line
            ) from None
        if len(ante) > MAX_INPUTS or any(abs(a) > MAX_MFS_PER_INPUT for a in ante):
            raise rd.fail(f"[Rules] rule {k}", "MF index or count beyond the limits", line)
        weights = rd.numbers(m.group(3), f"[Rules] rule {k}", line)
        conn = int(m.group(4)) if len(m.group(4)) <= 4 else 0
        if len(outs) != 1 or not 1 <= outs[0] <= len(out_mfs):
            raise rd.fail(
                f"[Rules] rule {k}",
                f"output MF {' '.join(map(str, outs))} does not exist "
                f"([Output1] has {len(out_mfs)} MFs)",
                line,
            )
        if len(weights) != 1:
            raise rd.fail(f"[Rules] rule {k}", "expected one weight in parentheses", line)
        if conn not in (1, 2):
            raise rd.fail(
                f"[Rules] rule {k}", f"connection {conn}: must be 1 (AND) or 2 (OR)", line
            )
        parsed_rules.append((ante, outs[0], weights[0], conn, line))

    rules: Any = _grid_if_genfis1(inputs, out_mfs, parsed_rules)
    output_mf_order = None
    if rules is None:
        names = [n for n, _, _, _ in out_mfs]
        if len(set(names)) == len(names):
            output_mf_order = names
        rules = [
            {
                "antecedent": ante,
                "consequent": out_mfs[o - 1][2],
                "weight": w,
                "connection": "and" if conn == 1 else "or",
                "output_mf": out_mfs[o - 1][0],
            }
            for ante, o, w, conn, _ in parsed_rules
        ]

    output: dict[str, Any] = {"name": out_name, "unit": unit_from_name(out_name)}
    if len(out_range) == 2:
        output["range"] = out_range
    name = rd.string(system, "Name")
    if role is None:
        lower = out_name.lower()
        role = "current" if "current" in lower else "friction" if "friction" in lower else "unknown"
    data_model: dict[str, Any] = {
        "format": "guidelube-fis",
        "format_version": 1,
        "name": name or "unnamed",
        "role": role,
        "axis": axis,
        "inputs": inputs,
        "output": output,
        "order": order,
        "and_method": and_method,
        "or_method": or_method,
        "defuzz": defuzz,
        "rules": rules,
        "provenance": provenance
        or {"trainer": "matlab-fis-import", "options": {"source": source.rsplit("/", 1)[-1]}},
        "matlab": {
            "version": (rd.raw(system, "Version", required=False) or ("2.0", 0))[0],
            "imp_method": rd.string(system, "ImpMethod", "prod"),
            "agg_method": agg,
            "output_mf_order": output_mf_order,
        },
    }
    try:
        return FisModel.model_validate(data_model)
    except ValidationError as exc:
        raise FisFileError(_translate(format_validation_error(source, exc), source)) from None


def _grid_if_genfis1(
    inputs: list[dict[str, Any]],
    out_mfs: list[tuple[str, str, list[float], int]],
    rules: list[tuple[list[int], int, float, int, int]],
) -> dict[str, Any] | None:
    counts = [len(i["mfs"]) for i in inputs]
    n_grid = math.prod(counts)
    if len(rules) != n_grid or len(out_mfs) != n_grid:
        return None  # decided before the grid is built: at most MAX_RULES combinations
    grid = itertools.product(*(range(1, n + 1) for n in counts))
    for k, ((ante, o, w, conn, _), combo) in enumerate(zip(rules, grid, strict=True), start=1):
        if tuple(ante) != combo or o != k or w != 1.0 or conn != 1:
            return None
        if out_mfs[k - 1][0] != f"out1mf{k}":
            return None
    return {"grid": True, "consequents": [params for _, _, params, _ in out_mfs]}


# --- writing ---------------------------------------------------------------------------


def dump_matlab_fis(model: FisModel) -> str:
    """The model as MATLAB .fis text (Sugeno). Units, role, axis and provenance are not
    part of the .fis format and are not written. An input transform (ln x) has no place
    in a .fis file: written without it the file would evaluate another function, so such
    a model is refused."""
    for i, inp in enumerate(model.inputs):
        if inp.transform is not None:
            raise FisFileError(
                f"{model.name}: inputs[{i}] {inp.name!r} has transform {inp.transform!r}, "
                "which a MATLAB .fis file cannot hold (MATLAB would evaluate it on x, not "
                "ln x): keep this model as JSON"
            )
    n_in = len(model.inputs)
    kind = "linear" if model.order == 1 else "constant"
    # Output MFs and the rule lines that point at them.
    out_mfs: list[tuple[str, tuple[float, ...]]] = []
    rule_lines: list[str] = []
    if isinstance(model.rules, GridRules):
        counts = [len(i.mfs) for i in model.inputs]
        combos = itertools.product(*(range(1, n + 1) for n in counts))
        for k, (combo, c) in enumerate(zip(combos, model.rules.consequents, strict=True), 1):
            out_mfs.append((f"out1mf{k}", tuple(c)))
            rule_lines.append(f"{' '.join(map(str, combo))}, {k} (1) : 1")
    else:
        keys: list[tuple[str, tuple[float, ...]]] = []
        rule_keys = []
        for k, rule in enumerate(model.rules, 1):
            key = (rule.output_mf or f"out1mf{k}", tuple(rule.consequent))
            if rule.output_mf is None or key not in keys:
                keys.append(key)
            rule_keys.append(len(keys) - 1 if rule.output_mf is None else keys.index(key))
        order = (model.matlab.output_mf_order if model.matlab else None) or []
        ranked = sorted(
            range(len(keys)),
            key=lambda j: order.index(keys[j][0]) if keys[j][0] in order else len(order),
        )
        position = {j: p for p, j in enumerate(ranked, 1)}
        out_mfs = [keys[j] for j in ranked]
        rule_lines = [
            _rule_line(rule, position[j]) for rule, j in zip(model.rules, rule_keys, strict=True)
        ]
    _check_quotable(model, out_mfs)
    out_range = model.output.range or _consequent_span(out_mfs)
    matlab = model.matlab
    lines = [
        "[System]",
        f"Name='{model.name}'",
        "Type='sugeno'",
        f"Version={matlab.version if matlab else '2.0'}",
        f"NumInputs={n_in}",
        "NumOutputs=1",
        f"NumRules={len(rule_lines)}",
        f"AndMethod='{model.and_method}'",
        f"OrMethod='{model.or_method}'",
        f"ImpMethod='{matlab.imp_method if matlab else 'prod'}'",
        f"AggMethod='{matlab.agg_method if matlab else 'sum'}'",
        f"DefuzzMethod='{model.defuzz}'",
        "",
    ]
    for i, inp in enumerate(model.inputs, 1):
        lines += [
            f"[Input{i}]",
            f"Name='{inp.name}'",
            f"Range={_vector(inp.range)}",
            f"NumMFs={len(inp.mfs)}",
        ]
        lines += [
            f"MF{j}='{mf.name}':'{mf.type}',{_vector(mf.params)}" for j, mf in enumerate(inp.mfs, 1)
        ]
        lines.append("")
    lines += [
        "[Output1]",
        f"Name='{model.output.name}'",
        f"Range={_vector(out_range)}",
        f"NumMFs={len(out_mfs)}",
    ]
    lines += [f"MF{j}='{name}':'{kind}',{_vector(p)}" for j, (name, p) in enumerate(out_mfs, 1)]
    lines += ["", "[Rules]", *rule_lines]
    return "\n".join(lines) + "\n"


def _check_quotable(model: FisModel, out_mfs: list[tuple[str, tuple[float, ...]]]) -> None:
    # .fis delimits every name with single quotes and has no escape for them.
    names = [("name", model.name), ("output.name", model.output.name)]
    for i, inp in enumerate(model.inputs):
        names.append((f"inputs[{i}].name", inp.name))
        names += [(f"inputs[{i}].mfs[{j}].name", mf.name) for j, mf in enumerate(inp.mfs)]
    names += [(f"output MF {j}", n) for j, (n, _) in enumerate(out_mfs, 1)]
    for where, name in names:
        if "'" in name or "\n" in name:
            raise FisFileError(
                f"{model.name}: {where} = {name!r}: a .fis file cannot hold a quote or a "
                "line break in a name"
            )


def _rule_line(rule: Rule, out_index: int) -> str:
    conn = 1 if rule.connection == "and" else 2
    return (
        f"{' '.join(map(str, rule.antecedent))}, {out_index} "
        f"({format_number(rule.weight)}) : {conn}"
    )


def _consequent_span(out_mfs: list[tuple[str, tuple[float, ...]]]) -> tuple[float, float]:
    # A .fis output needs a Range; a JSON model may not state one. The span of the rule
    # constants is what MATLAB's own tools would show for a Sugeno output.
    constants = [p[-1] for _, p in out_mfs]
    lo, hi = min(constants), max(constants)
    return (lo, hi) if lo < hi else (lo - 1.0, hi + 1.0)
