"""`--precision auto`: bf16 only where the CPU computes it natively (capability query mocked both
ways), on CUDA where the GPU does, fp32 otherwise; what the CLI and the Predictor report."""
from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner

from mvdepth_cli import hardware
from mvdepth_cli.cli import cli
from mvdepth_cli.predictor import Predictor


def _cpu(monkeypatch, amx: bool, avx512_bf16: bool) -> None:
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)


@pytest.mark.parametrize("amx, avx512_bf16, expected", [(True, True, "bf16"), (False, True, "bf16"),
                                                         (True, False, "bf16"), (False, False, "fp32")])
def test_auto_follows_native_bf16(monkeypatch, amx: bool, avx512_bf16: bool, expected: str) -> None:
    _cpu(monkeypatch, amx, avx512_bf16)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    precision, why = hardware.resolve_precision("auto", "cpu")
    assert precision == expected and why.startswith("auto: ")
    assert ("has AMX" in why) == (expected == "bf16" and amx)


def test_an_isa_cap_below_bf16_means_fp32(monkeypatch) -> None:
    _cpu(monkeypatch, True, True)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    precision, why = hardware.resolve_precision("auto")
    assert precision == "fp32" and "ONEDNN_MAX_CPU_ISA=AVX2" in why
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
    assert hardware.resolve_precision("auto")[0] == "bf16"


def test_explicit_precisions_pass_through_and_bad_ones_are_refused() -> None:
    assert hardware.resolve_precision("fp16") == ("fp16", "as asked")
    with pytest.raises(ValueError, match="unknown precision"):
        hardware.resolve_precision("int4")


def test_cuda_auto_uses_the_gpus_bf16(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert hardware.resolve_precision("auto", "cuda")[0] == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert hardware.resolve_precision("auto", "cuda")[0] == "fp32"


def test_predictor_resolves_auto_and_says_why(monkeypatch, tiny_weights) -> None:
    _cpu(monkeypatch, False, False)
    p = Predictor(weights=tiny_weights, precision="auto")
    assert p.precision == "fp32" and p.dtype == torch.float32 and "neither AMX" in p.precision_reason
    assert Predictor(weights=tiny_weights).precision == "fp32"  # the library's default stays fp32


def test_version_says_whether_bf16_is_native() -> None:
    out = CliRunner().invoke(cli, ["--version"]).output
    assert "bf16 on this CPU:" in out and ("native" in out or "emulated" in out)
