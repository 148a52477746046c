"""Exceptions of tdcr.control.

Input errors reuse tdcr.calib's (``ValueError`` subclasses naming file, field
and what was expected), so the CLI catches one family; faults of a running rig
are ``RuntimeError`` subclasses.
"""

from __future__ import annotations

from tdcr.calib.exceptions import FileFormatError, InputError

__all__ = ["FileFormatError", "InputError", "RigFault"]


class RigFault(RuntimeError):
    """A rig stopped for safety (stall, lost tracking, emergency stop)."""
