"""ONNX export of the inference graph, and an ONNX Runtime inference path.

The exported graph is :class:`kpn_core.fused.FastKeypointNet` in float32 with plain
operators (BatchNorm folded, heads merged, no oneDNN fusion, no polyphase tiling, no
low-precision guards): images (B, 3, H, W) float32 in [0, 1] -> ``uv`` (B, N, 2)
pixels, ``z`` (B, N), ``flag`` (B,) float 0/1; B, H and W are dynamic axes.
The graph contains the O-Net and the flag (Greater + Cast), so one session call
gives everything :func:`kpn_core.fast.compile_for_inference` gives.
"""

from __future__ import annotations

import copy
import io
import logging
import os
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from .files import write_bytes
from .fused import FastKeypointNet
from .model import KeypointNet

logger = logging.getLogger(__name__)

OUTPUT_NAMES = ("uv", "z", "flag", "spread", "onet_uv")
DEFAULT_OPSET = 17


class _TupleOutputs(nn.Module):
    """ONNX wants positional outputs: :data:`OUTPUT_NAMES` in order."""

    def __init__(self, net: FastKeypointNet):
        super().__init__()
        self.net = net

    def forward(self, images: Tensor) -> tuple[Tensor, ...]:
        out = self.net(images)
        return tuple(out[name] for name in OUTPUT_NAMES)


def onnx_graph(model: KeypointNet) -> nn.Module:
    """The float32 plain-operator inference graph that is exported (see module docstring)."""
    net = FastKeypointNet(model, torch.float32, tile=0, fuse=False, flag_margin_px=0.0, guard_px=0.0)
    return _TupleOutputs(net).cpu().eval()


def export_onnx_bytes(model: KeypointNet, image_size: int | None = None, opset: int = DEFAULT_OPSET) -> bytes:
    """The serialised ONNX model of :func:`onnx_graph`.

    Args:
        model: the trained network.
        image_size: side of the example image used for tracing (default: the model's
            training size); H and W stay dynamic in the exported graph (multiples of
            ``model.cfg.stride``).
        opset: ONNX opset version.
    """
    size = image_size or model.cfg.image_size
    example = torch.rand(1, 3, size, size)
    buf = io.BytesIO()
    axes = {
        "images": {0: "batch", 2: "height", 3: "width"},
        "uv": {0: "batch"},
        "z": {0: "batch"},
        "flag": {0: "batch"},
    }
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript-based exporter (onnxscript, needed by the dynamo exporter, is not
        # a dependency) warns about its own deprecation and about shape-dependent Python ints.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            onnx_graph(model),
            (example,),
            buf,
            dynamo=False,
            input_names=["images"],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=axes,
            opset_version=opset,
        )
    return buf.getvalue()


def export_onnx(
    model: KeypointNet,
    path: str | os.PathLike,
    image_size: int | None = None,
    opset: int = DEFAULT_OPSET,
    verify: bool = True,
) -> dict:
    """Write the model as ONNX (atomically) and, optionally, check it against PyTorch.

    Args:
        model: the trained network.
        path: destination ``.onnx`` file.
        image_size: example size for tracing and verification (default: the model's).
        opset: ONNX opset version.
        verify: run the file with ONNX Runtime on a random image and compare with the
            eager float32 model; raises ValueError if keypoints differ by more than 0.01 px.
    Returns:
        dict with ``path`` and, when verified, ``max_keypoint_diff_px``.
    """
    path = Path(path)
    data = export_onnx_bytes(model, image_size, opset)
    write_bytes(path, data)
    result: dict = {"path": str(path)}
    if verify:
        size = image_size or model.cfg.image_size
        images = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
        with torch.inference_mode():
            ref = copy.deepcopy(model).cpu().eval()(images)  # leave the caller's model as it is
        out = OnnxKeypointNet(data)(images)
        diff = float((out["uv"] - ref["uv"]).abs().max())
        if diff > 0.01 or not torch.equal(out["flag"], ref["flag"]):
            raise ValueError(
                f"{path}: the exported model disagrees with PyTorch (max keypoint difference {diff:.3g} px)"
            )
        result["max_keypoint_diff_px"] = diff
    logger.info("wrote %s", path)
    return result


class OnnxKeypointNet:
    """Keypoints from an exported model with ONNX Runtime (CPU).

    Args:
        model: path of an ``.onnx`` file, or its bytes.
        num_threads: intra-op threads (default: ``torch.get_num_threads()``).
    """

    def __init__(self, model: str | os.PathLike | bytes, num_threads: int | None = None):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ValueError("precision 'onnx' needs onnxruntime: pip install 'kpn[onnx]'") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = num_threads or torch.get_num_threads()
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        src = model if isinstance(model, bytes) else str(model)
        if not isinstance(model, bytes) and not Path(model).is_file():
            raise FileNotFoundError(f"{model}: no such ONNX file")
        self.session = ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])

    def __call__(self, images: Tensor) -> dict[str, Tensor]:
        """images (B, 3, H, W) float32 -> dict of :data:`OUTPUT_NAMES` (as FastKeypointNet's)."""
        arr = images.detach().to("cpu", torch.float32).contiguous().numpy()
        outs = self.session.run(list(OUTPUT_NAMES), {"images": arr})
        return {name: torch.from_numpy(o) for name, o in zip(OUTPUT_NAMES, outs, strict=True)}


def onnx_inference_session(model: KeypointNet, num_threads: int | None = None) -> OnnxKeypointNet:
    """Export ``model`` in memory and open it with ONNX Runtime."""
    return OnnxKeypointNet(export_onnx_bytes(model), num_threads=num_threads)
