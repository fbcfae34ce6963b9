"""What every fuzz target is held to, and the targets themselves.

A target takes one input (bytes, or the registers of a Modbus reply) and runs the parser
of the box that reads it from outside. It may return, or raise the project's one refusal
type (guidelube.errors.InputRefused); anything else is a bug. Every input is also held to
a time and a memory bound, generous (the costliest input the limits allow takes well under
a second and a few MB here) so that a loaded machine does not fail them, tight enough that
the unbounded cases of issue 10 (10.8 s and 1.1 GB for one model check) would.

How many inputs each hypothesis test tries: GUIDELUBE_FUZZ_EXAMPLES (default 100, so the
suite stays within its share of ./scripts/test); benchmarks/fuzz_long.py sets it high and
GUIDELUBE_FUZZ_REPORT to a file where the counts are written (tests/fuzz/conftest.py).
"""

from __future__ import annotations

import json
import math
import os
import time
import tracemalloc
from collections import Counter
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from guidelube.errors import InputRefused
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[2]
CORPUS = Path(__file__).resolve().parent / "corpus"
MODELS = REPO / "firmware_py" / "guidelube" / "models"

MAX_SECONDS_PER_INPUT = 10.0
MAX_PEAK_BYTES_PER_INPUT = 256 * 1024 * 1024

EXAMPLES = int(os.environ.get("GUIDELUBE_FUZZ_EXAMPLES", "100"))
LONG_RUN = "GUIDELUBE_FUZZ_REPORT" in os.environ

# In ./scripts/test: deterministic (the same inputs every run, no example database), so a
# failure is reproducible and the time is bounded. The long run draws fresh inputs.
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=not LONG_RUN,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.function_scoped_fixture],
)

TRIED: Counter[str] = Counter()
REFUSED: Counter[str] = Counter()
WORST: dict[str, tuple[float, int]] = {}


def bounded(target: str, run: Callable[[], Any]) -> Any:
    """Run one input through a target: only InputRefused may escape it (returned as the
    result), within MAX_SECONDS_PER_INPUT and MAX_PEAK_BYTES_PER_INPUT."""
    TRIED[target] += 1
    tracemalloc.start()
    start = time.perf_counter()
    result: Any = None
    try:
        result = run()
    except InputRefused as exc:
        REFUSED[target] += 1
        message = str(exc)
        assert message and "\n" not in message, f"{target}: refusal is not one line: {message!r}"
        result = exc
    finally:
        elapsed = time.perf_counter() - start
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    worst_s, worst_b = WORST.get(target, (0.0, 0))
    WORST[target] = (max(worst_s, elapsed), max(worst_b, peak))
    assert elapsed < MAX_SECONDS_PER_INPUT, f"{target}: {elapsed:.1f} s for one input"
    assert peak < MAX_PEAK_BYTES_PER_INPUT, f"{target}: {peak / 1e6:.0f} MB for one input"
    return result


# -- the targets -----------------------------------------------------------------------------

def fis_json(data: bytes) -> Any:
    from guidelube.fis import Evaluator, parse_fis_bytes

    model = parse_fis_bytes(data, "fuzz.json")
    # an accepted model must also evaluate (the controller builds an evaluator at start)
    ev = Evaluator(model)
    xs = [(i.range[0] + i.range[1]) / 2 for i in model.inputs]
    try:
        value = ev.evaluate(xs).value
    except InputRefused:
        return model
    assert math.isfinite(value), f"accepted model evaluates to {value}"
    return model


def fis_matlab(data: bytes) -> Any:
    from guidelube.fis.matlab import parse_matlab_fis

    return parse_matlab_fis(data, "fuzz.fis")


def command(name: str, payload: bytes, retained: bool = False) -> Any:
    from guidelube.mqtt.commands import parse_command

    return parse_command(name, payload, machine="m1", max_bytes=65536, retained=retained)


class EnvelopeBox:
    """A box's roll-out verification (signature, manifest, model check), nothing written."""

    def __init__(self, directory: Path) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from guidelube.rollout import Rollout
        from guidelube.signing import TrustStore

        self.key = Ed25519PrivateKey.generate()
        self.rollout = Rollout(directory, TrustStore.of(self.key.public_key()),
                               machine_type="okuma-lb15-ii", time=time.time)

    def sign(self, body: bytes, role: str = "friction", axis: str = "z",
             version: int = 1) -> dict[str, Any]:
        from guidelube.signing import sign_envelope

        now = datetime.now(UTC)
        return sign_envelope(body, self.key, model_id="fuzz", role=role, axis=axis,
                             version=version, machine_type="okuma-lb15-ii", created=now,
                             expires=now + timedelta(days=1))

    def verify(self, data: bytes) -> Any:
        from guidelube import safejson
        from guidelube.signing import MAX_ENVELOPE_BYTES

        envelope = safejson.loads(data, "envelope", max_bytes=MAX_ENVELOPE_BYTES)
        return self.rollout.verify(envelope)


def config_file(directory: Path, data: bytes) -> Any:
    from guidelube.config import load_config

    path = directory / "fuzz.toml"
    path.write_bytes(data)
    return load_config(path)


def modbus_signals() -> list[Any]:
    """Every signal of the simulator's wiring and of the example lathe (ADAM, WAGO, float32
    registers), resolved as the adapter reads them."""
    import tomllib

    from guidelube.config import load_config, parse_config
    from guidelube.io.signals import resolve_signal

    toml = REPO / "tools" / "guidelube_tools" / "sim" / "sim_io.toml"
    ios = [parse_config(tomllib.loads(toml.read_text())).io,
           load_config(REPO / "deploy" / "examples" / "lathe-lb15.toml").io]
    return [resolve_signal(name, sig, io.devices[sig.device], io)
            for io in ios for name, sig in io.signals.items()]


def modbus_reply(sig: Any, words: list[int]) -> Any:
    """A device's reply through the adapter's decoding: a reading whose value, when its
    quality is good, is a finite number or a bool (a waveform's: finite samples)."""
    from guidelube.io.decoding import decode_reading

    reading = decode_reading(sig, words, 0.0)
    if getattr(reading.quality, "value", reading.quality) == "good":
        v = reading.value
        if reading.samples is not None:
            assert v is None and all(math.isfinite(x) for x in reading.samples), reading
        else:
            assert isinstance(v, bool) or (isinstance(v, float) and math.isfinite(v)), reading
    return reading


def base_model() -> dict[str, Any]:
    # friction_faithful: an ANFIS grid on plain inputs (the default friction model has log
    # inputs, which a MATLAB .fis file cannot hold; the .fis fuzzers need both formats)
    data = json.loads((MODELS / "friction_faithful.json").read_text())
    data.pop("identity", None)
    return data
