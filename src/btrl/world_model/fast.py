"""Optional torch.compile of the small step functions the update calls in loops, with a fallback to eager.

Compiling one step (not the unrolled 50-step loop) keeps the first call to seconds: the graph is one RSSM or
imagination step, traced once and reused every step. Random numbers are drawn outside the compiled step, so a
compiled and an eager update consume the RNG alike and compute the same losses.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch


class MaybeCompiled:
    """`fn`, compiled with torch.compile on first call when `enabled`; eager after one warning if that fails."""

    def __init__(self, fn: Callable[..., Any], enabled: bool = False, mode: str | None = None,
                 name: str = "") -> None:
        self.fn, self.name, self.mode = fn, name or getattr(fn, "__name__", "step"), mode
        self.enabled = enabled  # False for good once a compilation has failed
        self._compiled: Callable[..., Any] | None = None  # built on first call, so copies start fresh

    def __getstate__(self) -> dict:
        # deepcopy/pickle carry the settings, not the compiled artefact (it belongs to the original's `fn`).
        return {**self.__dict__, "_compiled": None}

    def __call__(self, *args: Any) -> Any:
        if not self.enabled:
            return self.fn(*args)
        try:
            if self._compiled is None:
                # dynamic=False: a run's shapes are fixed (batch, horizon), so one specialised graph suffices.
                self._compiled = torch.compile(self.fn, mode=self.mode, dynamic=False)
            return self._compiled(*args)
        except Exception as error:  # noqa: BLE001 - no compiler, unsupported op, ...: eager still works
            first_line = str(error).splitlines()[0] if str(error) else ""
            warnings.warn(f"btrl: torch.compile of {self.name} failed ({type(error).__name__}: {first_line}); "
                          f"running it eagerly", RuntimeWarning, stacklevel=2)
            self.enabled, self._compiled = False, None
            return self.fn(*args)
