"""What this machine computes natively, and the precision `auto` picks from it.

bf16 is fast only where the CPU has bf16 instructions (AMX tiles or AVX512-BF16) and oneDNN may
use them; elsewhere (AVX2-only CPUs: most laptops, AMD Zen 2/3) torch emulates it, several times
slower than fp32. CUDA computes bf16 natively.
"""
from __future__ import annotations

import os

import torch

PRECISIONS = ("auto", "fp32", "bf16", "fp16", "int8")  # int8: onnxruntime on a CPU (`quantize`)
# oneDNN's ISA caps (ONEDNN_MAX_CPU_ISA / DNNL_MAX_CPU_ISA), lowest first: bf16 instructions begin at
# AVX512_CORE_BF16; AMX at AVX512_CORE_AMX.
_ISA_ORDER = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
              "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX", "AVX512_CORE_AMX",
              "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2", "DEFAULT", "ALL")


def _onednn_isa_cap() -> str | None:
    for var in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        value = os.environ.get(var, "").strip().upper()
        if value:
            return value
    return None


def cpu_bf16() -> tuple[bool, str]:
    """(whether this CPU computes bf16 natively for torch, the reason in words)."""
    amx, avx512_bf16 = torch.cpu._is_amx_tile_supported(), torch.cpu._is_avx512_bf16_supported()
    if not (amx or avx512_bf16):
        return False, "this CPU has neither AMX nor AVX512-BF16: bf16 would be emulated"
    cap = _onednn_isa_cap()
    if cap in _ISA_ORDER and _ISA_ORDER.index(cap) < _ISA_ORDER.index("AVX512_CORE_BF16"):
        return False, f"ONEDNN_MAX_CPU_ISA={cap} keeps oneDNN from the CPU's bf16 instructions"
    return True, f"this CPU has {'AMX' if amx else 'AVX512-BF16'}"


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> tuple[str, str]:
    """'auto' -> ('bf16' | 'fp32', why) for `device`; any other precision is returned as asked."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (use {', '.join(PRECISIONS)})")
    if precision != "auto":
        return precision, "as asked"
    if torch.device(device).type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return "bf16", "auto: this GPU computes bf16 natively"
        return "fp32", "auto: this GPU has no native bf16"
    native, why = cpu_bf16()
    return ("bf16" if native else "fp32"), f"auto: {why}"
