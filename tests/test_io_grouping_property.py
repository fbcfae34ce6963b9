"""Property: whatever the layout of signals (overlapping, adjacent, far apart, mixed types,
orders and functions), grouped block reads give each signal exactly what a read of that
signal alone would decode, in no more requests than signals."""

from __future__ import annotations

import math

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.io.adapter import ModbusIO
from guidelube.io.codec import decode, register_count
from guidelube.io.quality import Quality
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from io_support import ModbusTestServer, ServedDevice

REG_TYPES = ("int16", "uint16", "int32", "uint32", "float32", "float64")

signal_st = st.one_of(
    st.fixed_dictionaries(
        {
            "function": st.sampled_from(("holding_register", "input_register")),
            "address": st.integers(0, 60),
            "data_type": st.sampled_from(REG_TYPES),
            "word_order": st.sampled_from(("ABCD", "CDAB", "BADC", "DCBA")),
        }
    ),
    st.fixed_dictionaries(
        {"function": st.sampled_from(("coil", "discrete_input")), "address": st.integers(0, 60)}
    ),
)


@pytest.mark.hypothesis  # its @given is inside (one server for all examples): for -m hypothesis
def test_grouped_reads_equal_single_reads_for_any_layout():
    dev = ServedDevice()
    with ModbusTestServer({1: dev}) as srv:

        @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
        @given(
            sigs=st.lists(signal_st, min_size=1, max_size=10),
            regs=st.lists(st.integers(0, 0xFFFF), min_size=70, max_size=70),
            bits=st.lists(st.booleans(), min_size=70, max_size=70),
            max_gap=st.integers(0, 10),
        )
        def check(sigs, regs, bits, max_gap):
            dev.holding = dict(enumerate(regs))
            dev.input = {a: regs[69 - a] for a in range(70)}
            dev.coils = dict(enumerate(bits))
            dev.discrete = {a: not b for a, b in enumerate(bits)}
            dev.requests = 0
            cfg = parse_config(
                {
                    "io": {
                        "buses": {"b": {"type": "tcp", "host": "127.0.0.1", "port": srv.port}},
                        "devices": {"d": {"bus": "b", "device_id": 1, "timeout_s": 0.5, "max_gap_registers": max_gap}},
                        "signals": {f"s{i}": {"device": "d", **s} for i, s in enumerate(sigs)},
                    }
                }
            )
            io = ModbusIO(cfg.io, SimulatedClock())
            try:
                readings = io.read_all()
            finally:
                io.close()
            assert dev.requests <= len(sigs)
            for i, s in enumerate(sigs):
                r = readings[f"s{i}"]
                a = s["address"]
                if s["function"] == "coil":
                    assert r.ok and r.value is bits[a]
                    continue
                if s["function"] == "discrete_input":
                    assert r.ok and r.value is (not bits[a])
                    continue
                table = dev.holding if s["function"] == "holding_register" else dev.input
                n = register_count(s["data_type"])
                words = [table[a + k] for k in range(n)]
                expected = decode(words, s["data_type"], s["word_order"])
                if math.isfinite(expected):
                    assert r.ok and r.value == expected, (s, r)
                else:
                    assert r.quality is Quality.out_of_range and r.value is None

        check()
