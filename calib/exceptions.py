"""Exceptions of tdcr.calib.

Every error a user can cause derives from a built-in (``ValueError``), so code
that does not know tdcr can still catch it; the CLI maps them to exit code 2.
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """An argument with the wrong shape, range or value."""


class FileFormatError(InputError):
    """A file that cannot be read as what it claims to be.

    The message names the file, the field (and line where known) and what was
    expected, e.g. ``robot.toml: segments[0].tendon_offset_m: expected a number
    > 0, got -0.01``.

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
