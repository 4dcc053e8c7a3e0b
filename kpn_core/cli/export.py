"""``kpn export``: write a trained model in a deployable format (ONNX).

A thin layer over :func:`kpn_core.export.export_onnx`; the exported graph is
documented there.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..checkpoint import load_model, resolve_model_path
from ..export import DEFAULT_OPSET, export_onnx


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export",
        help="export a trained model to ONNX",
        description="Export the float32 inference graph (O-Net, flag and keypoint network; BatchNorm folded) to ONNX. "
        "Input 'images' (B, 3, H, W) float32 RGB in [0, 1]; outputs 'uv' (B, N, 2) pixels, 'z' (B, N), 'flag' (B,). "
        "The file is checked against PyTorch with ONNX Runtime before the command succeeds.",
    )
    p.add_argument("model", metavar="MODEL", help="model file: RUN/model, RUN/model.safetensors or RUN")
    p.add_argument("--onnx", required=True, metavar="OUT", help="destination .onnx file")
    p.add_argument("--image-size", type=int, default=None, help="example image side for tracing (default: the model's)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (default: {DEFAULT_OPSET})")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    out = Path(args.onnx)
    if out.suffix != ".onnx":
        raise ValueError(f"--onnx {args.onnx}: the file name must end in .onnx")
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: exists (use --force to overwrite)")
    if args.image_size is not None and args.image_size < 8:
        raise ValueError(f"--image-size must be at least 8, got {args.image_size}")
    model, _ = load_model(resolve_model_path(args.model))
    if args.image_size is not None and args.image_size % model.cfg.stride:
        raise ValueError(
            f"--image-size {args.image_size}: must be a multiple of the model's stride {model.cfg.stride}"
        )
    result = export_onnx(model, out, image_size=args.image_size, opset=args.opset)
    print(json.dumps(result))
    return 0
