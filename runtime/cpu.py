"""What the CPU can do, from its feature flags (``/proc/cpuinfo`` on Linux).

One question matters to the runtime: can onnxruntime's int8 kernels run 8-bit weights
exactly here? On x86, MLAS multiplies uint8 activations by int8 weights. With AVX-512 VNNI,
AVX-VNNI or AMX-INT8 the products are summed in 32 bits. Without them (AVX2 and AVX-512
F/BW only) the kernel uses ``vpmaddubsw``, which adds pairs of u8 × s8 products in a
*saturating* int16: 2 · 255 · 127 = 64,770 > 32,767, so full-range weights can overflow
(onnxruntime's quantization docs: "use reduce_range … on non-VNNI machines"). With 7-bit
weights (|w| ≤ 64, ``reduce_range``) the pair sum is at most 2 · 255 · 64 = 32,640, which
always fits: such graphs are exact on every x86 CPU. :func:`int8_weights_exact` says whether
weights of a given bit width are safe on this CPU.

``DIFFREN_CPU_FLAGS`` (space-separated flags) overrides what is read, so the behaviour on
another CPU can be reproduced (tests use it).
"""
from __future__ import annotations

import os
import platform
from functools import lru_cache

#: Flags whose int8 dot products accumulate in 32 bits (no int16 saturation).
INT8_DOT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")
#: Largest |weight| whose u8 × s8 pair sums fit int16 on any x86 CPU: 2·255·64 = 32,640 ≤ 32,767.
SAFE_WEIGHT_ABS = 64


@lru_cache(maxsize=None)
def _read_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``DIFFREN_CPU_FLAGS`` if set, else ``/proc/cpuinfo``; empty if unknown)."""
    override = os.environ.get("DIFFREN_CPU_FLAGS")
    if override is not None:
        return frozenset(override.split())
    return _read_flags()


def is_x86() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64", "i386", "i686", "x86")


def has_int8_dot() -> bool:
    """True where int8 products accumulate in 32 bits (VNNI / AMX), or on a non-x86 CPU."""
    if not is_x86() and "DIFFREN_CPU_FLAGS" not in os.environ:
        return True  # the saturating u8×s8 path is an x86 (pmaddubsw) property
    return any(f in cpu_flags() for f in INT8_DOT_FLAGS)


def int8_weights_exact(weight_bits: int) -> bool:
    """Whether int8 graphs with ``weight_bits``-bit weights run without int16 saturation here."""
    return int(weight_bits) <= 7 or has_int8_dot()


def isa_summary() -> str:
    """A short description of the SIMD level, for benchmark tables: e.g. "AVX-512 + VNNI + AMX"."""
    f = cpu_flags()
    if not f:
        return platform.machine() or "unknown"
    parts = ["AVX-512" if "avx512f" in f else ("AVX2" if "avx2" in f else platform.machine())]
    if "avx512_vnni" in f or "avx_vnni" in f:
        parts.append("VNNI")
    if "amx_int8" in f or "amx_tile" in f:
        parts.append("AMX")
    if "avx512_bf16" in f:
        parts.append("BF16")
    return " + ".join(parts)
