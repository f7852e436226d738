"""Errors raised by the simulator."""


class SimError(Exception):
    """Base class of simulator errors."""


class SimulationDiverged(SimError, FloatingPointError):
    """The physics produced a non-finite or blown-up state; the episode cannot continue."""


class ConfigError(SimError, ValueError):
    """An invalid simulator parameter or configuration."""
