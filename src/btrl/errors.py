"""One exception type for bad input, so the entry point can print it as one line."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class ConfigError(ValueError):
    """Bad user input (config value, path, task name): reported as one line, before anything runs."""


def close_matches(name: str, valid: Iterable[str], n: int = 3) -> str:
    """Return ' (did you mean: a, b?)' for the closest valid names, or '' when none is close."""
    matches = difflib.get_close_matches(name, list(valid), n=n, cutoff=0.6)
    return f" (did you mean: {', '.join(matches)}?)" if matches else ""
