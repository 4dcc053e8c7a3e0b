"""Inference paths: one function that turns a trained KeypointNet into a fast callable.

``compile_for_inference`` is what ``kpn predict``, the Python API (kpn_core.predict)
and the ROS node use. The path is chosen per device by ``precision``:

==============  =====================================================================
``fp32``        the eager model in eval mode: the reference every other path is
                checked against (tests/test_fast.py).
``fp32-fast``   the inference graph (kpn_core.fused) in float32 (same arithmetic up to rounding).
``bf16``        the inference graph with bfloat16 convolutions; spatial softmax and
                expectations stay in float32.
``onnx``        the float32 inference graph exported to ONNX and run by ONNX Runtime
                (kpn_core.export).
``auto``        ``bf16`` where the device computes bfloat16 natively (CPUs with AMX or
                AVX512-BF16, CUDA GPUs with bf16), else ``fp32-fast``.
==============  =====================================================================

The fast graph and its low-precision guards are in kpn_core.fused; the ONNX path in
kpn_core.export.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch
from torch import Tensor

from .export import onnx_inference_session  # imports onnxruntime only when a session opens
from .fused import DEFAULT_FLAG_MARGIN_PX, DEFAULT_GUARD_PX, DEFAULT_TILE, FastKeypointNet, map_spread_px
from .hardware import native_bf16
from .model import FlagClassifier, KeypointNet

logger = logging.getLogger(__name__)

InferenceFn = Callable[[Tensor], dict[str, Tensor]]
PRECISIONS = ("auto", "fp32", "fp32-fast", "bf16", "onnx")  # inference paths (training has TRAIN_PRECISIONS)


def resolve_precision(precision: str, device: torch.device) -> str:
    """Turn ``auto`` into a concrete precision for ``device``; validate the others."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
    if precision != "auto":
        return precision
    if native_bf16(device):
        return "bf16"
    return "fp32-fast" if device.type in ("cpu", "cuda") else "fp32"


def _check_images(images: Tensor) -> None:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be a (B, 3, H, W) tensor; got shape {tuple(images.shape)}")


def compile_for_inference(
    model: KeypointNet,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
    *,
    tile: int = DEFAULT_TILE,
    fuse: bool = True,
    flag_margin_px: float = DEFAULT_FLAG_MARGIN_PX,
    guard_px: float = DEFAULT_GUARD_PX,
    calibration_images: Tensor | None = None,
    num_threads: int | None = None,
    warmup: tuple[int, int, int] | None = None,
    onet_mirror: bool = False,
) -> InferenceFn:
    """A callable mapping images to keypoints.

    Args:
        model: a KeypointNet (its O-Net provides the flag). Not modified, except that
            ``precision="fp32"`` moves it to ``device`` and puts it in eval mode.
        device: where to run.
        precision: one of :data:`PRECISIONS` (see the module docstring). ``fp32`` is the
            eager reference; ``auto`` is the fastest path this device supports.
        tile, fuse, flag_margin_px, guard_px, calibration_images: :class:`FastKeypointNet`
            options (fast paths only); pass a few real frames as ``calibration_images``
            to calibrate the bf16 keypoint guard on the data it will see.
        num_threads: if given, ``torch.set_num_threads`` (process-wide) for CPU paths;
            ONNX Runtime gets the same count.
        warmup: optional (B, H, W): run one dummy batch now, so that the first real frame
            does not pay for oneDNN primitive creation or ONNX Runtime's first run.
        onet_mirror: the flag from the O-Net's points averaged with those of the mirrored
            image (:func:`kpn_core.model.mirror_averaged_uv`; twice the O-Net's cost; not
            with ``onnx``).
    Returns:
        fn(images (B, 3, H, W) float in [0, 1]) -> dict with ``uv`` (B, N, 2) pixels,
        ``z`` (B, N), ``flag`` (B,), ``spread`` (B, N) keypoint-map spreads in pixels and,
        for a model with an O-Net, ``onet_uv`` (B, 2, 2), float32 on ``device``.
    """
    device = torch.device(device)
    precision = resolve_precision(precision, device)
    has_onet = model.onet is not None
    if onet_mirror and not has_onet:
        raise ValueError("onet_mirror needs a model with an O-Net")
    if onet_mirror and precision == "onnx":
        raise ValueError("onet_mirror is not available with precision 'onnx' (the exported graph has one O-Net pass)")
    if isinstance(model.onet, FlagClassifier):  # antisymmetric already: averaging would return its points as they are
        onet_mirror = False
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input sizes: let cuDNN pick its kernels once
    logger.debug("inference on %s with precision %s", device, precision)

    if precision == "fp32":
        model = model.to(device).eval()
        net: Callable[[Tensor], dict[str, Tensor]] = model.forward_mirrored_flag if onet_mirror else model
    elif precision == "onnx":
        if device.type != "cpu":
            raise ValueError(f"precision 'onnx' runs on the CPU (ONNX Runtime); got device {device}")
        net = onnx_inference_session(model, num_threads=num_threads or torch.get_num_threads())
    else:
        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        # Built from the weights and BatchNorm running statistics: the model's mode is irrelevant.
        net = FastKeypointNet(
            model,
            dtype,
            tile=tile,
            fuse=fuse,
            flag_margin_px=flag_margin_px,
            guard_px=guard_px,
            calibration_images=calibration_images,
            device=device,
            onet_mirror=onet_mirror,
        )

    @torch.inference_mode()
    def run(images: Tensor) -> dict[str, Tensor]:
        _check_images(images)
        out = net(images.to(device, torch.float32, non_blocking=True))
        res = {k: out[k].float() for k in ("uv", "z", "flag")}
        res["spread"] = (out["spread"] if "spread" in out else map_spread_px(out["prob"].float())).float()
        if has_onet:
            res["onet_uv"] = out["onet_uv"].float()
        return res

    if warmup is not None:
        b, h, w = warmup
        run(torch.zeros(b, 3, h, w, device=device))
    return run
