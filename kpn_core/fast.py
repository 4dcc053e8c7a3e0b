"""Inference paths: one function that turns a trained KeypointNet into a fast callable.

``compile_for_inference`` is what ``kpn predict``, the Python API (kpn_core.predict)
and the ROS node use. The fast path is chosen per device; ``precision="fp32"`` is
the eager reference every faster path is checked against.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from .model import KeypointNet

InferenceFn = Callable[[Tensor], dict[str, Tensor]]


def compile_for_inference(model: KeypointNet, device: str | torch.device = "cpu", precision: str = "fp32") -> InferenceFn:
    """A callable mapping images to keypoints, with the model in eval mode.

    Args:
        model: a KeypointNet (its O-Net provides the flag).
        device: where to run.
        precision: ``fp32`` (eager reference).
    Returns:
        fn(images (B, 3, H, W) float in [0, 1]) -> dict with ``uv`` (B, N, 2) pixels,
        ``z`` (B, N) and ``flag`` (B,), float32 on the CPU-or-device of the input.
    """
    if precision != "fp32":
        raise ValueError(f"precision must be 'fp32', got {precision!r}")
    model = model.to(device).eval()

    @torch.inference_mode()
    def run(images: Tensor) -> dict[str, Tensor]:
        out = model(images.to(device))
        return {"uv": out["uv"].float(), "z": out["z"].float(), "flag": out["flag"].float()}

    return run
