"""Errors of the simulation package. Every one derives from ``SimError``; each message names
the bad value, what was expected and, where a user caused it, what to do."""

from __future__ import annotations


class SimError(Exception):
    """Root of every error raised by ``sims``."""


class UnknownTaskError(SimError, KeyError):
    """A task, suite or environment name that is not registered."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class InvalidActionError(SimError, ValueError):
    """An action or target of the wrong shape or with non-finite values."""


class SimConfigError(SimError, ValueError):
    """A setting of an environment, a loop or a recording outside its valid range or choices."""


class MissingCheckpointError(SimError, FileNotFoundError):
    """A checkpoint folder, or a head inside it, that is not there."""


class MissingDependencyError(SimError, ImportError):
    """An optional package a suite needs (Meta-World, mink) is not installed."""


class DivergedError(SimError, RuntimeError):
    """The physics diverged during an episode (raised only when the caller asks for it;
    by default the episode ends as a failed, faulted one)."""


# Demonstration files are the shared format of both packages; their error lives with the
# reader and writer in odeplan and is re-exported here.
from odeplan.exceptions import EpisodeFileError  # noqa: E402

__all__ = [
    "DivergedError",
    "EpisodeFileError",
    "InvalidActionError",
    "MissingCheckpointError",
    "MissingDependencyError",
    "SimConfigError",
    "SimError",
    "UnknownTaskError",
]
