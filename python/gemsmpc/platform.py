"""The machine a result was computed on: CPU model, instruction-set level, the kernels the
numerical libraries chose, and their versions.

Why: numpy's ufuncs, OpenBLAS (numpy's, scipy's and casadi's), torch (ATen, MKL) and the
Rust core (`gemsmpc._core.simd_level`, faer) each choose SIMD kernels at run time by the
instruction set (SSE, AVX2 + FMA, AVX-512, ...). Their results agree to rounding, but not
always to the last bit, across instruction sets. So bitwise identity of two results holds
only for the same installed packages on the same instruction set, and a timing means
little without the CPU. `gemsmpc bench`, the study manifest and the report record
:func:`platform_info` beside every timing and digest so two results can be compared
knowingly.
"""

from __future__ import annotations

import os
import platform as _platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

#: Environment variables that force the numerical libraries to another kernel set (the
#: test command's second pytest pass sets them); recorded when set.
KERNEL_ENV = (
    "GEMSMPC_SIMD",
    "ATEN_CPU_CAPABILITY",
    "MKL_CBWR",
    "OPENBLAS_CORETYPE",
    "NPY_DISABLE_CPU_FEATURES",
)

_VERSIONED = ("gemsmpc", "numpy", "scipy", "torch", "casadi")


def _cpuinfo() -> dict[str, str]:
    """The first processor's entries of /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip(), value.strip())
    return out


def isa_level(flags: set[str]) -> str:
    """The x86-64 instruction-set level of a set of /proc/cpuinfo flags: ``avx512``
    (avx512f + avx512dq + avx2 + fma), ``avx2`` (avx2 + fma), ``avx``, ``sse4.2`` or
    ``sse2``; ``unknown`` without flags."""
    if not flags:
        return "unknown"
    if {"avx512f", "avx512dq", "avx2", "fma"} <= flags:
        return "avx512"
    if {"avx2", "fma"} <= flags:
        return "avx2"
    if "avx" in flags:
        return "avx"
    if "sse4_2" in flags:
        return "sse4.2"
    return "sse2"


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _blas() -> list[dict[str, Any]]:
    """The loaded BLAS libraries with the kernel set each chose (threadpoolctl)."""
    from threadpoolctl import threadpool_info

    return [
        {k: lib.get(k) for k in ("prefix", "version", "architecture")}
        for lib in threadpool_info()
        if lib.get("user_api") == "blas"
    ]


def platform_info() -> dict[str, Any]:
    """JSON-ready description of this machine and process:

    - ``cpu``: CPU model name; ``machine``: the architecture (``x86_64``, ...);
    - ``isa``: instruction-set level of the CPU (:func:`isa_level`; on x86-64 Linux);
    - ``kernels``: what each library runs here: ``gemsmpc_core`` (``avx512|avx2|portable``),
      ``torch`` (ATen's CPU capability), ``blas`` (loaded BLAS libraries and their kernel
      set), and ``env``: the :data:`KERNEL_ENV` variables that are set;
    - ``versions``: python, gemsmpc, numpy, scipy, torch, casadi.
    """
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    kernels: dict[str, Any] = {}
    versions = _versions()
    try:
        from gemsmpc import _core

        kernels["gemsmpc_core"] = _core.simd_level()
        versions["gemsmpc"] = _core.__version__  # the running one, not an installed other
    except ImportError:  # a source tree without the built extension
        kernels["gemsmpc_core"] = None
    try:
        import torch

        kernels["torch"] = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        kernels["torch"] = None
    kernels["blas"] = _blas()
    kernels["env"] = {k: os.environ[k] for k in KERNEL_ENV if k in os.environ}
    return {
        "cpu": info.get("model name") or _platform.processor() or "unknown",
        "machine": _platform.machine(),
        "isa": isa_level(flags),
        "kernels": kernels,
        "versions": {"python": sys.version.split()[0], **versions},
    }


def describe(info: dict[str, Any] | None) -> str:
    """One line for tables and reports, e.g. ``AMD EPYC (x86_64, avx2; core avx2, torch
    AVX2, BLAS Haswell); numpy 2.4.6, torch 2.16.0, casadi 3.8.2``; ``not recorded`` for
    None (files written before the platform was recorded)."""
    if not info:
        return "not recorded"
    k = info.get("kernels", {})
    arch = ", ".join(sorted({str(b.get("architecture")) for b in k.get("blas", [])}))
    parts = [f"core {k.get('gemsmpc_core')}", f"torch {k.get('torch')}"]
    if arch:
        parts.append(f"BLAS {arch}")
    env = k.get("env") or {}
    if env:
        parts.append("forced: " + " ".join(f"{a}={b}" for a, b in env.items()))
    v = info.get("versions", {})
    libs = ", ".join(f"{n} {v.get(n)}" for n in ("numpy", "torch", "casadi") if v.get(n))
    return (f"{info.get('cpu', 'unknown')} ({info.get('machine', '?')}, "
            f"{info.get('isa', 'unknown')}; {', '.join(parts)}); {libs}")
