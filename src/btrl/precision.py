"""Which float precision an update runs in: float32, bf16 autocast, or `auto` (bf16 where the hardware has it).

bf16 autocast pays only where the chip computes in bf16: on a CPU with AMX or AVX512-BF16 the experiment=cpu
update is 1.4-1.5x faster than float32, but a CPU without them (AVX2 only, e.g. an AMD EPYC of this project's
machines) emulates every bf16 matmul and convolution and the same update is 8x *slower* (15.1 vs 1.8 s, one
thread; README, "Precision"). `auto` picks bf16 only where it is native, so one experiment file suits both.
"""

from __future__ import annotations

import functools
import logging
import warnings
from pathlib import Path

import torch

from btrl.errors import ConfigError

log = logging.getLogger(__name__)

PRECISIONS = ("32", "bf16", "auto")
# /proc/cpuinfo flags of the CPU instructions that compute in bf16 (Intel AMX, AVX512-BF16 on Intel and AMD Zen 4).
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def check_precision(precision: object) -> str:
    """The precision as one of PRECISIONS; 32 given as a number (Hydra parses `trainer.precision=32` so) is "32"."""
    name = str(precision) if isinstance(precision, (int, str)) and not isinstance(precision, bool) else None
    if name not in PRECISIONS:
        raise ConfigError(f"trainer.precision must be '32', 'bf16' or 'auto', got {precision!r}")
    return name


def _cpuinfo_field(name: str, cpuinfo: Path) -> str | None:
    """The first `name : value` line of /proc/cpuinfo (None where there is no such file or line, e.g. macOS)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(name):
            return line.partition(":")[2].strip()
    return None


@functools.cache
def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none, e.g. macOS)."""
    return frozenset((_cpuinfo_field("flags", cpuinfo) or "").split())


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name (what a timing or a precision depends on), "unknown CPU" where it is not listed."""
    return _cpuinfo_field("model name", cpuinfo) or "unknown CPU"


def native_bf16(device: torch.device, flags: frozenset[str] | None = None) -> bool:
    """Whether `device` computes in bf16 natively: CUDA from Ampere on, a CPU with AMX or AVX512-BF16."""
    if device.type == "cuda":
        return torch.cuda.get_device_capability(device) >= (8, 0)  # this device's, not the current one's
    if device.type == "cpu":
        flags = cpu_flags() if flags is None else flags
        if flags:
            return any(flag in flags for flag in NATIVE_BF16_CPU_FLAGS)
        try:  # no /proc/cpuinfo (macOS, Windows): ask oneDNN, where torch was built with it
            return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False
    return False  # e.g. MPS: not measured here, so auto keeps float32


def resolve_precision(precision: object, device: torch.device, flags: frozenset[str] | None = None) -> str:
    """"32" or "bf16" for `device`: `auto` is bf16 where it is native; an explicit bf16 without it warns."""
    precision = check_precision(precision)
    if precision == "32":
        return precision
    native = native_bf16(device, flags)
    if precision == "auto":
        chosen = "bf16" if native else "32"
        log.info("trainer.precision=auto: %s on %s (%s bf16)", chosen, device.type,
                 "native" if native else "no native")
        return chosen
    if not native:  # precision is "bf16" here
        what = "a CPU without AMX or AVX512-BF16" if device.type == "cpu" else f"{device} (no native bf16 known)"
        warnings.warn(f"trainer.precision=bf16 on {what}: autocast may emulate bf16 (8x slower than float32 on an "
                      f"AVX2 CPU); trainer.precision=auto picks float32 here", RuntimeWarning, stacklevel=2)
    return precision
