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


def is_interrupt(exc: BaseException | None) -> bool:
    """Whether ``exc`` is a Ctrl-C: a ``KeyboardInterrupt``, or an exception raised because of one.

    A Ctrl-C that lands inside compiled code which calls back into Python (numba loading a
    cached kernel, for example) can surface as a ``SystemError`` "returned a result with an
    exception set" whose cause is the ``KeyboardInterrupt``; the command line and the
    co-simulation treat it as the interrupt it is.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        # the explicit cause, else the implicit context unless it was suppressed ("from None")
        exc = exc.__cause__ if exc.__cause__ is not None else (None if exc.__suppress_context__ else exc.__context__)
    return False
