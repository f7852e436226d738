"""Errors raised by the simulator."""

from onboard.schema import ConfigError as _SchemaConfigError


class SimError(Exception):
    """Base class of simulator errors."""


class SimulationDiverged(SimError, FloatingPointError):
    """The physics produced a non-finite or blown-up state; the episode cannot continue."""


class ConfigError(SimError, _SchemaConfigError):
    """An invalid simulator parameter or configuration: a kind of ``onboard.schema.ConfigError``
    (one ``except`` catches a bad config file and a bad simulator setting alike)."""
