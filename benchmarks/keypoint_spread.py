"""How far apart a model's keypoints are, and how much of the car they cover, on a render set.

    .venv/bin/python benchmarks/keypoint_spread.py --models kpn_core/models/default.safetensors \\
        kpn_core/models/car64-strided-points.safetensors --renders data/eval14/a-heldout

One JSON line per model: the keypoint template's nearest-neighbour distances (median, object
units; the separation loss ``max(0, delta - d^2)`` pushes them to at least ``sqrt(delta)``) and
its extent along the object's x / y / z (length / width / height of the canonical car); per
view (up to ``--views``), the median and the minimum nearest-neighbour distance of the 3D
keypoints in the camera frame (medians over the views); and the coverage of the car in the image
(benchmarks/real_photos.py's ``render_coverage``: the keypoints' range over the car's box).
docs/results.md, "Where the keypoints sit", is this table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from kpn_core.checkpoint import load_model, resolve_model_path
from kpn_core.data import read_pixels
from kpn_core.dataset import load_dataset
from kpn_core.metrics import nearest_keypoint_distances, spaced_indices
from kpn_core.object_pose import template_from_info
from kpn_core.predict import Detector

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_photos import render_coverage  # noqa: E402


def spread(model_path: Path, renders: Path, views: int) -> dict:
    """The figures of one model (see the module docstring)."""
    model, info = load_model(model_path)
    template = template_from_info(info, model.cfg.num_keypoints)
    det = Detector.from_checkpoint(model_path)
    data = load_dataset(renders)
    ids = list(data.views)
    preds = det([read_pixels(data.views[ids[i]])[0] for i in spaced_indices(len(ids), views)])
    nn = np.stack([nearest_keypoint_distances(p.points_cam) for p in preds])  # (V, N)
    out = {"model": str(model_path), "views": len(preds)}
    if template is not None:
        t = template.numpy()
        out["template_nn_median"] = round(float(np.median(nearest_keypoint_distances(t))), 3)
        out["template_extent_xyz"] = (t.max(0) - t.min(0)).round(2).tolist()
    out["view_nn_median"] = round(float(np.median(np.median(nn, axis=1))), 3)
    out["view_nn_min"] = round(float(np.median(nn.min(axis=1))), 3)
    out["coverage"] = render_coverage(det, renders, views)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True, help="model files (or run directories)")
    ap.add_argument("--renders", type=Path, required=True, help="a render set (kpn render, benchmarks/eval_sets.py)")
    ap.add_argument("--views", type=int, default=200, help="views to measure, evenly spaced (default 200)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not (args.renders / "pairs.jsonl").is_file():
        print(f"error: {args.renders}: not a render set (no pairs.jsonl)", file=sys.stderr)
        return 2
    for m in args.models:
        print(json.dumps(spread(resolve_model_path(m), args.renders, args.views)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
