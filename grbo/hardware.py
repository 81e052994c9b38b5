"""What this machine runs fast: bf16 on a CPU needs native support (AVX512-BF16 or AMX), else
torch emulates it and a bf16 run is several times slower than fp32 (measured: pre-training nano
0.05 vs 0.44 scenes/s on an AMD EPYC without it; on a Xeon with AMX bf16 was 1.25x faster)."""

from __future__ import annotations

import os
import warnings

import torch

_warned: set[str] = set()


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; any other name as torch reads it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def cpu_has_fast_bf16() -> bool:
    """True when the CPU has native bfloat16 matmuls (AVX512-BF16 or AMX tiles)."""
    cpu = torch.cpu
    checks = [getattr(cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(f()) for f in checks if f is not None)


def warn_if_slow_bf16(device: torch.device | str, what: str) -> None:
    """Warn once per ``what`` when bf16 is asked for on a CPU that would emulate it."""
    if torch.device(device).type != "cpu" or what in _warned or cpu_has_fast_bf16():
        return
    _warned.add(what)
    warnings.warn(f"{what}: bf16 was asked for, but this CPU has no native bfloat16 (AVX512-BF16 / AMX), "
                  "so it is emulated and much slower than fp32; use fp32 here", RuntimeWarning, stacklevel=3)


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def split_cpu_threads(processes: int, cpus: int | None = None) -> int | None:
    """Torch threads for each of ``processes`` CPU processes sharing this machine: the CPUs split
    evenly (at least 1), or None when the user fixed them with ``OMP_NUM_THREADS``. OpenMP threads
    spin briefly while waiting, which is fast for one process but much slower when more threads
    than cores compete (measured: two 2-thread pre-training processes on 2 cores, 0.2 scenes/s
    each against 1.0-1.3 for one alone)."""
    if os.environ.get("OMP_NUM_THREADS"):
        return None
    return max(1, (cpus or cpu_count()) // max(1, processes))
