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
    """`fn`, compiled with torch.compile on first call when `enabled`; eager after one warning if that fails,
    in the forward or in the backward."""

    def __init__(self, fn: Callable[..., Any], enabled: bool = False, mode: str | None = None,
                 name: str = "") -> None:
        self.fn, self.name, self.mode = fn, name or getattr(fn, "__name__", "step"), mode
        self.enabled = enabled  # False for good once a compilation has failed
        self._compiled: Callable[..., Any] | None = None  # built on first call, so copies start fresh
        self._backward_checked = False  # the compiled backward has run once, here

    def __getstate__(self) -> dict:
        # deepcopy/pickle carry the settings, not the compiled artefact (it belongs to the original's `fn`).
        return {**self.__dict__, "_compiled": None, "_backward_checked": False}

    def __call__(self, *args: Any) -> Any:
        if not self.enabled:
            return self.fn(*args)
        stage = "forward"
        try:
            if self._compiled is None:
                # dynamic=False: a run's shapes are fixed (batch, horizon), so one specialised graph suffices.
                self._compiled = torch.compile(self.fn, mode=self.mode, dynamic=False)
            out = self._compiled(*args)
            if not self._backward_checked and torch.is_grad_enabled():
                stage = "backward"
                self._check_backward(out, args)
            return out
        except Exception as error:  # noqa: BLE001 - no compiler, unsupported op, ...: eager still works
            first_line = str(error).splitlines()[0] if str(error) else ""
            warnings.warn(f"btrl: torch.compile of {self.name} failed in its {stage} ({type(error).__name__}: "
                          f"{first_line}); running it eagerly", RuntimeWarning, stacklevel=2)
            self.enabled, self._compiled = False, None
            return self.fn(*args)

    def _check_backward(self, out: Any, args: tuple) -> None:
        """Run the compiled backward once, now: torch.compile builds it lazily, at the first backward, and a
        failure there would surface in the Trainer's backward, past this fallback. Costs one step's backward
        once; a recompilation for new shapes later is not checked again."""
        outputs = [o for o in (out if isinstance(out, (tuple, list)) else (out,))
                   if isinstance(o, torch.Tensor) and o.requires_grad]
        if not outputs:
            return  # no_grad or frozen inputs: a later call with gradients checks
        modules = [a for a in (*args, getattr(self.fn, "__self__", None)) if isinstance(a, torch.nn.Module)]
        leaves = [a for a in args if isinstance(a, torch.Tensor) and a.requires_grad]
        leaves += [p for m in modules for p in m.parameters() if p.requires_grad]
        if leaves:
            # autograd.grad, not backward: nothing accumulates into .grad; the graph stays for the real backward.
            total = torch.stack([o.float().sum() for o in outputs]).sum()
            torch.autograd.grad(total, leaves, allow_unused=True, retain_graph=True)
        self._backward_checked = True
