"""What the node's `min_flag_score` costs and saves, on held-out renders.

    .venv/bin/python benchmarks/flag_gate.py --model kpn_core/models/default.safetensors \\
        --sets data/eval14/a-heldout data/eval14/b-fov40

For each render set, the views (up to ``--views``) through the model's calibrated confidence
(kpn_core.calibrate.view_features, as `kpn calibrate` sees them) and, for each ``--min-flag-score``,
the share of the views whose O-Net flag is right that would get a pose (confidence over the
model's threshold and flag score at least the floor) and how many of the wrong-flag views would.
One JSON line per set and floor; docs/ros.md's `min_flag_score` table is this output.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from kpn_core.calibrate import view_features
from kpn_core.checkpoint import SHIPPED_MODEL, load_model
from kpn_core.confidence import ConfidenceModel
from kpn_core.dataset import load_dataset
from kpn_core.fast import compile_for_inference
from kpn_core.object_pose import template_from_info
from kpn_core.predict import default_model_intrinsics


def gate_rows(model_path: Path, render_set: Path, floors: list[float], views: int) -> list[dict]:
    """One row per floor: right-flag views with poses (share) and wrong-flag views with poses (count)."""
    model, info = load_model(model_path)
    conf = ConfidenceModel.from_info(info)
    template = template_from_info(info, model.cfg.num_keypoints)
    fn = compile_for_inference(model, "cpu", "fp32")
    with torch.inference_mode():
        feats, right = view_features(
            fn, model, load_dataset(render_set), template, default_model_intrinsics(model.cfg.image_size, info), views
        )
    scores = conf.scores({k: torch.from_numpy(v) for k, v in feats.items() if k != "flag"})
    s = {k: v.numpy() for k, v in scores.items()}
    passes = s["confidence"] >= conf.threshold
    rows = []
    for floor in floors:
        posed = passes & (s["flag_score"] >= floor)
        rows.append({
            "set": render_set.name, "min_flag_score": floor, "views": int(len(right)),
            "right_flag_views_posed": round(float(posed[right].mean()), 4),
            "wrong_flag_views_posed": int(posed[~right].sum()), "wrong_flag_views": int((~right).sum()),
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=SHIPPED_MODEL)
    ap.add_argument("--sets", type=Path, nargs="+", required=True, help="render dataset directories")
    ap.add_argument("--min-flag-score", type=float, nargs="+", default=[0.0, 0.7, 0.8, 0.9])
    ap.add_argument("--views", type=int, default=400, help="views per set, evenly spaced (default 400)")
    args = ap.parse_args()
    for render_set in args.sets:
        for row in gate_rows(args.model, render_set, args.min_flag_score, args.views):
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
