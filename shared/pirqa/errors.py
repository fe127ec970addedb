"""The project's own error types.

Two kinds of failure (STYLE.md): bad input raises :class:`PirqaInputError` (or a subclass)
with a message that says what is wrong and what to do; the CLI turns it into one line and
exit code 2, the API into a 4xx. Everything else is a bug and is allowed to propagate.
"""

from __future__ import annotations


class PirqaError(Exception):
    """Base class of every error Pirqa raises on purpose."""


class PirqaInputError(PirqaError, ValueError):
    """Input that cannot be used: an unreadable cloud, a bad footprint, a bad parameter.

    Parameters
    ----------
    message:
        What is wrong and what to do about it, as one sentence a user can act on.
    source:
        The file or argument the problem is in (a path, a URL, an argument name), if any.
    """

    def __init__(self, message: str, *, source: str | None = None) -> None:
        self.message = message
        self.source = source
        super().__init__(f"{source}: {message}" if source else message)


class CloudReadError(PirqaInputError):
    """A point-cloud file that is unreadable, empty, truncated or holds non-finite values."""


class FootprintError(PirqaInputError):
    """A footprint that is malformed, degenerate, self-intersecting or misses the cloud."""


class McopFileError(PirqaInputError):
    """An MCOP file that is missing fields or does not parse."""
