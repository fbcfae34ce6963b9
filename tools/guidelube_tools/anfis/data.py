"""Training data from CSV: named input columns and one target column, checked row by row.

Read by the box's one bounded CSV reader (guidelube.csvread: a line limit applied while
reading, duplicate header names refused, values finite and bounded): a bad file is refused
with one line naming the file, the line (the header being line 1) and the column; nothing
is trained on a partly read file.
"""

from __future__ import annotations

import hashlib
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from guidelube.csvread import NumericTable
from guidelube.errors import DataFileError

from guidelube_tools.anfis.mfs import FloatArray


def distinct(values: np.ndarray) -> np.ndarray:
    """np.unique(values) of a finite 1-D array, by one sort: numpy 2's np.unique without
    options imports numpy.ma (17 ms of a default 48-row train) to ask whether the array is
    masked."""
    s = np.sort(np.asarray(values).reshape(-1))
    if s.size < 2:
        return s
    keep = np.empty(s.size, dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def quantiles(values: np.ndarray, qs: list[float] | np.ndarray) -> np.ndarray:
    """np.quantile(values, qs) of a finite array (its default, linear method, with its
    interpolation to the bit), by one sort: numpy 2's np.quantile calls np.unique, which
    imports numpy.ma (see distinct)."""
    s = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    q = np.asarray(qs, dtype=np.float64)
    pos = (s.size - 1) * q
    lo = np.floor(pos).astype(np.intp)
    hi = np.minimum(lo + 1, s.size - 1)
    t = pos - lo
    a, b = s[lo], s[hi]
    diff = b - a
    out = a + diff * t
    np.subtract(b, diff * (1 - t), out=out, where=t >= 0.5)  # numpy's _lerp
    return out


@dataclass(frozen=True)
class Dataset:
    x: FloatArray  # (N, n) inputs in the order asked for
    y: FloatArray  # (N,) target
    inputs: tuple[str, ...]
    target: str
    path: str
    sha256: str


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_dataset(path: str | Path, inputs: list[str], target: str) -> Dataset:
    path = Path(path)
    columns = [*inputs, target]
    if len(set(columns)) != len(columns):
        raise DataFileError(f"{path}: the columns asked for repeat a name: {', '.join(columns)}")
    values = array("d")
    n_rows = 0
    with NumericTable(path, columns) as csv_table:
        for _, _, row in csv_table.rows():
            values.extend(row)
            n_rows += 1
    if n_rows == 0:
        raise DataFileError(f"{path}: no data rows after the header")
    table = np.frombuffer(values, dtype=np.float64).reshape(n_rows, len(columns))
    x = np.ascontiguousarray(table[:, :-1])
    y = np.ascontiguousarray(table[:, -1])
    for i, name in enumerate(inputs):
        if float(x[:, i].min()) == float(x[:, i].max()):
            raise DataFileError(
                f"{path}: column {name}: every row has the value {x[0, i]:g}; an input "
                "needs a range to be partitioned"
            )
    return Dataset(x=x, y=y, inputs=tuple(inputs), target=target, path=str(path),
                   sha256=file_sha256(path))
