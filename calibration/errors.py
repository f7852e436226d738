"""The calibration wizard's errors, under one base, and its exit statuses."""

from __future__ import annotations

EXIT_OK, EXIT_USAGE, EXIT_BUS, EXIT_REFUSED = 0, 2, 3, 4


class CalibrationError(Exception):
    """Anything the wizard stops or re-asks for; the message says what and why."""


class AnswerError(CalibrationError, ValueError):
    """An answer that cannot be used (the prompt asks again with the message)."""


class NoAnswer(CalibrationError, RuntimeError):
    """Non-interactive run: the answers file does not answer a question."""


class BusProblem(CalibrationError, RuntimeError):
    """Step 1 found the bus or the module numbering wrong (exit ``EXIT_BUS``)."""


class LinkError(CalibrationError, RuntimeError):
    """The robot did not do what it was commanded (a spool that does not reach its target)."""
