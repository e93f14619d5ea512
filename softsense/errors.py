"""Exception types shared by every subpackage.

Every error a user can cause (a malformed file, a bad config, a model applied to data of
another layout) is a :class:`SoftsenseError`. The CLI turns one into a single clear message
and exit code 2.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["SoftsenseError", "FormatError", "ConfigError", "LayoutMismatchError", "FitError"]


class SoftsenseError(Exception):
    """Base class of all user-facing softsense errors."""


class FormatError(SoftsenseError):
    """A file does not have the expected format.

    Parameters
    ----------
    path : file that was read (or None for in-memory data)
    message : what was wrong
    line : 1-based line number in the file, where known
    expected : what the reader expected to find there, where useful
    """

    def __init__(self, path: str | Path | None, message: str, *, line: int | None = None,
                 expected: str | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.expected = expected
        self.message = message
        where = self.path or "<data>"
        if line is not None:
            where += f", line {line}"
        text = f"{where}: {message}"
        if expected:
            text += f" (expected {expected})"
        super().__init__(text)


class ConfigError(SoftsenseError):
    """A configuration value is unknown, out of range or inconsistent."""


class LayoutMismatchError(SoftsenseError):
    """Data or a stream does not match the layout a model or robot expects."""


class FitError(SoftsenseError):
    """A shape fit is impossible (too few or degenerate points)."""
