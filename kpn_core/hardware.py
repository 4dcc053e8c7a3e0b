"""What the machine computes fast: CPU feature flags and native bfloat16 support.

One answer for training (``--precision auto``) and inference (``precision="auto"``):
bfloat16 pays only where the hardware has it (AMX or AVX512-BF16 on CPUs, bf16 on
CUDA GPUs); elsewhere oneDNN emulates it, slower than float32.
"""

from __future__ import annotations

from pathlib import Path

import torch


def cpu_flags() -> set[str]:
    """The CPU feature flags of this machine (from /proc/cpuinfo; empty where absent)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_has_native_bf16() -> bool:
    """True where bfloat16 convolutions run on dedicated hardware (AMX or AVX512-BF16).

    Elsewhere oneDNN emulates bf16 and it is slower than float32.
    """
    flags = cpu_flags()
    if flags:
        return bool({"amx_bf16", "avx512_bf16"} & flags)
    # No /proc/cpuinfo (macOS, Windows): ask oneDNN, which says yes on any AVX-512 CPU,
    # where bf16 is emulated; the best answer there is.
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively: the ``auto`` precision of training and inference.

    CUDA: ``torch.cuda.is_bf16_supported()``; CPU: :func:`cpu_has_native_bf16`; else False.
    """
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and cpu_has_native_bf16()


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` picks CUDA when available; asking for CUDA without one is an error."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"device {str(device)!r} is not a torch device (auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested, but PyTorch sees no CUDA GPU (use --device cpu)")
    return dev


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for a precision setting, or None for plain float32.

    ``auto`` uses bfloat16 where the hardware computes it natively (:func:`native_bf16`:
    CUDA GPUs with bf16, CPUs with AMX or AVX512-BF16), where it is several times
    faster (docs/training.md). Elsewhere it is float32.
    """
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    return torch.bfloat16 if native_bf16(device) else None
