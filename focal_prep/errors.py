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
