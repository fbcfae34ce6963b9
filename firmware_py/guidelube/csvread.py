"""Numeric CSV tables (training data, `fis eval --data`, `fis check --data`), read within
bounds: the one reader of such files, for the box's commands and the trainer alike.

What it owns:
- Memory bounded before a line is read: lines come from `readline(limit)`, so a file of
  one 2 GB line costs one limit's worth of memory and is refused at that line, instead of
  being read whole before the csv module's field limit applies. The same limit holds for
  a record: a quoted newline continues a record on the next line, and a record of many
  such lines (each with its fields) is refused once it is longer than one line may be,
  not gathered whole (a 48 MB file was one record of 24 million fields).
- A file whose lines end in CR alone is named so, not with the csv module's advice.
- Line numbers that are the file's: counted here as physical lines (the header is line
  1), a row's number is the line it starts on, whatever the csv module counted.
- The header: names stripped of blanks; a name given twice is refused (which of the two
  would be "the" column is a guess); the columns asked for must be there.
- Every value used is a finite number of at most MAX_ABS_VALUE in magnitude: a finite
  1e308 passes float() but overflows the first sum of squares (a target's RMSE, a
  Jacobian product), so it is refused at its line and column, not met as a numpy warning
  and a non-finite metric later.

Every refusal is a DataFileError, one line naming the file, the line and the column.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO

from guidelube.errors import DataFileError
from guidelube.limits import MAX_PARAM_ABS

# A line of a numeric table is a few dozen fields of a few characters: a megabyte is
# generous, and the most a reader holds of one line.
MAX_LINE_CHARS = 1 << 20
# The largest number a model file may hold (guidelube.limits.MAX_PARAM_ABS): physical
# quantities of this field (N, A, rpm, mm, degC) are far below it, sums of squares of a
# million such values stay finite in float64, and a model trained on larger ones could not
# be written anyway.
MAX_ABS_VALUE = MAX_PARAM_ABS


class _BoundedLines:
    """The lines of a file, each read with a limit and decoded on its own (so a bad byte is
    named at its own line), counted as the file's lines."""

    def __init__(self, fh: IO[bytes], path: Path, max_bytes: int) -> None:
        self._fh = fh
        self._path = path
        self._max = max_bytes
        self.count = 0  # lines handed out so far
        self.record_start = 1  # the line the record being read starts on
        self.record_chars = 0  # of the record being read (the caller resets it)

    def __iter__(self) -> _BoundedLines:
        return self

    def __next__(self) -> str:
        raw = self._fh.readline(self._max + 1)
        if not raw:
            raise StopIteration
        self.count += 1
        if len(raw) > self._max:
            raise DataFileError(
                f"{self._path}: line {self.count}: longer than {self._max:,} characters "
                "(not a table of numbers)"
            )
        self.record_chars += len(raw)
        if self.record_chars > self._max:
            raise DataFileError(
                f"{self._path}: line {self.record_start}: a record (quoted across lines "
                f"{self.record_start}-{self.count}) longer than {self._max:,} characters "
                "(not a table of numbers)"
            )
        try:
            return raw.decode("utf-8-sig" if self.count == 1 else "utf-8")
        except UnicodeDecodeError:
            raise DataFileError(f"{self._path}: line {self.count}: not UTF-8 text") from None


def _names(header: list[str], most: int = 20) -> str:
    """The header's names for a message: a name with a control character (a NUL, a BOM
    left over, a terminal escape) in quotes with it escaped, and at most `most` of them (a
    header of 100,000 names was a message of a megabyte)."""
    shown = [h if h.isprintable() else repr(h) for h in header[:most]]
    more = f", ... ({len(header)} in all)" if len(header) > most else ""
    return ", ".join(shown) + more


def parse_value(path: Path, line: int, column: str, raw: str) -> float:
    """One table value as a float: finite and at most MAX_ABS_VALUE in magnitude."""
    text = raw.strip()
    try:
        value = float(text) if text else math.nan
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise DataFileError(f"{path}: line {line}, column {column}: {raw!r} is not a number")
    if abs(value) > MAX_ABS_VALUE:
        raise DataFileError(
            f"{path}: line {line}, column {column}: {raw!r} is beyond the largest magnitude "
            f"a value may have (+-{MAX_ABS_VALUE:.0e})".replace("e+0", "e")
        )
    return value


class NumericTable:
    """An open CSV file whose header has been read and checked; `rows()` reads the rest.

    Use as a context manager (it closes the file): `with NumericTable(path, columns) as t`.
    """

    def __init__(self, path: Path, columns: Sequence[str], *,
                 max_line_chars: int = MAX_LINE_CHARS) -> None:
        self.path = path
        self.columns = list(columns)
        try:
            self._fh = path.open("rb")
        except OSError as exc:
            raise DataFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
        try:
            self._lines = _BoundedLines(self._fh, path, max_line_chars)
            self._reader = csv.reader(self._lines)
            self.header = self._read_header()
            self.index = [self.header.index(c) for c in self.columns]
        except BaseException:
            self._fh.close()
            raise

    def __enter__(self) -> NumericTable:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()

    def _next(self) -> list[str] | None:
        self._lines.record_start = self._lines.count + 1
        self._lines.record_chars = 0
        try:
            return next(self._reader)
        except StopIteration:
            return None
        except csv.Error as exc:
            why = str(exc)
            if why.startswith("new-line character seen in unquoted field"):
                why = "a line that ends in CR alone (lines must end in LF or CR LF)"
            raise DataFileError(f"{self.path}: line {self._lines.count}: {why}") from None

    def _read_header(self) -> list[str]:
        path = self.path
        first = self._next()
        while first is not None and not any(cell.strip() for cell in first):
            first = self._next()  # blank lines before the header
        if first is None:
            raise DataFileError(
                f"{path}: empty file, expected a header with {', '.join(self.columns)}"
            )
        line = self._lines.count
        header = [h.strip() for h in first]
        seen: dict[str, int] = {}
        for i, name in enumerate(header):
            if name in seen:
                raise DataFileError(
                    f"{path}: line {line}: the header names column {name!r} twice (fields "
                    f"{seen[name] + 1} and {i + 1})"
                )
            seen[name] = i
        absent = [c for c in self.columns if c not in seen]
        if absent:
            raise DataFileError(
                f"{path}: missing column {', '.join(absent)} (the header has "
                f"{_names(header)})"
            )
        return header

    def rows(self) -> Iterator[tuple[int, list[str], list[float]]]:
        """(line the row starts on, its fields, the values of `columns` in that order) for
        every data row; blank lines are skipped."""
        path, width = self.path, len(self.header)
        pairs = list(zip(self.columns, self.index, strict=True))
        while True:
            start = self._lines.count + 1
            fields = self._next()
            if fields is None:
                return
            if not fields or not any(cell.strip() for cell in fields):
                continue
            if len(fields) != width:
                raise DataFileError(
                    f"{path}: line {start}: {len(fields)} fields, the header has {width}"
                )
            try:
                values = [float(fields[k]) for k in self.index]
            except ValueError:
                values = []
            # NaN fails both comparisons; the slow path finds the cell and says why
            if len(values) != len(pairs) or not all(-MAX_ABS_VALUE <= v <= MAX_ABS_VALUE
                                                    for v in values):
                values = [parse_value(path, start, c, fields[k]) for c, k in pairs]
            yield start, fields, values
