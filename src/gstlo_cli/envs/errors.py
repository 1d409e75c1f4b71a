"""Errors raised by environment construction."""

from __future__ import annotations


class EnvOptionError(ValueError):
    """An impossible or unknown environment option.

    ``option`` names the offending option (or ``"env"`` for an unknown environment name); the
    message says why. The command line turns it into exit code 2.
    """

    def __init__(self, option: str, message: str) -> None:
        super().__init__(f"option {option!r}: {message}")
        self.option = option
        self.reason = message
