"""Errors raised on bad input data: they always name the file, and the line/column when known."""

from __future__ import annotations

from pathlib import Path


class DataFormatError(ValueError):
    """A data file is missing, malformed or physically implausible.

    The message reads ``<file>: line <n>, column '<c>': <what is wrong>``; ``line`` counts the
    header as line 1, so it is the line number an editor shows.
    """

    def __init__(
        self, path: str | Path, message: str, line: int | None = None, column: str | None = None
    ):
        self.path = str(path)
        self.line = line
        self.column = column
        self.reason = message
        where = ", ".join(
            part
            for part in (
                f"line {line}" if line is not None else None,
                f"column '{column}'" if column is not None else None,
            )
            if part
        )
        super().__init__(f"{self.path}: {where + ': ' if where else ''}{message}")


def plain(x, digits: int = 3) -> str:
    """A number as data messages print it: ``1734501485.500``, never ``np.float64(...)``."""
    return f"{float(x):.{digits}f}"
