"""Errors of the world-model and planning package. Every one derives from ``OdeplanError``."""

from __future__ import annotations


class OdeplanError(Exception):
    """Root of every error raised by ``odeplan``."""


class UsageError(OdeplanError, ValueError):
    """A command-line or API argument outside its valid range or choices."""


class EpisodeFileError(OdeplanError, ValueError):
    """A demonstration file that is missing a key or holds a malformed one."""
