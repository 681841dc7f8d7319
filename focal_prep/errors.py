"""Errors that say exactly which file, episode, frame or field is wrong.

Every error a user can cause is a ``FocalPrepError``; its message is meant to be read by a
person and names the offending location so that it can be fixed without a debugger.
"""

from __future__ import annotations


class FocalPrepError(Exception):
    """Base class for errors caused by input or configuration."""


class ConfigError(FocalPrepError):
    """A run config or task manifest is invalid (names the file and the field)."""


class DataError(FocalPrepError):
    """Source data is unusable. Carries the location so reports can group by episode."""

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        episode: int | None = None,
        frame: int | None = None,
        field: str | None = None,
    ) -> None:
        self.file, self.episode, self.frame, self.field = file, episode, frame, field
        where = []
        if file is not None:
            where.append(f"file {file}")
        if episode is not None:
            where.append(f"episode {episode}")
        if frame is not None:
            where.append(f"frame {frame}")
        if field is not None:
            where.append(f"field {field!r}")
        self.bare_message = message
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


class ReleaseError(FocalPrepError):
    """A release cannot be written (e.g. it exists and is immutable)."""


class TransientError(FocalPrepError):
    """A failure that says nothing about the input and may not happen again: out of device
    memory, a model server that did not answer, a lost worker. Never cached, never an
    exclusion; the engine retries the unit that hit it (with backoff), then reports it."""


# ----------------------------------------------------------------------------- failure classes
# A unit that fails is one of: "data" (bad input: named; excluded under on_bad_episode: exclude,
# and that exclusion is cached), "config" (a configuration error found only when the unit ran:
# reported, never retried or excluded), "transient" (retried, never cached) or "bug" (anything
# else: reported with its traceback, not retried). The class is decided here, from the
# exception's type where it was raised, never from its message.

# Exceptions of libraries that mean "try again" (matched by class name anywhere in the MRO, so
# that torch, openai, httpx or requests need not be imported to classify).
TRANSIENT_TYPES = frozenset({
    "MemoryError", "OutOfMemoryError",  # host RAM; torch.cuda.OutOfMemoryError / torch.OutOfMemoryError
    "ConnectionError", "TimeoutError",  # builtins (ConnectionRefusedError, ... are subclasses)
    "APIConnectionError", "APITimeoutError", "RateLimitError", "InternalServerError",  # openai
    "ConnectError", "ReadTimeout", "ConnectTimeout", "RemoteProtocolError",  # httpx
})
TRANSIENT_ERRNOS = frozenset({"EIO", "ESTALE", "ETIMEDOUT", "ECONNRESET", "ENOSPC", "EDQUOT"})


def failure_kind(exc: BaseException) -> str:
    """'data', 'config', 'transient' or 'bug' for an exception raised by a unit."""
    import errno

    if isinstance(exc, TransientError):
        return "transient"
    if isinstance(exc, DataError):
        return "data"
    if isinstance(exc, FocalPrepError):
        return "config"
    names = {c.__name__ for c in type(exc).__mro__}
    if names & TRANSIENT_TYPES:
        return "transient"
    if isinstance(exc, OSError) and exc.errno is not None and errno.errorcode.get(exc.errno) in TRANSIENT_ERRNOS:
        return "transient"
    return "bug"
