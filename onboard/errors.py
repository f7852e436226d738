"""Errors of the onboard programs. Each also inherits the builtin it means."""


class OnboardError(Exception):
    """Base class."""


class BundleError(OnboardError, ValueError):
    """A policy/classifier bundle is missing, corrupt or does not match this software."""


class CalibrationFileError(OnboardError, ValueError):
    """A calibration file is missing, corrupt or implausible."""
