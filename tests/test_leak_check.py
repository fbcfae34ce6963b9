"""The autouse leak check of tests/conftest.py still fails a test that leaves a child
process, a thread or an open file behind, now that it skips the garbage collector and the
scan of /proc when the first look finds nothing: run on a small test file in a pytest of
its own (the audit hook that counts process starts is per interpreter)."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CONFTEST = Path(__file__).with_name("conftest.py")

CASES = '''
import subprocess, sys, threading, time

KEEP = []

def test_clean_child_and_thread():
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    t = threading.Thread(target=time.sleep, args=(0.01,)); t.start(); t.join()

def test_leaves_a_child():
    KEEP.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]))

def test_after_a_leaked_child_a_clean_test_passes():
    pass

def test_leaves_a_thread():
    ev = threading.Event(); KEEP.append(ev)
    threading.Thread(target=ev.wait, args=(30,), name="left-behind", daemon=True).start()

def test_leaves_a_file_open(tmp_path):
    KEEP.append(open(tmp_path / "f.txt", "w"))

def test_a_file_dropped_in_a_cycle_is_collected_not_reported(tmp_path):
    class Holder:
        pass
    h = Holder(); h.me = h; h.f = open(tmp_path / "g.txt", "w")
    del h
'''


def test_leak_check_fails_tests_that_leave_a_child_a_thread_or_a_file(
    pytester: pytest.Pytester,
) -> None:
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_cases=CASES)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-W",
                                           "ignore::ResourceWarning", "-p", "no:xdist")
    # a leak fails the test's teardown: the three that leak pass and error, no others do
    result.assert_outcomes(passed=6, errors=3)
    errors = [line for line in result.stdout.lines if line.startswith("ERROR ")]
    assert [e.split()[1] for e in errors] == [
        "test_cases.py::test_leaves_a_child", "test_cases.py::test_leaves_a_thread",
        "test_cases.py::test_leaves_a_file_open"]
    out = result.stdout.str()
    assert "E       AssertionError: test leaked child processes" in out
    assert "E       AssertionError: test leaked threads ['left-behind (daemon)']" in out
    assert "E       AssertionError: test leaked open files" in out


CHILD_EXITING = '''
import subprocess, sys, threading

def test_a_child_that_exits_within_the_grace_is_not_a_leak():
    # still running when the test returns; gone a moment later (reaped by its own thread)
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.5)"])
    threading.Thread(target=p.wait, daemon=True).start()
'''


def test_leak_check_waits_for_a_child_that_is_exiting(pytester: pytest.Pytester) -> None:
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_exiting=CHILD_EXITING)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-p", "no:xdist")
    result.assert_outcomes(passed=1)
