"""Exceptions of tdcr.tracking; user errors derive from ``ValueError``."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """An argument with the wrong shape, range or value."""


class FileFormatError(InputError):
    """A camera file or video that cannot be read as what it claims to be.

    The message names the file, the field and what was expected.

    Parameters
    ----------
    path : path or None
        The file.
    field : str or None
        The field (key, column) at fault.
    problem : str
        What was expected and what was found.
    line : int, optional
        1-based line of the file.
    """

    def __init__(self, path, field: str | None, problem: str, line: int | None = None):
        self.path = Path(path) if path is not None else None
        self.field = field
        self.problem = problem
        self.line = line
        where = str(self.path) if self.path is not None else "<input>"
        if line is not None:
            where += f":{line}"
        if field:
            where += f": {field}"
        super().__init__(f"{where}: {problem}")
