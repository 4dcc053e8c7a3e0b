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
of the mean; and, with no template, how far view a's keypoints moved by the true pose are from
view b's (``pair_residual_xy_median`` / ``_z_median``: across and along b's line of sight, each
set centred, object units). With ``--estimators``, what another pose estimator on the same
keypoints could win:

* ``by_true_angle``: the network row's median per bin of the true relative rotation (small turns
  err as much as large ones when the error is each view's own);
* ``spread_weighted``: Procrustes weighted by 1 / keypoint-map spread (and the correlation of
  spread and relief error over all keypoints);
* ``oracle_weighted``: weighted by 1 / (0.05 + each keypoint's true relief error), the best any
  per-keypoint weighting could do;
* ``composed`` and ``composed_average``: ``R_b R_a^T`` from the two views' template object poses,
  and its chordal mean with the network row's rotation;
* ``two_view_refined``: a two-view adjustment (SciPy least squares over the pose and a's 3D
  keypoints) of pixel residuals in both views (sigma 2 px) and depth residuals (sigma 0.1):
  pixels trusted as correspondences, depths as priors.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from kpn_core.checkpoint import SHIPPED_MODEL, load_model
from kpn_core.dataset import load_dataset
from kpn_core.eval import at_view_focal, predict_views
from kpn_core.fast import compile_for_inference
from kpn_core.geometry import (
    mean_focal,
    procrustes,
    project,
    relative_pose,
    rotation_angle,
    rotation_distance,
    transform_points,
    unproject,
)
from kpn_core.object_pose import template_from_info
from kpn_core.predict import default_model_intrinsics


def by_true_angle(errors: np.ndarray, true_deg: np.ndarray) -> dict[str, float]:
    """Median error (degrees) per bin of the true rotation angle, "lo-hi": median."""
    bins = [0, 30, 60, 90, 120, 181]
    return {
        f"{lo}-{min(hi, 180)}": round(float(np.median(errors[(true_deg >= lo) & (true_deg < hi)])), 1)
        for lo, hi in zip(bins[:-1], bins[1:], strict=True)
        if ((true_deg >= lo) & (true_deg < hi)).any()
    }


def chordal_mean(Rs: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """(P, 3, 3) rotation nearest (Frobenius) to the weighted sum of (P, 3, 3) rotations."""
    U, _, Vt = np.linalg.svd(sum(w * R for R, w in zip(Rs, weights, strict=True)))
    D = np.ones(U.shape[:-1])
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ (D[..., None] * Vt)


def two_view_refined(uv_a, z_a, K_a, uv_b, z_b, K_b, T0, sigma_px: float = 2.0, sigma_z: float = 0.1) -> np.ndarray:
    """(3, 3) rotation b <- a after adjusting the pose and a's (N, 3) keypoints to both views.

    Residuals: reprojection in a and b over ``sigma_px`` (2N each), depth in a and b over
    ``sigma_z`` (N each); start: the Procrustes pose ``T0`` (4, 4) and a's lifted keypoints.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    n = len(z_a)

    def residuals(x):
        R, t, Xa = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6], x[6:].reshape(n, 3)
        Xb = Xa @ R.T + t
        return np.concatenate(
            [
                ((project(Xa, K_a) - uv_a) / sigma_px).ravel(),
                (Xa[:, 2] - z_a) / sigma_z,
                ((project(Xb, K_b) - uv_b) / sigma_px).ravel(),
                (Xb[:, 2] - z_b) / sigma_z,
            ]
        )

    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3], unproject(uv_a, z_a, K_a).ravel()])
    return Rotation.from_rotvec(least_squares(residuals, x0, method="lm").x[:3]).as_matrix()


def estimator_rows(preds, P: torch.Tensor, template: torch.Tensor, ia, ib, T_true, z_t) -> dict:
    """The ``--estimators`` rows of the module docstring, as [median, mean] degrees (P: the (V, N, 3)
    camera-frame keypoints of ``preds``)."""
    R_true = T_true[..., :3, :3]

    def score(R) -> list[float]:
        e = np.degrees(rotation_distance(torch.as_tensor(np.ascontiguousarray(R)), R_true).numpy())
        return [round(float(np.median(e)), 1), round(float(e.mean()), 1)]

    def weighted(w: np.ndarray) -> np.ndarray:
        w = torch.from_numpy(w)
        return procrustes(P[ia], P[ib], w[ia] * w[ib])[..., :3, :3].numpy()

    T_direct = procrustes(P[ia], P[ib]).numpy()
    R_direct = T_direct[:, :3, :3]
    e_direct = np.degrees(rotation_distance(torch.from_numpy(R_direct), R_true).numpy())
    z = preds.z
    relief_error = np.abs((z - z.mean(-1, keepdims=True)) - (z_t - z_t.mean(-1, keepdims=True)))
    R_obj = procrustes(template.expand(len(P), -1, -1), P)[..., :3, :3].numpy()  # cam <- object
    R_composed = R_obj[ib] @ np.transpose(R_obj[ia], (0, 2, 1))
    refined = [
        two_view_refined(preds.uv[a], z[a], preds.K[a], preds.uv[b], z[b], preds.K[b], T)
        for a, b, T in zip(ia, ib, T_direct, strict=True)
    ]
    spread_corr = np.corrcoef(preds.spread.ravel(), relief_error.ravel())[0, 1]
    return {
        "by_true_angle": by_true_angle(e_direct, np.degrees(rotation_angle(R_true).numpy())),
        "spread_weighted": score(weighted(1.0 / preds.spread)),
        "spread_relief_error_correlation": round(float(spread_corr), 3),
        "oracle_weighted": score(weighted(1.0 / (0.05 + relief_error))),
        "composed": score(R_composed),
        "composed_average": score(chordal_mean([R_direct, R_composed], [0.5, 0.5])),
        "two_view_refined": score(np.stack(refined)),
    }


def error_parts(model_path: Path, render_set: Path, estimators: bool = False) -> dict:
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
    points = unproject(uv, z, K)
    residual = transform_points(T_true, points[ia]) - points[ib]  # the true pose applied
    residual = residual - residual.mean(-2, keepdim=True)
    z_mean, zt_mean = z.mean(-1, keepdim=True), z_t.mean(-1, keepdim=True)
    out = {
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
        "pair_residual_xy_median": round(float(residual[..., :2].norm(dim=-1).median()), 3),
        "pair_residual_z_median": round(float(residual[..., 2].abs().median()), 3),
    }
    if estimators:
        out.update(estimator_rows(preds, points, template.double(), ia, ib, T_true, z_t.numpy()))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=SHIPPED_MODEL)
    p.add_argument("--sets", type=Path, nargs="+", required=True, help="render sets in the canonical frame")
    p.add_argument("--estimators", action="store_true", help="also the rows of other pose estimators (slower)")
    args = p.parse_args()
    for s in args.sets:
        print(json.dumps(error_parts(args.model, s, args.estimators)), flush=True)


if __name__ == "__main__":
    main()
