"""Errors raised by :mod:`rhcast.logs` for logs that cannot be read (or written).

All derive from :class:`LogError`, an :class:`rhcast.InputError` (so a ``ValueError`` and an
:class:`rhcast.RhcastError`): a bad log file is bad input, and the command line turns it into
one line on stderr and exit code 2.
"""

from __future__ import annotations

from rhcast.errors import InputError

__all__ = ["LogError", "LogNotFoundError", "NewerSchemaError"]


class LogError(InputError):
    """A log file is missing, empty, not MCAP, unreadable, or was written by a newer rhcast."""


class LogNotFoundError(LogError, FileNotFoundError):
    """The log file does not exist (also a :class:`FileNotFoundError`)."""


class NewerSchemaError(LogError):
    """The log was written with a newer record schema than this rhcast reads.

    Attributes:
        file_version: schema version stored in the log.
        supported_version: :data:`rhcast.records.SCHEMA_VERSION` of this installation.
    """

    def __init__(self, message: str, *, file_version: int, supported_version: int) -> None:
        super().__init__(message)
        self.file_version = file_version
        self.supported_version = supported_version
