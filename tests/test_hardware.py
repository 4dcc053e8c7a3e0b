"""kpn_core.hardware: one answer to "is bfloat16 native here?" for training and inference."""

from __future__ import annotations

import pytest
import torch

from kpn_core import hardware
from kpn_core.fast import resolve_precision
from kpn_core.hardware import autocast_dtype, native_bf16, resolve_device

CPU = torch.device("cpu")
AVX512 = {"fpu", "sse2", "avx2", "avx512f", "avx512bw", "avx512_vnni"}  # e.g. a Xeon Cascade Lake


@pytest.mark.parametrize(
    "flags, native",
    [(AVX512, False), (AVX512 | {"avx512_bf16"}, True), (AVX512 | {"amx_bf16", "amx_tile"}, True), ({"sse2"}, False)],
)
def test_cpu_bf16_from_cpu_flags_for_training_and_inference(monkeypatch, flags, native):
    monkeypatch.setattr(hardware, "cpu_flags", lambda: set(flags))
    # oneDNN says yes on any AVX-512 CPU, where bf16 is emulated and slower; it must not be asked.
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True, raising=False)
    assert native_bf16(CPU) is native
    assert autocast_dtype("auto", CPU) is (torch.bfloat16 if native else None)
    assert resolve_precision("auto", CPU) == ("bf16" if native else "fp32-fast")


def test_without_cpu_flags_onednn_answers(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_flags", set)
    for answer in (True, False):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda a=answer: a, raising=False)
        assert hardware.cpu_has_native_bf16() is (answer and torch.backends.mkldnn.is_available())


def test_explicit_precisions_and_devices():
    assert autocast_dtype("fp32", CPU) is None and autocast_dtype("bf16", CPU) is torch.bfloat16
    assert native_bf16(torch.device("meta")) is False
    assert resolve_precision("auto", torch.device("meta")) == "fp32"
    assert resolve_device("cpu") == CPU
    if not torch.cuda.is_available():
        assert resolve_device("auto") == CPU
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda")


def test_cpu_flags_of_this_machine():
    flags = hardware.cpu_flags()
    assert isinstance(flags, set)
    if flags:  # Linux: the flags line of /proc/cpuinfo
        assert hardware.cpu_has_native_bf16() is bool({"amx_bf16", "avx512_bf16"} & flags)
