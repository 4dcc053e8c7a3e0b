"""Which part of the keypoints costs the pose: their pixels or their depths?

    .venv/bin/python benchmarks/keypoint_error_parts.py --model kpn_core/models/default.safetensors \\
        --sets data/eval14/a-heldout data/eval14/b-fov40

The model's keypoint template (kpn_core.object_pose), put in each view with the view's true
pose, is what a network whose keypoints followed the template exactly would give: its pixels
``uv*`` and depths ``z*``. Swapping one half of the predictions for the template's tells
which half the rotation error comes from. Rows per set (pairwise rotation error, median /
mean, degrees):

* ``network``: the predictions as ``kpn eval`` scores them (depths moved to each view's lens,
  kpn_core.eval.at_view_focal);
* ``depth_scaled``: every depth multiplied by f / f_train instead (what the Detector and
  ``kpn eval`` did before 2026-12-22; the same as no correction, a uniform scale);
* ``template_uv``: ``uv*`` with the network's depths; ``template_z``: the network's pixels
  with ``z*``; ``template_mean_z``: the network's relief about ``z*``'s mean (an oracle distance).

Also the median pixel error, the median depth error about each view's mean (the relief) and
of the mean. One JSON line per set.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from kpn_core.checkpoint import load_model
from kpn_core.dataset import load_dataset
from kpn_core.eval import at_view_focal, predict_views
from kpn_core.fast import compile_for_inference
from kpn_core.geometry import (
    mean_focal,
    procrustes,
    project,
    relative_pose,
    rotation_distance,
    transform_points,
    unproject,
)
from kpn_core.object_pose import template_from_info
from kpn_core.predict import default_model_intrinsics


def error_parts(model_path: Path, render_set: Path) -> dict:
    model, info = load_model(model_path)
    template = template_from_info(info, model.cfg.num_keypoints)
    if template is None:
        raise SystemExit(f"{model_path}: the model file has no keypoint template")
    dataset = load_dataset(render_set)
    pairs = list(dataset.pairs)
    view_ids = list(dict.fromkeys(v for p in pairs for v in p))
    size = model.cfg.image_size
    fn = compile_for_inference(model, "cpu", "fp32")
    with torch.inference_mode():
        raw = predict_views(fn, dataset, view_ids, size, progress=False)
    K_model = default_model_intrinsics(size, info)
    preds = at_view_focal(raw, K_model)
    idx = preds.index()
    ia = np.array([idx[a] for a, _ in pairs])
    ib = np.array([idx[b] for _, b in pairs])
    K = torch.from_numpy(preds.K)
    cam_from_world = torch.from_numpy(np.stack([dataset.views[v].cam_from_world for v in view_ids]))
    T_true = relative_pose(cam_from_world[ia], cam_from_world[ib])
    ideal = transform_points(cam_from_world, template.expand(len(view_ids), -1, -1))
    uv_t, z_t = project(ideal, K), ideal[..., 2]
    uv, z = torch.from_numpy(preds.uv), torch.from_numpy(preds.z)

    def pair_errors(uv: torch.Tensor, z: torch.Tensor) -> list[float]:
        points = unproject(uv, z, K)
        R = procrustes(points[ia], points[ib])[..., :3, :3]
        e = np.degrees(rotation_distance(R, T_true[..., :3, :3]).numpy())
        return [round(float(np.median(e)), 1), round(float(e.mean()), 1)]

    ratio = torch.from_numpy(mean_focal(preds.K) / mean_focal(K_model)).unsqueeze(-1)
    z_mean, zt_mean = z.mean(-1, keepdim=True), z_t.mean(-1, keepdim=True)
    return {
        "set": render_set.name,
        "pairs": len(pairs),
        "network": pair_errors(uv, z),
        "depth_scaled": pair_errors(uv, torch.from_numpy(raw.z) * ratio),
        "template_uv": pair_errors(uv_t, z),
        "template_z": pair_errors(uv, z_t),
        "template_mean_z": pair_errors(uv, z - z_mean + zt_mean),
        "pixel_error_median": round(float((uv - uv_t).norm(dim=-1).median()), 2),
        "relief_error_median": round(float(((z - z_mean) - (z_t - zt_mean)).abs().median()), 3),
        "distance_error_median": round(float((z_mean - zt_mean).abs().median()), 3),
        "template_relief_range_median": round(float((z_t.amax(-1) - z_t.amin(-1)).median()), 3),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=Path("kpn_core/models/default.safetensors"))
    p.add_argument("--sets", type=Path, nargs="+", required=True, help="render sets in the canonical frame")
    args = p.parse_args()
    for s in args.sets:
        print(json.dumps(error_parts(args.model, s)), flush=True)


if __name__ == "__main__":
    main()
