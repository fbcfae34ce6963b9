"""One machine's oil days as `fleet oil` reads them from the store, column-wise.

`oil_days` of both stores answers a list of `MachineDays`, one a machine in machine order:
its days (days since 1970-01-01, ascending) and the rollup's nine figures of each day as
`array`s. PostgreSQL sends a machine's days as one bytea (PG_OIL_PACK in store.py), and its
fields are cut out of the bytes by `array` (C loops): a year of 500 machines is 3,000
arrays, not the 2 M Python values of 182,500 rows of 11 (benchmarks/RESULTS-fleet.md,
section 3). A per-day row is made only by the code that needs one (`rows()`, the report's
loop).
"""

from __future__ import annotations

import sys
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import date, timedelta
from itertools import groupby, repeat
from operator import gt, itemgetter
from typing import Any

# (machine, day 'YYYY-MM-DD', cycles, cycles smart, ordinary, shadow, other, oil_ml,
# baseline_ml (of the cycles that carry one), run_s (of those), cycles without a baseline)
OilDay = tuple[str, str, int, int, int, int, int, float, float, float, int]

# PG_OIL_PACK's ten big-endian 8-byte fields a day: day, cycles, smart, ordinary, shadow,
# other (int8), oil_ml, baseline_ml, run_s (float8), no_baseline (int8)
OIL_PACK_FIELDS = 10
_FLOAT_FIELDS = (6, 7, 8)
_EPOCH = date(1970, 1, 1)


class _DayNames(dict[int, str]):
    """Days since 1970-01-01 -> 'YYYY-MM-DD', each name made once (a year of the fleet names
    365 days 182,500 times)."""

    def __missing__(self, day: int) -> str:
        name = self[day] = (_EPOCH + timedelta(days=day)).isoformat()
        return name


_DAY_NAMES = _DayNames()


@dataclass(frozen=True, eq=True)
class MachineDays:
    """A machine's days and their figures, one array a field, all of one length."""

    machine: str
    days: array[int]  # days since 1970-01-01, ascending
    cycles: array[int]
    smart: array[int]
    ordinary: array[int]
    shadow: array[int]
    other: array[int]
    oil_ml: array[float]
    baseline_ml: array[float]  # of the cycles that carry a baseline
    run_s: array[float]  # machine time of those cycles
    no_baseline: array[int]  # cycles without a baseline

    def __post_init__(self) -> None:
        # the order of the days is the maker's to ensure (from_packed sorts, SQL orders):
        # checking it here again would make a Python int of every day twice
        n = len(self.days)
        if any(len(a) != n for a in self._figures()):
            raise ValueError(f"{self.machine}: the day columns differ in length")

    def _figures(self) -> tuple[array[Any], ...]:
        return (self.cycles, self.smart, self.ordinary, self.shadow, self.other, self.oil_ml,
                self.baseline_ml, self.run_s, self.no_baseline)

    def __len__(self) -> int:
        return len(self.days)

    def day_names(self) -> list[str]:
        """The days as 'YYYY-MM-DD' (UTC dates)."""
        return list(map(_DAY_NAMES.__getitem__, self.days))

    def rows(self) -> Iterator[OilDay]:
        """The per-day rows (machine, day, cycles, ... no_baseline), in day order."""
        return zip(repeat(self.machine, len(self)), self.day_names(), *self._figures(),
                   strict=True)

    @classmethod
    def from_packed(cls, machine: str, packed: bytes) -> MachineDays:
        """A machine's days as PG_OIL_PACK packs them, concatenated in any day order."""
        n = OIL_PACK_FIELDS
        if len(packed) % (8 * n):
            raise ValueError(f"{machine}: {len(packed)} bytes of packed days is not a whole"
                             f" number of {8 * n}-byte days")
        ints, floats = array("q", packed), array("d", packed)
        if sys.byteorder == "little":  # sent big-endian (network order)
            ints.byteswap()
            floats.byteswap()
        cols: list[array[Any]] = [floats[i::n] if i in _FLOAT_FIELDS else ints[i::n]
                                  for i in range(n)]
        days = cols[0]
        if any(map(gt, days, days[1:])):  # the aggregate did not keep the subquery's order
            order = sorted(range(len(days)), key=days.__getitem__)
            cols = [array(c.typecode, map(c.__getitem__, order)) for c in cols]
        return cls(machine, *cols)

    @classmethod
    def from_rows(cls, rows: Iterable[Sequence[Any]]) -> list[MachineDays]:
        """OilDay-shaped rows with the day as a number (days since 1970-01-01), ordered by
        machine and day -> one MachineDays a machine."""
        out = []
        for machine, group in groupby(rows, key=itemgetter(0)):
            cols = list(zip(*group, strict=True))
            out.append(cls(machine, *(
                array("d" if i in _FLOAT_FIELDS else "q", cols[i + 1])
                for i in range(OIL_PACK_FIELDS))))
        return out
