"""The library's exception for bad input.

Every check of a value, a file or a combination of arguments that the caller gave raises :class:`InputError`, with a
message that starts with the argument's name, ``"blur: must be a positive finite number, got -1.0"``. Any other
exception (``ValueError`` included) is a bug or an environment failure. The ``robotslicer`` command maps an
``InputError`` to exit code 2 and one line naming its flag, anything else to exit code 1 with the traceback
(:mod:`RobotSlicer.Logic.app.cli`).
"""

from __future__ import annotations

import re

#: The argument names a message may start with: identifiers, dotted configuration names (``registration.blur``),
#: flags (``--moving``), indexed names (``markups[0]``), a comma-separated list of them (``x, y``).
_NAME = r"(?:--)?[A-Za-z_][\w.\[\]-]*"
_LEADING_NAME = re.compile(rf"^({_NAME}(?:, {_NAME})*): ")


def leading_name(message: str) -> str | None:
    """The argument name a message starts with (``"blur"`` of ``"blur: must be ..."``), or None."""
    match = _LEADING_NAME.match(message)
    return match.group(1) if match else None


class InputError(ValueError):
    """Bad input: the caller gave a value, file or combination of arguments the library refuses.

    Parameters
    ----------
    message : str
        What is wrong, starting with the argument's name: ``"blur: must be a positive finite number, got -1.0"``.
    parameter : str, optional
        The argument in the library's words (``"blur"``, ``"registration.blur"``, ``"x, y"``); by default the name
        the message starts with (None when it starts with none).

    A subclass of ``ValueError``, so ``except ValueError`` still catches it.
    """

    def __init__(self, message: str, parameter: str | None = None) -> None:
        super().__init__(message)
        self.parameter = parameter if parameter is not None else leading_name(message)

    def __reduce__(self):  # keep ``parameter`` across processes (batch workers)
        return type(self), (str(self), self.parameter)
