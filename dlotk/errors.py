"""The one exception type that the CLI turns into a one-line message and a non-zero exit."""

from __future__ import annotations


class DlotkError(Exception):
    """A user-facing error: the message says what is wrong and what to do about it.

    Library code raises it for bad input (a corrupt file, a goal of the wrong shape, an
    out-of-range option); the ``dlotk`` command prints ``error: <message>`` and exits 2.
    """


class DataError(DlotkError):
    """A log file or dataset that is missing, truncated, corrupt or of a newer schema."""


class GoalError(DlotkError):
    """A target shape that has the wrong shape, non-finite values, or cannot be reached."""
