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
