"""Evaluation as in the paper (Sec. 6, Table 1, Figure 2): pose from keypoints, 3D-SE.

For every test pair (a, b) the keypoints of both views are predicted with the
inference function (the O-Net's flag, no pose noise), their depths moved to each
view's lens (:func:`at_view_focal`, as the ``Detector`` does), lifted to 3D with each
view's intrinsics, and aligned by Procrustes; the error is the geodesic angle
between the estimated rotation and the true one of ``T_b_a``.

**3D-SE** (paper Sec. 6, "Keypoint location consistency"). Each view's 3D keypoints
are mapped to the object frame with the view's known ``cam_from_world``. For object
o and keypoint i, with the object-frame positions ``x_v`` over the object's kept views
v = 1..n (n >= 2) and their mean ``m``::

    s_oi = sqrt( sum_v ||x_v - m||^2 / (n - 1) )      (3D sample standard deviation)
    3D-SE = mean over objects o and keypoints i of s_oi

in object units (the canonical object's longest side is 2). A view is kept when it
belongs to at least one evaluated pair whose rotation error is below 90 degrees (the
paper drops orientation failures this way); objects with fewer than two kept views
do not count. The paper calls this a "standard error"; its figures (about 0.2 for a
car of length 2) are a spread of locations, not a standard error of a mean, which is
what is computed here. Degenerate keypoints score well on it (all keypoints at
the image centre map to nearly one object point), so it means something only next
to a low rotation error.

Every step is a small function on arrays, so the same metric path scores any source
of keypoints: :func:`landmark_predictions` feeds the ground-truth landmarks through it
(rotation error and 3D-SE near 0), which is how the metric code is tested.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset
from tqdm import tqdm

from .config import to_dict
from .data import load_view
from .dataset import Dataset, load_dataset
from .fast import InferenceFn, compile_for_inference
from .geometry import (
    depth_at_focal,
    mean_focal,
    orientation_flag,
    project,
    relative_pose,
    rotation_distance,
    scale_intrinsics,
    transform_points,
    unproject,
)
from .metrics import (
    OUTLIER_DEG,
    keypoint_spread_3d,
    object_frame_points,
    pair_rotation_errors_deg,
    rotation_error_summary,
)
from .model import KeypointNet

log = logging.getLogger(__name__)


@dataclass
class ViewPredictions:
    """Keypoints of a list of views, in the pixels of the images the network saw.

    Attributes:
        view_ids: V view ids.
        uv: (V, N, 2) float64 pixels.
        z: (V, N) float64 camera depth.
        flag: (V,) int orientation flags given to the keypoint network.
        K: (V, 3, 3) float64 intrinsics of those images.
        spread: (V, N) keypoint-map spreads in pixels, or None (ground-truth "keypoints").
        onet_uv: (V, 2, 2) O-Net front/back pixels, or None.
    """

    view_ids: list[str]
    uv: np.ndarray
    z: np.ndarray
    flag: np.ndarray
    K: np.ndarray
    spread: np.ndarray | None = None
    onet_uv: np.ndarray | None = None

    def points_cam(self) -> np.ndarray:
        """(V, N, 3) camera-frame keypoints."""
        return unproject(self.uv, self.z, self.K)

    def index(self) -> dict[str, int]:
        return {v: i for i, v in enumerate(self.view_ids)}


def view_intrinsics(dataset: Dataset, view_id: str, size: int | None) -> np.ndarray:
    """Intrinsics of a view after load_view's resize to size x size (without reading the image)."""
    view = dataset.views[view_id]
    h, w = dataset.image_size
    if size is None or (h, w) == (size, size):
        return view.K
    return scale_intrinsics(view.K, size / w, size / h)


def median_intrinsics(dataset: Dataset, size: int | None) -> np.ndarray:
    """(3, 3) float64 intrinsics of a dataset's views at the network's S x S input, the median over views.

    The lens a model trained on ``dataset`` judges distance under: training takes the network's
    depths in each view's own camera (recorded as a model file's ``intrinsics``, read by
    :func:`kpn_core.predict.default_model_intrinsics`).
    """
    return np.median(np.stack([view_intrinsics(dataset, v, size) for v in dataset.views]), axis=0)


class _Views(TorchDataset):
    """Views of a dataset as network inputs: (3, S, S) image and (3, 3) K per item."""

    def __init__(self, dataset: Dataset, view_ids: Sequence[str], size: int | None):
        self.dataset, self.view_ids, self.size = dataset, list(view_ids), size

    def __len__(self) -> int:
        return len(self.view_ids)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        v = load_view(self.dataset.views[self.view_ids[i]], self.size)
        return v["image"], v["K"].double()


def predict_views(
    fn: InferenceFn,
    dataset: Dataset,
    view_ids: Sequence[str],
    size: int,
    batch_size: int = 32,
    progress: bool = True,
    workers: int = 0,
) -> ViewPredictions:
    """Run the inference function over views, ``batch_size`` at a time.

    Images are loaded with :func:`kpn_core.data.load_view` at ``size`` (as in
    training), by ``workers`` background processes when > 0.
    """
    uv, z, flag, K, spread, onet_uv = [], [], [], [], [], []
    loader = DataLoader(_Views(dataset, view_ids, size), batch_size=batch_size, shuffle=False, num_workers=workers)
    with tqdm(total=len(loader.dataset), desc="eval", unit="view", disable=not progress, leave=False) as bar:
        for images, Ks in loader:
            out = fn(images)
            uv.append(out["uv"].detach().cpu().double().numpy())
            z.append(out["z"].detach().cpu().double().numpy())
            flag.append(out["flag"].detach().cpu().numpy().round().astype(int))
            K.append(Ks.numpy())
            if "spread" in out:
                spread.append(out["spread"].detach().cpu().double().numpy())
            if "onet_uv" in out:
                onet_uv.append(out["onet_uv"].detach().cpu().double().numpy())
            bar.update(len(images))
    arrays = (np.concatenate(x) for x in (uv, z, flag, K))
    extra = (np.concatenate(x) if x else None for x in (spread, onet_uv))
    return ViewPredictions(list(view_ids), *arrays, *extra)


def at_view_focal(preds: ViewPredictions, K_model: np.ndarray) -> ViewPredictions:
    """The predictions with each view's depths moved to its own lens.

    The network judges distance under the focal length it was trained with (``K_model``,
    at the network's input size); a view whose lens differs (``preds.K``, at the same
    size) shows the object at ``f / f_train`` times that distance, with the same relief
    (:func:`kpn_core.geometry.depth_at_focal`, as the ``Detector`` does). Views at the
    training lens are unchanged.
    """
    ratio = mean_focal(preds.K) / mean_focal(np.asarray(K_model, dtype=np.float64))
    return dataclasses.replace(preds, z=depth_at_focal(preds.z, ratio))


def landmark_predictions(dataset: Dataset, view_ids: Sequence[str], size: int | None = None) -> ViewPredictions:
    """Ground-truth "keypoints": each view's landmarks projected with its camera.

    The oracle for the metric path (errors near zero) and an upper bound for a model.
    Flags are the true orientation flags.

    Raises:
        ValueError: if a view has no landmarks.
    """
    uv, z, flag, K = [], [], [], []
    for vid in view_ids:
        view = dataset.views[vid]
        if view.landmarks is None:
            raise ValueError(f"view {vid!r} of {dataset.root} has no landmarks")
        Kv, T = view_intrinsics(dataset, vid, size), view.cam_from_world
        pts = transform_points(T, view.landmarks)
        uv.append(project(pts, Kv))
        z.append(pts[:, 2])
        flag.append(int(orientation_flag(T, Kv)))
        K.append(Kv)
    return ViewPredictions(list(view_ids), np.stack(uv), np.stack(z), np.array(flag), np.stack(K))


@dataclass
class EvalResult:
    """What :func:`evaluate` measured.

    Attributes:
        metrics: the metrics.json dict.
        pairs: P (a, b) view ids evaluated.
        errors_deg: (P,) rotation errors.
        predictions: keypoints of every view of those pairs.
        true_flags: (V,) true orientation flags, or None when the dataset's world
            frame is not the canonical object frame.
        dataset: the dataset (for pictures).
        size: image size the network saw (None: stored size).
    """

    metrics: dict[str, Any]
    pairs: list[tuple[str, str]]
    errors_deg: np.ndarray
    predictions: ViewPredictions
    true_flags: np.ndarray | None
    dataset: Dataset
    size: int | None = None


def _as_dataset(data: Dataset | str | os.PathLike) -> Dataset:
    return data if isinstance(data, Dataset) else load_dataset(data)


def _pairs_of(dataset: Dataset, max_pairs: int | None) -> list[tuple[str, str]]:
    pairs = list(dataset.pairs)
    if not pairs:
        raise ValueError(f"{dataset.root}: the dataset has no pairs to evaluate")
    return pairs if max_pairs is None else pairs[: int(max_pairs)]


def evaluate_predictions(
    dataset: Dataset,
    preds: ViewPredictions,
    pairs: Sequence[tuple[str, str]] | None = None,
    has_onet: bool = True,
    size: int | None = None,
) -> EvalResult:
    """Score view keypoints on a dataset's pairs: rotation errors, orientation, 3D-SE.

    Args:
        dataset: the test set.
        preds: keypoints of (at least) every view of ``pairs``.
        pairs: (a, b) view ids; default all of the dataset's.
        has_onet: whether the flags came from an orientation network (else no
            orientation accuracy is reported).
        size: the image size the predictions were made at (for the pictures).
    """
    pairs = list(dataset.pairs if pairs is None else pairs)
    if not pairs:
        raise ValueError(f"{dataset.root}: no pairs to evaluate")
    idx = preds.index()
    missing = [v for p in pairs for v in p if v not in idx]
    if missing:
        raise ValueError(f"no keypoints given for view {missing[0]!r} (and {len(missing) - 1} more) of the pairs")
    ia = np.array([idx[a] for a, _ in pairs])
    ib = np.array([idx[b] for _, b in pairs])
    pts = preds.points_cam()  # (V, N, 3)
    cfw = np.stack([dataset.views[v].cam_from_world for v in preds.view_ids])  # (V, 4, 4)
    T_b_a = relative_pose(cfw[ia], cfw[ib])
    errors = pair_rotation_errors_deg(pts[ia], pts[ib], T_b_a)

    kept = np.zeros(len(preds.view_ids), bool)
    good = errors < OUTLIER_DEG
    kept[ia[good]] = True
    kept[ib[good]] = True
    objects = [dataset.views[v].object for v in preds.view_ids]
    kept_objects = [o for o, k in zip(objects, kept, strict=True) if k]
    spread = keypoint_spread_3d(object_frame_points(pts[kept], cfw[kept]), kept_objects)

    canonical = dataset.canonical_frame
    true_flags = None
    if canonical:
        true_flags = np.array([int(orientation_flag(cfw[i], preds.K[i])) for i in range(len(cfw))])
    orient = float((preds.flag == true_flags).mean()) if canonical and has_onet else None
    flags_right = None
    if orient is not None:  # the pairs whose two flags are right: what the keypoints do when the O-Net does not flip
        right = (preds.flag[ia] == true_flags[ia]) & (preds.flag[ib] == true_flags[ib])
        flags_right = {"share": float(right.mean()), **(rotation_error_summary(errors[right]) if right.any() else {})}

    metrics: dict[str, Any] = {
        "pairs": len(pairs),
        "views": len(preds.view_ids),
        "objects": len(set(objects)),
        "keypoints": int(preds.uv.shape[1]),
        "rotation_error_deg": rotation_error_summary(errors),
        "orientation_accuracy": orient,
        "rotation_error_deg_flags_right": flags_right,
        "3d_se": spread["3d_se"],
        "3d_se_detail": {
            "per_keypoint": spread["per_keypoint"],
            "objects": spread["objects"],
            "views": spread["views"],
            "definition": "mean over objects and keypoints of sqrt(sum_v ||x_v - mean||^2 / (n - 1)), object-frame "
            "keypoints of the views in a pair with rotation error < 90 deg; object units (longest side 2)",
        },
        "data": {"root": str(dataset.root), "source": dataset.meta["source"], "category": dataset.meta.get("category")},
    }
    return EvalResult(metrics, pairs, errors, preds, true_flags, dataset, size)


def trust_metrics(
    model: KeypointNet,
    info: dict[str, Any],
    dataset: Dataset,
    preds: ViewPredictions,
    pairs: Sequence[tuple[str, str]],
    errors_deg: np.ndarray,
) -> dict[str, Any]:
    """Object-pose error (one view against its true pose) and what the confidence says.

    * ``object_pose_error_deg``: rotation error of each view's ``cam_from_object``
      (the model's keypoint template aligned to its keypoints, kpn_core.object_pose)
      against the view's true ``cam_from_world``; only with a template and data in the
      canonical frame.
    * ``confidence``: per pair the lower of its two views' confidences; its Spearman
      correlation with the pair's rotation error (negative: confident pairs err
      less), the share of pairs at or over the model's threshold and their median
      error. ``calibrated`` says whether the model file holds a fitted calibration.
    """
    from scipy.stats import spearmanr

    from .confidence import ConfidenceModel, output_features
    from .object_pose import object_pose, template_from_info
    from .predict import default_model_intrinsics

    out: dict[str, Any] = {}
    template = template_from_info(info, model.cfg.num_keypoints)
    idx = preds.index()
    if template is not None and dataset.canonical_frame:
        T, _ = object_pose(torch.from_numpy(preds.points_cam()), template)
        cfw = torch.from_numpy(np.stack([dataset.views[v].cam_from_world for v in preds.view_ids]))
        err = np.degrees(rotation_distance(T[:, :3, :3], cfw[:, :3, :3].double()).numpy())
        out["object_pose_error_deg"] = rotation_error_summary(err)
    if preds.spread is not None:
        conf_model = ConfidenceModel.from_info(info)
        arrays = {"uv": preds.uv, "z": preds.z, "spread": preds.spread, "onet_uv": preds.onet_uv}
        outputs = {k: torch.from_numpy(v) for k, v in arrays.items() if v is not None}
        K_model = default_model_intrinsics(model.cfg.image_size, info)
        feats = output_features(outputs, K_model, model.cfg.image_size, template, model.cfg.depth_offset)
        conf = conf_model.scores(feats)["confidence"].numpy()
        pair_conf = np.minimum(conf[[idx[a] for a, _ in pairs]], conf[[idx[b] for _, b in pairs]])
        confident = pair_conf >= conf_model.threshold
        rho = spearmanr(pair_conf, errors_deg).statistic if len(pairs) > 2 and np.ptp(pair_conf) > 0 else None
        out["confidence"] = {
            "calibrated": bool(conf_model.calibration.get("fitted", False)),
            "threshold": float(conf_model.threshold),
            "view_mean": float(conf.mean()),
            "spearman_vs_pair_error": None if rho is None or not np.isfinite(rho) else float(rho),
            "pairs_confident": float(confident.mean()),
            "median_error_confident_deg": float(np.median(errors_deg[confident])) if confident.any() else None,
        }
    return out


def evaluate(
    model: KeypointNet,
    data: Dataset | str | os.PathLike,
    device: str | torch.device = "cpu",
    batch_size: int = 32,
    precision: str = "fp32",
    info: dict | None = None,
    max_pairs: int | None = None,
    progress: bool = True,
    workers: int = 2,
    onet_mirror: bool = False,
) -> EvalResult:
    """Evaluate a model on a dataset's pairs, as ``kpn eval`` does.

    Uses :func:`kpn_core.fast.compile_for_inference` (the path of ``kpn predict``),
    so the flag comes from the O-Net and there is no pose noise. Each view is
    predicted once even when it is in several pairs.

    Args:
        model: the network.
        data: a dataset directory or a loaded Dataset (pairs.jsonl defines the pairs).
        info: checkpoint facts to record under ``metrics["model"]``.
        max_pairs: evaluate only the first pairs (quick looks).
        workers: image-loading processes (0: load in this process).
        onet_mirror: the flag from mirror-averaged O-Net points (as ``Detector(onet_mirror=True)``).
    Returns:
        an :class:`EvalResult`; ``result.metrics`` is the metrics.json dict.
    """
    dataset = _as_dataset(data)
    pairs = _pairs_of(dataset, max_pairs)
    view_ids = list(dict.fromkeys(v for p in pairs for v in p))
    size = int(model.cfg.image_size)
    fn = compile_for_inference(model, device, precision, onet_mirror=onet_mirror)
    log.info("evaluating %d pairs (%d views) of %s on %s", len(pairs), len(view_ids), dataset.root, device)
    start = time.perf_counter()
    preds = predict_views(fn, dataset, view_ids, size, batch_size, progress, workers)
    seconds = time.perf_counter() - start
    from .predict import default_model_intrinsics

    preds = at_view_focal(preds, default_model_intrinsics(size, info or {}))
    result = evaluate_predictions(dataset, preds, pairs, has_onet=model.onet is not None, size=size)
    result.metrics.update(trust_metrics(model, info or {}, dataset, preds, pairs, result.errors_deg))
    result.metrics["model"] = {"config": to_dict(model.cfg), "info": info or {}}
    result.metrics["inference"] = {
        "device": str(device),
        "precision": precision,
        "onet_mirror": onet_mirror,
        "batch_size": batch_size,
        "seconds": seconds,  # image loading included
        "views_per_s": len(view_ids) / seconds if seconds > 0 else None,
    }
    return result
