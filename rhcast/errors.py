"""The one exception hierarchy of rhcast, and its warnings.

Every error that library code raises for bad input derives from :class:`RhcastError`
and from the matching builtin, so ``except ValueError`` keeps working. Warnings derive
from the matching builtin warning class, so the usual filters apply.
"""

from __future__ import annotations


class RhcastError(Exception):
    """Base class of every exception raised by rhcast."""


class InputError(RhcastError, ValueError):
    """An argument has the wrong shape, type or value; the message names it and what is allowed."""


class ConfigError(RhcastError, ValueError):
    """A scenario or command-line configuration is invalid (unknown key, bad value)."""


class ExactLimitError(InputError):
    """The exact 2^n-state chain would exceed the configured size limit."""


class PatternWarning(UserWarning):
    """An adjacency held weights other than 0/1; only its pattern of links was used."""
