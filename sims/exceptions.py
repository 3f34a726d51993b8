"""Errors of the simulation package. Every one derives from ``SimError``."""

from __future__ import annotations


class SimError(Exception):
    """Root of every error raised by ``sims``."""


class UnknownTaskError(SimError, KeyError):
    """A task or environment name that is not registered."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class InvalidActionError(SimError, ValueError):
    """An action of the wrong shape or with non-finite values."""


# Demonstration files are the shared format of both packages; their error lives with
# the reader in odeplan and is re-exported here.
from odeplan.exceptions import EpisodeFileError  # noqa: E402

__all__ = ["EpisodeFileError", "InvalidActionError", "SimError", "UnknownTaskError"]
