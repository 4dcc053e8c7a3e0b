"""Calibrating a trained model: its keypoint template and its confidence score.

``kpn calibrate`` runs a trained model over held-out rendered views (the object,
with true poses and orientation flags) and over crops of photographs without the
object, and stores in a copy of the model file:

* the keypoint template (kpn_core.object_pose), when the file has none or when
  asked, from the rendered views' known poses;
* the confidence model (kpn_core.confidence) fitted on both sets, with its AUROC
  (object views vs photo crops) and recommended threshold.

Features are computed exactly as the Detector computes them at inference, through
the same inference function (kpn_core.fast), at the network's input resolution.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .confidence import auroc, calibrate, calibration_error, output_features
from .data import load_view
from .dataset import Dataset, load_dataset
from .fast import compile_for_inference
from .geometry import orientation_flag
from .metrics import spaced_indices
from .model import KeypointNet
from .object_pose import template_from_info, template_from_views, template_to_info
from .photos import load_background, random_crop

log = logging.getLogger(__name__)


def _features(fn, model: KeypointNet, images: torch.Tensor, K: np.ndarray, template) -> dict[str, np.ndarray]:
    """Confidence features (and the flag) of (B, 3, S, S) images through the inference function."""
    res = fn(images)
    feats = output_features(res, K, model.cfg.image_size, template, model.cfg.depth_offset)
    return {**{k: v.numpy() for k, v in feats.items()}, "flag": res["flag"].cpu().numpy()}


def _concat(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def view_features(
    fn, model: KeypointNet, dataset: Dataset, template, K_model: np.ndarray, max_views: int = 512, batch: int = 32
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Features of rendered views and whether each view's O-Net flag was right.

    Returns:
        (features of V views, (V,) bool flag right).
    """
    ids = list(dataset.views)
    ids = [ids[i] for i in spaced_indices(len(ids), max_views)]
    S = model.cfg.image_size
    chunks, right = [], []
    for start in range(0, len(ids), batch):
        views = [load_view(dataset.views[v], S) for v in ids[start : start + batch]]
        images = torch.stack([v["image"] for v in views])
        f = _features(fn, model, images, K_model, template)
        true = orientation_flag(
            torch.stack([v["cam_from_world"] for v in views]).double(), torch.stack([v["K"] for v in views]).double()
        ).numpy()
        right.append(f["flag"].round() == true)
        chunks.append(f)
    return _concat(chunks), np.concatenate(right)


def photo_crops(files: list[Path], size: int, per_photo: int, seed: int = 0) -> torch.Tensor:
    """(M, 3, S, S) random square crops (a third to all of the short side, flipped at random) of photographs."""
    rng = np.random.default_rng(seed)
    crops = []
    for path in files:
        photo = load_background(path, 2 * size)  # short side scaled down to 4 S
        if photo is not None:
            crops += [random_crop(rng, photo, size) for _ in range(per_photo)]
    if not crops:
        raise ValueError("no readable photographs for the negative set")
    return torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float().div_(255.0)


def _both_sets(model, info, dataset, template, negatives, crops_per_photo, max_views, precision, seed):
    """Features of the rendered views (and whether each flag was right) and of the photo crops.

    Returns:
        (view features, (V,) bool flag right, crop features, number of crops).
    """
    from .predict import default_model_intrinsics

    K_model = default_model_intrinsics(model.cfg.image_size, info)
    fn = compile_for_inference(model, "cpu", precision)
    pos, right = view_features(fn, model, dataset, template, K_model, max_views)
    crops = photo_crops(negatives, model.cfg.image_size, crops_per_photo, seed)
    neg = _concat([_features(fn, model, crops[i : i + 32], K_model, template) for i in range(0, len(crops), 32)])
    return pos, right, neg, len(crops)


def _scores(conf, feats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The confidence model's scores of a feature set (its ``flag`` entry is not a feature)."""
    out = conf.scores({k: torch.from_numpy(v) for k, v in feats.items() if k != "flag"})
    return {k: v.numpy() for k, v in out.items()}


@dataclass
class CalibrationResult:
    info: dict[str, Any]  # the model file's info with template and confidence
    report: dict[str, Any]  # figures for the user


def calibrate_model(
    model: KeypointNet,
    info: dict[str, Any],
    data: Dataset | str | os.PathLike,
    negatives: list[Path],
    crops_per_photo: int = 24,
    max_views: int = 512,
    precision: str = "auto",
    retemplate: bool = False,
    seed: int = 0,
    max_false_positive_rate: float | None = None,
) -> CalibrationResult:
    """Template (if missing or ``retemplate``) and confidence model of a trained network.

    Args:
        model: the network; info: its model file's info.
        data: rendered views of the category in the canonical frame (held out from training).
        negatives: photographs without the object.
        max_false_positive_rate: None for the balanced threshold, else the share of photo crops
            allowed at or over it (kpn_core.confidence.budget_threshold).
    Returns:
        the updated info and a report (AUROC, threshold, flag accuracy, sizes).
    """

    dataset = data if isinstance(data, Dataset) else load_dataset(data)
    if not dataset.canonical_frame:
        raise ValueError("calibration needs rendered views in the canonical object frame (true poses and flags)")
    info = dict(info)
    template = None if retemplate else template_from_info(info, model.cfg.num_keypoints)
    if template is None:
        template = template_from_views(model, dataset, max_views=max_views)
        info.update(template_to_info(template))
    pos, right, neg, n_crops = _both_sets(model, info, dataset, template, negatives, crops_per_photo, max_views,
                                          precision, seed)
    conf = calibrate(pos, right, neg, has_onet=model.onet is not None, max_false_positive_rate=max_false_positive_rate)
    conf.calibration.update(data=str(getattr(dataset, "root", data)), negatives=len(negatives))
    info.update(conf.to_info())
    s = _scores(conf, pos)
    report = {
        "views": len(right),
        "photo_crops": n_crops,
        "auroc": conf.calibration["auroc"],
        "threshold": conf.threshold,
        "threshold_rule": conf.calibration["threshold_rule"],
        "flag_accuracy": float(right.mean()),
        "flag_auroc": auroc(s["flag_score"][right], s["flag_score"][~right])
        if 0 < right.sum() < len(right)
        else None,
        "flag_calibration_error": calibration_error(s["flag_score"], right),
        "views_over_threshold": float((s["confidence"] >= conf.threshold).mean()),
        "crops_over_threshold": float((_scores(conf, neg)["confidence"] >= conf.threshold).mean()),
    }
    return CalibrationResult(info, report)


def held_out_check(
    model: KeypointNet,
    info: dict[str, Any],
    data: Dataset | str | os.PathLike,
    negatives: list[Path],
    crops_per_photo: int = 24,
    max_views: int = 512,
    precision: str = "auto",
    seed: int = 1,
) -> dict[str, Any]:
    """How a calibrated model's confidence separates views it was not calibrated on from photos.

    Args:
        model, info: a model file calibrated by :func:`calibrate_model` (template and confidence in ``info``).
        data: other rendered views of the category (canonical frame); negatives: other photographs.
    Returns:
        ``auroc`` (object views vs photo crops, by the confidence), ``flag_auroc`` (right vs wrong
        O-Net flags, by the flag score), ``flag_calibration_error`` (the flag score against the
        share of right flags, kpn_core.confidence.calibration_error), the shares of views and of
        crops at or over the threshold, and the sizes.
    """
    from .confidence import INFO_KEY, ConfidenceModel

    dataset = data if isinstance(data, Dataset) else load_dataset(data)
    template = template_from_info(info, model.cfg.num_keypoints)
    if template is None or INFO_KEY not in info:
        raise ValueError("the model is not calibrated (run kpn calibrate first)")
    conf = ConfidenceModel.from_info(info)
    pos, right, neg, n_crops = _both_sets(model, info, dataset, template, negatives, crops_per_photo, max_views,
                                          precision, seed)
    s_pos, s_neg = _scores(conf, pos), _scores(conf, neg)
    c_pos, c_neg, flag = s_pos["confidence"], s_neg["confidence"], s_pos["flag_score"]
    return {
        "views": len(right),
        "photo_crops": n_crops,
        "auroc": auroc(c_pos, c_neg),
        "flag_accuracy": float(right.mean()),
        "flag_auroc": auroc(flag[right], flag[~right]) if 0 < right.sum() < len(right) else None,
        "flag_calibration_error": calibration_error(flag, right),
        "threshold": conf.threshold,
        "views_over_threshold": float((c_pos >= conf.threshold).mean()),
        "crops_over_threshold": float((c_neg >= conf.threshold).mean()),
    }


__all__ = ["CalibrationResult", "calibrate_model", "held_out_check", "photo_crops", "view_features"]
