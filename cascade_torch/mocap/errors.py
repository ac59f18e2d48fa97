"""Typed errors of the motion-capture readers.

Every problem found while reading a mocap file (ASF, AMC, BVH) is reported as a
`MocapParseError`, a `ValueError` subclass that carries the file and the 1-based
line where the reader gave up, so a caller converting a folder of clips can name
the bad file, skip it and go on with the others.
"""

from __future__ import annotations

import math
import os

__all__ = ["MAX_ABS_VALUE", "MocapParseError", "check_value"]

MAX_ABS_VALUE = 1e6
"""Largest magnitude a mocap number may have (in the file's own units).

Real channel values are angles in degrees (a few thousand at most, even for
unwrapped spins) and lengths in mm/cm/inches (a few thousand for a room-sized
capture); 1e6 is far beyond both. A larger value (e.g. `1e300`) is damage: it
is finite, yet FK on it overflows into NaN poses, so the readers refuse it
with the file and line instead."""


class MocapParseError(ValueError):
    """A motion-capture file could not be read.

    Attributes:
        path: the offending file (as given to the reader).
        line: 1-based line number of the problem, or None when the problem is
            not tied to one line (a missing file, an unknown suffix, a unit that
            cannot be inferred).
        reason: what was found and what was expected, without the location.
    """

    def __init__(self, path: str | os.PathLike[str], line: int | None, reason: str) -> None:
        self.path = os.fspath(path)
        self.line = line
        self.reason = reason
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # keep the attributes across pickling (multiprocessing workers)
        return (type(self), (self.path, self.line, self.reason))


def check_value(path: str | os.PathLike[str], line: int | None, value: float, what: str) -> float:
    """`value` if it is finite and no larger than `MAX_ABS_VALUE` in magnitude.

    Raises:
        MocapParseError: naming the file, the line, the value and the bound.
    """
    if not math.isfinite(value):
        raise MocapParseError(path, line, f"found {value!r}, expected a finite {what}")
    if abs(value) > MAX_ABS_VALUE:
        raise MocapParseError(path, line,
                              f"found {value!r}, expected {what} within +-{MAX_ABS_VALUE:g} (damaged file?)")
    return value
