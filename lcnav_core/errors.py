"""Errors raised at lcnav's edges, worded for the person who has to fix the input."""

from __future__ import annotations


class LcnavInputError(ValueError):
    """Bad user input (a scenario file, a config, a CLI value).

    The message names the thing that is wrong (file, field) and says how to fix it.
    """
