"""What an O-Net costs at inference: two model files side by side, interleaved.

    .venv/bin/python benchmarks/onet_cost.py --models kpn_core/models/car64-strided-points.safetensors \\
        kpn_core/models/default.safetensors --threads 1

For each model: its O-Net's parameters, one 64 px crop through the O-Net alone and through the
whole inference function (``kpn_core.fast.compile_for_inference``, ``--precision``), and one 640x480
frame through the :class:`kpn_core.predict.Detector` (scikit-image's astronaut: crop, network,
confidence, object pose). Medians after warm-up, the models taking turns so that load from other
processes hits both alike. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import cpu_info, photos  # noqa: E402  (sibling benchmark scripts)
from strided import interleaved_medians  # noqa: E402

from kpn_core.checkpoint import load_model  # noqa: E402
from kpn_core.fast import compile_for_inference  # noqa: E402
from kpn_core.predict import Detector  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs=2, required=True, metavar=("A", "B"), help="two model files with O-Nets")
    p.add_argument("--calls", type=int, default=40, help="timed calls per model and figure (default: 40)")
    p.add_argument("--precision", default="auto", help="inference path (default: auto, the Detector's)")
    p.add_argument("--threads", type=int, help="torch.set_num_threads")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from skimage import data

    frame = np.ascontiguousarray(cv2.resize(data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA))
    names = [Path(m).stem for m in args.models]
    models, fns, dets = {}, {}, {}
    for name, path in zip(names, args.models, strict=True):
        model, _ = load_model(path)
        if model.onet is None:
            print(f"error: {path}: the model has no O-Net", file=sys.stderr)
            return 2
        models[name], fns[name] = model, compile_for_inference(model, "cpu", args.precision)
        dets[name] = Detector.from_checkpoint(path, precision=args.precision)
    crop = photos(next(iter(models.values())).cfg.image_size)[:1].contiguous()
    with torch.inference_mode():
        onet = interleaved_medians({k: lambda i, m=m: m.onet(crop) for k, m in models.items()}, args.calls, 5)
        crop_ms = interleaved_medians({k: lambda i, f=f: f(crop) for k, f in fns.items()}, args.calls, 5)
    frame_ms = interleaved_medians({k: lambda i, d=d: d(frame) for k, d in dets.items()}, args.calls, 5)
    result = {
        name: {
            "onet_kind": models[name].cfg.onet_kind,
            "onet_parameters": sum(t.numel() for t in models[name].onet.parameters()),
            "onet_ms_per_crop": round(onet[name], 2),
            "inference_ms_per_crop": round(crop_ms[name], 2),
            "detector_ms_per_640x480_frame": round(frame_ms[name], 2),
        }
        for name in names
    }
    result.update(precision=args.precision, threads=torch.get_num_threads(), cpu=cpu_info())
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
