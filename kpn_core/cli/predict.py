"""``kpn predict``: keypoints of image files, as JSON and overlay pictures.

A thin layer over :class:`kpn_core.predict.Detector`; the crop policy and the
intrinsics are documented there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from ..checkpoint import resolve_model_path
from ..data import read_rgb
from ..files import write_text
from ..predict import Detector
from ..viz import draw_points, save_png
from . import add_inference_flags, add_model_flag


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "predict",
        help="keypoints of images (any size) with a trained model",
        description="Predict ordered 3D keypoints and the orientation flag for each image. Images are "
        "cut to a centred square (or --crop) and resized to the model; keypoints are reported in input pixels.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files (PNG, JPEG, ...)")
    add_model_flag(p)
    p.add_argument("--json", metavar="OUT", help="write all predictions to this JSON file ('-' for stdout)")
    p.add_argument(
        "--overlay", metavar="DIR", help="write each image with its keypoints drawn to DIR/<name>_keypoints.png"
    )
    add_inference_flags(p, precision="auto", batch=16, what="images")
    p.add_argument(
        "--crop",
        type=int,
        nargs=4,
        metavar=("X0", "Y0", "W", "H"),
        help="crop box in input pixels, for every image (default: centred square)",
    )
    cam = p.add_argument_group(
        "intrinsics of the input images (default: the model's training camera, scaled to the crop)"
    )
    cam.add_argument("--K", metavar="FILE", help="3x3 intrinsics: a JSON matrix or a text file with 9 numbers")
    cam.add_argument("--fx", type=float, help="focal length in pixels")
    cam.add_argument("--fy", type=float, help="vertical focal length (default: fx)")
    cam.add_argument("--cx", type=float, help="principal point u (default: (W - 1) / 2 of each image)")
    cam.add_argument("--cy", type=float, help="principal point v (default: (H - 1) / 2 of each image)")
    p.set_defaults(func=run)
    return p


def read_K_file(path: str) -> np.ndarray:
    """A 3x3 matrix from a JSON file (nested list) or a whitespace text file of 9 numbers."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such intrinsics file")
    text = p.read_text()
    try:
        K = np.asarray(json.loads(text), dtype=np.float64)
    except (json.JSONDecodeError, TypeError, ValueError):
        try:
            K = np.array(text.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}: intrinsics must be a JSON 3x3 matrix or 9 numbers") from None
    if K.size != 9:
        raise ValueError(f"{path}: intrinsics must have 9 numbers, got {K.size}")
    return K.reshape(3, 3)


def intrinsics_for(args, image_hw: tuple[int, int]) -> np.ndarray | None:
    """The K of one input image from the flags, or None for the model's default."""
    if args.K and args.fx is not None:
        raise ValueError("give either --K or --fx/--fy/--cx/--cy, not both")
    if args.K:
        return read_K_file(args.K)
    if args.fx is None:
        if any(v is not None for v in (args.fy, args.cx, args.cy)):
            raise ValueError("--fy/--cx/--cy need --fx")
        return None
    h, w = image_hw
    fy = args.fx if args.fy is None else args.fy
    cx = (w - 1) / 2.0 if args.cx is None else args.cx
    cy = (h - 1) / 2.0 if args.cy is None else args.cy
    return np.array([[args.fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _overlay_names(paths: list[str]) -> list[str]:
    """``<stem>_keypoints.png`` per image, numbered where two images share a stem."""
    names, seen = [], {}
    for p in paths:
        stem = Path(p).stem
        k = seen.get(stem, 0)
        seen[stem] = k + 1
        names.append(f"{stem}_keypoints.png" if k == 0 else f"{stem}-{k}_keypoints.png")
    return names


def _check_outputs_spare_inputs(args) -> None:
    """Refuse a --json file or an overlay that would overwrite one of the input images (or --K)."""
    inputs = {os.path.realpath(p): p for p in [*args.images, *([args.K] if args.K else [])]}
    outputs = []
    if args.json and args.json != "-":
        outputs.append(("--json", args.json))
    if args.overlay:
        outputs += [("--overlay", str(Path(args.overlay) / n)) for n in _overlay_names(args.images)]
    for flag, out in outputs:
        if os.path.realpath(out) in inputs:
            raise ValueError(f"{flag} would overwrite the input {inputs[os.path.realpath(out)]}; choose another path")


def run(args) -> int:
    if args.batch < 1:
        raise ValueError(f"--batch must be at least 1, got {args.batch}")
    _check_outputs_spare_inputs(args)
    images = [read_rgb(p) for p in args.images]  # fails first, naming the unreadable file
    Ks = [intrinsics_for(args, img.shape[:2]) for img in images]
    model_path = resolve_model_path(args.ckpt)
    det = Detector.from_checkpoint(
        model_path, device=args.device, precision=args.precision, batch_size=args.batch, onet_mirror=args.onet_mirror
    )
    preds = det(images, K=Ks, crop=None if args.crop is None else tuple(args.crop))

    if args.json:
        doc = {
            "model": str(model_path),
            "num_keypoints": det.num_keypoints,
            "predictions": [{"image": str(p), **pred.to_dict()} for p, pred in zip(args.images, preds, strict=True)],
        }
        text = json.dumps(doc, indent=1, allow_nan=False) + "\n"  # Detector refuses non-finite keypoints
        if args.json == "-":
            sys.stdout.write(text)
        else:
            write_text(args.json, text)
    if args.overlay:
        for img, pred, name in zip(images, preds, _overlay_names(args.images), strict=True):
            save_png(Path(args.overlay) / name, draw_points(img, pred.uv, labels=True))
    if args.json != "-":
        for p, pred in zip(args.images, preds, strict=True):
            pose = "" if pred.object_pose is None else f", object at {np.round(pred.object_pose[:3, 3], 2).tolist()}"
            print(
                f"{p}: confidence {pred.confidence:.2f} (object {pred.object_score:.2f}, flag {pred.flag_score:.2f}), "
                f"flag {pred.flag}, {pred.num_keypoints} keypoints, mean depth {pred.z.mean():.3f} "
                f"({pred.intrinsics_source} intrinsics){pose}"
            )
        if args.json:
            print(f"wrote {args.json}")
        if args.overlay:
            print(f"wrote {len(preds)} overlays to {args.overlay}")
    return 0
