"""The FIS parameter file model: what a Takagi-Sugeno model file may say, checked by pydantic.

This module owns the meaning of every field of a `guidelube-fis` file (format version 1)
and the consistency rules that JSON Schema cannot express (rule count against the grid,
consequent length against the order, a membership function that is zero on its whole
range). The JSON Schema in schemas/fis.schema.json is generated from this model
(guidelube.fis.schema) so the two cannot drift apart.

Conventions, fixed here once:
- Grid rules (`{"grid": true, "consequents": [...]}`) enumerate every combination of input
  membership functions in MATLAB genfis1's order: the LAST input varies fastest (rule k,
  0-based, uses MF `k // prod(n[i+1:]) % n[i]` of input i), like `itertools.product`.
- Explicit rule antecedents are 1-based MF indices, as in MATLAB's .fis [Rules] section:
  0 means "this input does not take part", a negative index -j means "NOT MF j"
  (membership 1 - mu).
- A first-order consequent is `[p_1, ..., p_n, r]`: y = sum(p_i * x_i) + r (MATLAB's
  'linear' output MF order); a zero-order consequent is `[r]` (MATLAB's 'constant').
- An input with `"transform": "log"` is seen by the model as u = ln(x): the value is
  clamped to the input's `range` (engineering units, so range, training domain and the
  extrapolation flag keep their meaning), then its MFs and its consequent coefficient act
  on u. Such a range must lie above 0. No transform (the field absent) is u = x.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    computed_field,
    field_validator,
    model_validator,
)

from guidelube.limits import (
    MAX_INPUTS,
    MAX_JSON_DEPTH,
    MAX_MFS_PER_INPUT,
    MAX_NAME_CHARS,
    MAX_PARAM_ABS,
    MAX_RULES,
    MAX_TEXT_CHARS,
    MIN_MF_WIDTH,
)

FORMAT_TAG = "guidelube-fis"
FORMAT_VERSION = 1
# Versions this build can read; anything else is refused rather than guessed at.
SUPPORTED_VERSIONS = (1,)

MfType = Literal["gbellmf", "gaussmf", "gauss2mf", "trimf", "trapmf", "sigmf"]

# Parameter names in MATLAB's order (the .fis files and the docs use these).
MF_PARAMS: dict[str, tuple[str, ...]] = {
    "gbellmf": ("a", "b", "c"),
    "gaussmf": ("sigma", "c"),
    "gauss2mf": ("sigma1", "c1", "sigma2", "c2"),
    "trimf": ("a", "b", "c"),
    "trapmf": ("a", "b", "c", "d"),
    "sigmf": ("a", "c"),
}

# Input and output names: free text as MATLAB allows ("Food-Quality"), but no quotes
# (they delimit names in .fis files), no commas (`fis eval --inputs a,b,c`), no control
# characters and no leading or trailing space. The lathe models use identifiers with the
# unit as suffix: speed_rpm, doc_mm, feed_mm_rev, current_a.
NAME_PATTERN = r"^[^'\",\s\x00-\x1f]([^'\",\x00-\x1f]*[^'\",\s\x00-\x1f])?$"

# A MF whose membership never reaches this on its input's range is dead: no rule using it
# can carry weight (a bell centred far outside the range never reaches exactly 0).
LIVE_MEMBERSHIP = 1e-6

# Tags of the two rule forms; they appear in pydantic's error locations and are dropped
# from the messages users see.
RULE_FORM_TAGS = frozenset({"grid-rules", "rule-list"})

# Every number of a model: a JSON number (not "125", not true), finite, and within
# guidelube.limits.MAX_PARAM_ABS, so that no membership or consequent can overflow.
Param = Annotated[float, Field(strict=True, ge=-MAX_PARAM_ABS, le=MAX_PARAM_ABS)]
Index = Annotated[int, Field(strict=True, ge=-MAX_MFS_PER_INPUT, le=MAX_MFS_PER_INPUT)]
ShortText = Annotated[str, Field(max_length=MAX_NAME_CHARS)]


def _first_duplicate(names: list[str]) -> int | None:
    """Index of the first name seen before (one pass: a file of many MFs stays linear)."""
    seen: set[str] = set()
    for k, name in enumerate(names):
        if name in seen:
            return k
        seen.add(name)
    return None


class _Strict(BaseModel):
    """Unknown keys are errors, values are frozen, NaN and infinity are refused."""

    # defer_build: a part's own validator is built only if the part is validated alone;
    # FisModel's covers them all (start-up time and memory on the box)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, defer_build=True)


def _mf_schema_extra(schema: dict[str, Any]) -> None:
    # Parameter counts per MF type, so that a JSON Schema validator refuses the same
    # malformed MFs the pydantic model does.
    schema["allOf"] = [
        {
            "if": {"properties": {"type": {"const": mf_type}}, "required": ["type"]},
            "then": {"properties": {"params": {"minItems": len(names), "maxItems": len(names)}}},
        }
        for mf_type, names in MF_PARAMS.items()
    ]


class MembershipFunction(_Strict):
    """One input membership function; params in MATLAB's order (see MF_PARAMS)."""

    model_config = ConfigDict(json_schema_extra=_mf_schema_extra)

    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS)
    type: MfType
    params: list[Param] = Field(max_length=16)  # the count per type: _check_params

    @model_validator(mode="after")
    def _check_params(self) -> MembershipFunction:
        names = MF_PARAMS[self.type]
        if len(self.params) != len(names):
            raise ValueError(
                f"params: {self.type} expects {len(names)} parameters "
                f"[{', '.join(names)}], got {len(self.params)}"
            )
        p = self.params
        if self.type == "gbellmf" and abs(p[0]) < MIN_MF_WIDTH:
            raise ValueError(f"params: gbellmf width |a| must be >= {MIN_MF_WIDTH:g}, got {p[0]:g}")
        if self.type == "gbellmf" and p[1] <= 0:
            # b <= 0 is no bell: membership grows away from the centre (or is constant)
            raise ValueError(f"params: gbellmf slope b must be > 0, got {p[1]:g}")
        if self.type == "gaussmf" and p[0] < MIN_MF_WIDTH:
            raise ValueError(f"params: gaussmf sigma must be >= {MIN_MF_WIDTH:g}, got {p[0]:g}")
        if self.type == "gauss2mf" and (p[0] < MIN_MF_WIDTH or p[2] < MIN_MF_WIDTH):
            raise ValueError(f"params: gauss2mf sigma1 and sigma2 must be >= {MIN_MF_WIDTH:g}")
        if self.type == "trimf" and not p[0] <= p[1] <= p[2]:
            raise ValueError("params: trimf needs a <= b <= c")
        if self.type == "trapmf" and not p[0] <= p[1] <= p[2] <= p[3]:
            raise ValueError("params: trapmf needs a <= b <= c <= d")
        return self


def _peak(mf_type: str, params: Sequence[float], points: Sequence[float],
          enough: float) -> float:
    """max() of the MF over the points, as max() takes it, but stopping once it reaches
    `enough`: max never decreases, so whether it ends below `enough` is the same, and below
    it the whole list was seen (the value in the error message is max's). Half the points
    on average (an MF peaks inside its range): the check runs for every model loaded."""
    from guidelube.fis.membership import SCALAR_FUNCTIONS

    f = SCALAR_FUNCTIONS[mf_type]  # membership_scalar's function, looked up once
    peak = f(points[0], *params)
    for x in points[1:]:
        if peak >= enough:
            break
        value = f(x, *params)
        if value > peak:
            peak = value
    return peak


# What an input's `transform` may be: ln(x) (a power-law or Kienzle-form model is linear
# in the logs of its inputs). Absent: the input is used as it is.
InputTransform = Literal["log"]


class InputVariable(_Strict):
    """One model input: its name (with unit suffix), unit, trained range (engineering
    units), MFs, and the transform the MFs and consequents see (None: x itself)."""

    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS, pattern=NAME_PATTERN)
    unit: ShortText = ""
    range: tuple[Param, Param]
    mfs: list[MembershipFunction] = Field(min_length=1, max_length=MAX_MFS_PER_INPUT)
    transform: InputTransform | None = Field(
        None, description='"log": the MFs and consequents act on ln(x); the range stays in x'
    )

    @property
    def model_range(self) -> tuple[float, float]:
        """The range in the coordinate the MFs and consequents use (ln x for "log")."""
        lo, hi = self.range
        if self.transform == "log":
            return math.log(lo), math.log(hi)
        return lo, hi

    @field_validator("range")
    @classmethod
    def _range_ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not value[0] < value[1]:
            raise ValueError(f"must have lo < hi, got [{value[0]:g}, {value[1]:g}]")
        return value

    @model_validator(mode="after")
    def _mfs_live_on_range(self) -> InputVariable:
        # A MF that is zero over the whole range can never fire: the file is broken
        # (often a MF in the wrong unit). Checked on a fine grid plus the MF's own
        # landmarks, so a narrow triangle between grid points is not missed.
        if self.transform == "log" and not self.range[0] > 0:
            raise ValueError(
                f"transform: log needs a range above 0, got [{self.range[0]:g}, {self.range[1]:g}]"
            )
        lo, hi = self.model_range
        dup = _first_duplicate([mf.name for mf in self.mfs])
        if dup is not None:
            raise ValueError(f"mfs[{dup}].name: duplicate MF name {self.mfs[dup].name!r}")
        grid = [lo + (hi - lo) * k / 512 for k in range(513)]
        for j, mf in enumerate(self.mfs):
            points = grid + [p for p in mf.params if lo <= p <= hi]
            peak = _peak(mf.type, mf.params, points, LIVE_MEMBERSHIP)
            if peak < LIVE_MEMBERSHIP:
                where = f"[{lo:g}, {hi:g}]" + (" (ln of the range)" if self.transform else "")
                raise ValueError(
                    f"mfs[{j}]: {mf.type} {mf.name!r} is zero everywhere on the range "
                    f"{where} (peak membership {peak:.3g})"
                )
        return self


class OutputVariable(_Strict):
    """The model output. `range` is informative (MATLAB carries one); it does not clamp."""

    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS, pattern=NAME_PATTERN)
    unit: ShortText = ""
    range: tuple[Param, Param] | None = None

    @field_validator("range")
    @classmethod
    def _range_ordered(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None and not value[0] < value[1]:
            raise ValueError(f"must have lo < hi, got [{value[0]:g}, {value[1]:g}]")
        return value


class GridRules(_Strict):
    """The full grid of rules, in genfis1 order (last input fastest), one consequent each."""

    grid: Literal[True]
    consequents: list[Annotated[list[Param], Field(max_length=MAX_INPUTS + 1)]] = Field(
        min_length=1, max_length=MAX_RULES
    )


class Rule(_Strict):
    """One explicit rule: 1-based MF index per input (0: not used, -j: NOT MF j)."""

    antecedent: list[Index] = Field(min_length=1, max_length=MAX_INPUTS)
    consequent: list[Param] = Field(max_length=MAX_INPUTS + 1)
    weight: float = Field(default=1.0, gt=0.0, le=1.0, strict=True)
    connection: Literal["and", "or"] = "and"
    # The .fis output MF this consequent came from, kept so a .fis round trip is exact.
    output_mf: ShortText | None = None


def _rule_form(value: Any) -> str | None:
    if isinstance(value, dict):
        return "grid-rules"
    if isinstance(value, list):
        return "rule-list"
    if isinstance(value, GridRules):
        return "grid-rules"
    return None


RuleSet = Annotated[
    Annotated[GridRules, Tag("grid-rules")]
    | Annotated[list[Rule], Tag("rule-list"), Field(max_length=MAX_RULES)],
    Discriminator(
        _rule_form,
        custom_error_type="rules_form",
        custom_error_message='must be {"grid": true, "consequents": [...]} or a list of rules',
    ),
]


class Provenance(_Strict):
    """How the model was made: data hash, trainer, its options and metrics, time."""

    data_sha256: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")
    trainer: str = Field(min_length=1)
    trainer_version: str = ""
    options: dict[str, Any] = Field(default_factory=dict)
    metrics: dict[str, Any] = Field(default_factory=dict)
    created: str | None = None

    @field_validator("options", "metrics")
    @classmethod
    def _plain_json(cls, value: dict[str, Any]) -> dict[str, Any]:
        # Free-form, but it is hashed into the identity and written as JSON: only finite
        # numbers, strings, booleans, null, lists and objects with string keys.
        def walk(node: Any, where: str, depth: int = 0) -> None:
            if depth > MAX_JSON_DEPTH:
                raise ValueError(f"{where}: nested deeper than {MAX_JSON_DEPTH} levels")
            if isinstance(node, bool) or node is None or isinstance(node, (str, int)):
                return
            if isinstance(node, float):
                if not math.isfinite(node):
                    raise ValueError(f"{where}: {node} is not a finite number")
                return
            if isinstance(node, (list, tuple)):
                for k, item in enumerate(node):
                    walk(item, f"{where}[{k}]", depth + 1)
                return
            if isinstance(node, dict):
                for key, item in node.items():
                    if not isinstance(key, str):
                        raise ValueError(f"{where}: key {key!r} is not a string")
                    walk(item, f"{where}.{key}" if where else key, depth + 1)
                return
            raise ValueError(f"{where}: {type(node).__name__} is not JSON data")

        walk(value, "")
        return value


# The training domain lists distinct input conditions; bounded so a file stays small and
# the nearest-condition check stays cheap on the box.
MAX_DOMAIN_POINTS = 4096


class ResidualQuantiles(_Strict):
    """Quantiles of the absolute held-out residuals, in the output's unit."""

    p50: float = Field(ge=0.0)
    p90: float = Field(ge=0.0)
    p95: float = Field(ge=0.0)
    max: float = Field(ge=0.0)

    @model_validator(mode="after")
    def _ordered(self) -> ResidualQuantiles:
        if not self.p50 <= self.p90 <= self.p95 <= self.max:
            raise ValueError(
                f"must have p50 <= p90 <= p95 <= max, got {self.p50:g}, {self.p90:g}, "
                f"{self.p95:g}, {self.max:g}"
            )
        return self


class ExtrapolationEstimate(_Strict):
    """Held-out error where the lowest or highest level of an input (or of two at once)
    was left out of training: how the model's shape carries past its data."""

    method: Literal["extrapolation-cv"]
    folds: int = Field(ge=1, le=100_000)
    rows: int = Field(ge=1, le=1_000_000_000)
    mape_pct: float = Field(ge=0.0)
    max_ape_pct: float = Field(ge=0.0)
    rmse: float = Field(ge=0.0)
    residual_quantiles: ResidualQuantiles


class SafeMargin(_Strict):
    """The friction margin (output units) that at most `too_low_target` of the held-out
    under-predictions exceed (interior and extrapolation folds pooled: too-low levels at
    or below that share wherever the level boundaries fall), the too-low share at the
    held-out conditions with the levels `levels_n`, and its cost in base PRI against no
    margin and against the maker's timer. `friction_margin = "auto"` with
    `friction_margin_quantile = "safe"` (the default) reads `margin_n`."""

    margin_n: float = Field(ge=0.0, le=MAX_PARAM_ABS)
    too_low_target: float = Field(gt=0.0, le=1.0)
    under_margin_rate: float = Field(ge=0.0, le=1.0)
    too_low_rate: float = Field(ge=0.0, le=1.0)
    too_low_rate_unmargined: float = Field(ge=0.0, le=1.0)
    rows: int = Field(ge=1, le=1_000_000_000)
    levels_n: list[Param] = Field(min_length=1, max_length=64)
    oil_vs_no_margin_pct: float = Field(ge=0.0, le=1e6)
    saving_vs_ordinary_pct: float = Field(ge=-1e6, le=100.0)
    saving_vs_ordinary_unmargined_pct: float = Field(ge=-1e6, le=100.0)

    @model_validator(mode="after")
    def _consistent(self) -> SafeMargin:
        levels = self.levels_n
        if any(hi <= lo for lo, hi in zip(levels, levels[1:], strict=False)):
            raise ValueError(f"levels_n: must be strictly increasing, got {self.levels_n}")
        if self.under_margin_rate > self.too_low_target:
            raise ValueError(
                f"under_margin_rate {self.under_margin_rate:g} is above too_low_target "
                f"{self.too_low_target:g} (the margin does not do what it says)"
            )
        if self.too_low_rate > self.too_low_rate_unmargined:
            raise ValueError(
                f"too_low_rate {self.too_low_rate:g} is above too_low_rate_unmargined "
                f"{self.too_low_rate_unmargined:g} (a margin only raises levels)"
            )
        return self


class Validation(_Strict):
    """The model's held-out error estimate (grouped cross-validation: whole interior levels
    of the inputs held out, so it estimates the error between training conditions), its
    extrapolation estimate, and for a friction model the safe margin."""

    method: Literal["grouped-cv"]
    folds: int = Field(ge=2, le=100_000)
    rows: int = Field(ge=1, le=1_000_000_000)
    mape_pct: float = Field(ge=0.0)
    max_ape_pct: float = Field(ge=0.0)
    rmse: float = Field(ge=0.0)
    residual_quantiles: ResidualQuantiles
    extrapolation: ExtrapolationEstimate | None = None
    safe_margin: SafeMargin | None = None


class TrainingDomain(_Strict):
    """The distinct input conditions the model was trained on (not just their ranges)."""

    inputs: list[ShortText] = Field(min_length=1, max_length=64)
    points: list[Annotated[list[Param], Field(max_length=MAX_INPUTS)]] = Field(
        min_length=1, max_length=MAX_DOMAIN_POINTS
    )


class MatlabExtras(_Strict):
    """Fields of a MATLAB .fis [System] section that do not affect a Sugeno evaluation
    here but are kept so a .fis file converts back unchanged."""

    version: ShortText = "2.0"
    imp_method: ShortText = "prod"  # no effect on a Sugeno output (MATLAB and Octave agree)
    agg_method: Literal["sum"] = "sum"  # the weighted average; see matlab.py
    # The order of [Output1]'s MFs (by name) in the original file, when it is not the
    # order in which the rules first use them.
    output_mf_order: list[ShortText] | None = Field(None, max_length=MAX_RULES)


class FisModel(_Strict):
    """A Takagi-Sugeno fuzzy model file (format `guidelube-fis`, version 1)."""

    format: Literal["guidelube-fis"]
    format_version: int = Field(strict=True)
    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS)
    role: str = Field(
        min_length=1, max_length=MAX_NAME_CHARS, description='"friction", "current" or another role'
    )
    axis: Literal["z", "x"] = "z"
    description: str = Field("", max_length=MAX_TEXT_CHARS)
    inputs: list[InputVariable] = Field(min_length=1, max_length=MAX_INPUTS)
    output: OutputVariable
    order: Literal[0, 1]
    and_method: Literal["prod", "min"] = "prod"
    or_method: Literal["max", "probor"] = "max"
    defuzz: Literal["wtaver"] = "wtaver"
    rules: RuleSet
    provenance: Provenance
    validation: Validation | None = None
    training_domain: TrainingDomain | None = None
    matlab: MatlabExtras | None = None

    @model_validator(mode="wrap")
    @classmethod
    def _identity_matches(cls, data: Any, handler: Any) -> FisModel:
        # `identity` is derived, never trusted: a file that carries one must carry the
        # right one (an edited or corrupted file is refused, not silently re-hashed).
        claimed = None
        if isinstance(data, dict) and "identity" in data:
            data = dict(data)
            claimed = data.pop("identity")
        model: FisModel = handler(data)
        if claimed is not None and claimed != model.identity:
            raise ValueError(
                f"identity: file says {claimed!s}, its content hashes to {model.identity}"
            )
        return model

    @field_validator("format_version")
    @classmethod
    def _known_version(cls, value: int) -> int:
        if value not in SUPPORTED_VERSIONS:
            known = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
            raise ValueError(f"unknown format_version {value} (this guidelube reads {known})")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> FisModel:
        names = [i.name for i in self.inputs]
        dup = _first_duplicate(names)
        if dup is not None:
            raise ValueError(f"inputs[{dup}].name: duplicate input name {names[dup]!r}")
        n_in = len(self.inputs)
        want = n_in + 1 if self.order == 1 else 1
        what = f"order {self.order} with {n_in} inputs"
        if isinstance(self.rules, GridRules):
            n_rules = math.prod(len(i.mfs) for i in self.inputs)
            got = len(self.rules.consequents)
            if got != n_rules:
                grid = " x ".join(str(len(i.mfs)) for i in self.inputs)
                raise ValueError(
                    f"rules.consequents: the {grid} grid has {n_rules} rules, got {got}"
                )
            for k, c in enumerate(self.rules.consequents):
                if len(c) != want:
                    raise ValueError(
                        f"rules.consequents[{k}]: expected {want} parameters ({what}), got {len(c)}"
                    )
        else:
            if not self.rules:
                raise ValueError("rules: at least one rule is needed")
            for k, rule in enumerate(self.rules):
                if len(rule.antecedent) != n_in:
                    raise ValueError(
                        f"rules[{k}].antecedent: expected {n_in} entries (one per input), "
                        f"got {len(rule.antecedent)}"
                    )
                if all(a == 0 for a in rule.antecedent):
                    raise ValueError(f"rules[{k}].antecedent: uses no input")
                for i, a in enumerate(rule.antecedent):
                    n_mf = len(self.inputs[i].mfs)
                    if abs(a) > n_mf:
                        raise ValueError(
                            f"rules[{k}].antecedent[{i}]: MF {a} does not exist, input "
                            f"{self.inputs[i].name!r} has {n_mf} MFs (1-based, 0 = unused)"
                        )
                if len(rule.consequent) != want:
                    raise ValueError(
                        f"rules[{k}].consequent: expected {want} parameters ({what}), "
                        f"got {len(rule.consequent)}"
                    )
        if self.training_domain is not None:
            domain = self.training_domain
            if domain.inputs != names:
                raise ValueError(
                    f"training_domain.inputs: must be the model's inputs in order {names}, "
                    f"got {domain.inputs}"
                )
            for k, point in enumerate(domain.points):
                if len(point) != n_in:
                    raise ValueError(
                        f"training_domain.points[{k}]: expected {n_in} values (one per "
                        f"input), got {len(point)}"
                    )
        return self

    # --- derived -----------------------------------------------------------------------

    @property
    def input_names(self) -> list[str]:
        return [i.name for i in self.inputs]

    @property
    def n_rules(self) -> int:
        if isinstance(self.rules, GridRules):
            return len(self.rules.consequents)
        return len(self.rules)

    def content(self) -> dict[str, Any]:
        """The model as plain JSON data, without the identity."""
        return self.model_dump(mode="json", exclude={"identity"}, exclude_none=True)

    def canonical_bytes(self) -> bytes:
        """The canonical form the identity hashes: sorted keys, no spaces, UTF-8, floats
        as Python's shortest round-trip repr (so 250 and 250.0 in a file hash the same)."""
        return json.dumps(
            self.content(),
            sort_keys=True,
            separators=(",", ":"),
            ensure_ascii=False,
            allow_nan=False,
        ).encode("utf-8")

    @computed_field  # type: ignore[prop-decorator]
    @property
    def identity(self) -> str:
        """`sha256:<hex>` of the canonical form (which excludes this field)."""
        return "sha256:" + hashlib.sha256(self.canonical_bytes()).hexdigest()
