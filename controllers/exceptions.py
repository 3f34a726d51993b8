"""Errors of the low-level control package. Every one derives from ``ControllerError``."""

from __future__ import annotations


class ControllerError(Exception):
    """Root of every error raised by ``controllers``."""


class ConfigError(ControllerError, ValueError):
    """A tracker, task or limit was configured with a value outside its valid range."""


class UnknownNameError(ConfigError, KeyError):
    """A joint, actuator, site or solver name that the model or registry does not have."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class InputError(ControllerError, ValueError):
    """A state or target handed to a controller has the wrong shape or is not finite."""
