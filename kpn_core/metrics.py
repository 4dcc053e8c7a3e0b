"""Rotation and keypoint metrics on arrays: the numbers of ``kpn eval`` and of training's validation.

For a pair of views (a, b) the rotation error is the geodesic angle between the
Procrustes rotation of the two 3D keypoint sets and the true relative rotation of
``T_b_a``; 3D-SE is defined in kpn_core.eval. Training's validation
(:func:`rotation_errors_deg`) and ``kpn eval`` summarise errors with the same function.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from .data import PairDataset, to_device
from .geometry import invert_rigid, procrustes, rotation_distance, transform_points, unproject
from .model import KeypointNet, flag_from_onet_uv, forward_pair

ACCURACY_THRESHOLDS_DEG = (5.0, 15.0, 30.0)
AUC_THRESHOLDS_DEG = (5.0, 10.0, 30.0)
OUTLIER_DEG = 90.0  # the paper's cut for 3D-SE: larger errors are orientation failures


def pair_rotation_errors_deg(points_a: np.ndarray, points_b: np.ndarray, T_b_a: np.ndarray) -> np.ndarray:
    """Angle between the Procrustes rotation of each keypoint pair and the true one.

    Args:
        points_a, points_b: (P, N, 3) camera-frame keypoints of views a and b.
        T_b_a: (P, 4, 4) true transforms from camera a to camera b.
    Returns:
        (P,) degrees in [0, 180].
    """
    T_hat = procrustes(np.asarray(points_a), np.asarray(points_b))
    return np.degrees(rotation_distance(T_hat[..., :3, :3], np.asarray(T_b_a)[..., :3, :3]))


def rotation_error_summary(errors_deg: np.ndarray) -> dict[str, float]:
    """Statistics of rotation errors (degrees).

    ``acc_T``: fraction of pairs with error < T. ``auc_T``: area under the accuracy
    curve from 0 to T, normalised to [0, 1]; exactly ``mean(max(0, 1 - e / T))``.
    ``over_90``: fraction of orientation failures (error >= 90).
    """
    e = np.asarray(errors_deg, dtype=np.float64)
    if e.size == 0:
        raise ValueError("no rotation errors to summarise (no pairs evaluated)")
    out = {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p25": float(np.percentile(e, 25)),
        "p75": float(np.percentile(e, 75)),
        "p90": float(np.percentile(e, 90)),
        "max": float(e.max()),
    }
    out.update({f"acc_{t:g}": float((e < t).mean()) for t in ACCURACY_THRESHOLDS_DEG})
    out.update({f"auc_{t:g}": float(np.clip(1.0 - e / t, 0.0, 1.0).mean()) for t in AUC_THRESHOLDS_DEG})
    out["over_90"] = float((e >= OUTLIER_DEG).mean())
    return out


def object_frame_points(points_cam: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """Map camera-frame keypoints to the object (world) frame.

    Args:
        points_cam: (V, N, 3).
        cam_from_world: (V, 4, 4).
    Returns:
        (V, N, 3).
    """
    return transform_points(invert_rigid(np.asarray(cam_from_world)), np.asarray(points_cam))


def keypoint_spread_3d(points_obj: np.ndarray, objects: Sequence[str]) -> dict[str, Any]:
    """3D-SE: spread of each keypoint's object-frame position over the views of an object.

    See the module docstring for the definition.

    Args:
        points_obj: (V, N, 3) object-frame keypoints of the kept views.
        objects: V object ids.
    Returns:
        ``3d_se`` (float, None when no object has two views), ``per_keypoint`` (N,)
        list of the mean spread per keypoint index, ``objects`` and ``views`` counted.
    """
    pts = np.asarray(points_obj, dtype=np.float64)
    labels = np.asarray(list(objects))
    spreads, views = [], 0
    for o in dict.fromkeys(labels.tolist()):
        x = pts[labels == o]  # (n, N, 3)
        if len(x) < 2:
            continue
        views += len(x)
        d2 = ((x - x.mean(axis=0)) ** 2).sum(axis=-1).sum(axis=0)  # (N,)
        spreads.append(np.sqrt(d2 / (len(x) - 1)))
    if not spreads:
        return {"3d_se": None, "per_keypoint": None, "objects": 0, "views": 0}
    s = np.stack(spreads)  # (objects, N)
    return {"3d_se": float(s.mean()), "per_keypoint": s.mean(axis=0).tolist(), "objects": len(s), "views": views}


def nearest_keypoint_distances(points: np.ndarray) -> np.ndarray:
    """Each keypoint's distance to the nearest other keypoint of the same set.

    The separation loss ``max(0, delta - d^2)`` pushes these to at least ``sqrt(delta)``.

    Args:
        points: (..., N, 3), N >= 2.
    Returns:
        (..., N) distances, in the points' units.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-2] < 2:
        raise ValueError(f"nearest keypoint distances need at least 2 keypoints, got {p.shape[-2]}")
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    d[..., np.arange(p.shape[-2]), np.arange(p.shape[-2])] = np.inf
    return d.min(axis=-1)


def spaced_indices(n: int, count: int | None) -> list[int]:
    """All of ``range(n)``, or ``count`` of them evenly spaced (first and last included)."""
    if count is None or count >= n:
        return list(range(n))
    return torch.linspace(0, n - 1, count).round().long().tolist()


@torch.no_grad()
def rotation_errors_deg(
    model: KeypointNet, data: PairDataset, device: torch.device, max_pairs: int | None = None, batch_size: int = 16
) -> Tensor:
    """Relative-rotation error of the predicted keypoints on pairs of a dataset.

    The network runs in eval mode as at inference: the flag comes from its O-Net
    (constant without one). Each pair's rotation is the Procrustes fit of the two
    3D keypoint sets, without pose noise; the error is its geodesic distance to the
    true relative rotation.

    Args:
        model: the network (unwrapped, not DDP).
        data: pairs to evaluate; ``max_pairs`` evenly spaced ones when given.
    Returns:
        (P,) errors in degrees, float64 (:func:`pair_rotation_errors_deg` of the pairs).
    """
    was_training = model.training
    model.eval()
    idx = spaced_indices(len(data), max_pairs)
    points_a, points_b, T_b_a = [], [], []
    loader = DataLoader(torch.utils.data.Subset(data, idx), batch_size=batch_size, shuffle=False)
    for batch in loader:
        batch = to_device(batch, device, channels_last=False)
        out_a, out_b = forward_pair(model, batch, true_flag=False)
        points_a.append(unproject(out_a["uv"], out_a["z"], batch["K_a"]).double().cpu().numpy())
        points_b.append(unproject(out_b["uv"], out_b["z"], batch["K_b"]).double().cpu().numpy())
        T_b_a.append(batch["T_b_a"].double().cpu().numpy())
    model.train(was_training)
    return pair_rotation_errors_deg(*(np.concatenate(x) for x in (points_a, points_b, T_b_a)))


def flag_accuracy(onet_uv: Tensor, flag: Tensor) -> Tensor:
    """Share of views whose O-Net flag (front right of back) equals the true ``flag``.

    Args:
        onet_uv: (B, 2, 2) predicted front/back pixel positions; flag: (B,) 0/1.
    Returns:
        () float in [0, 1].
    """
    return (flag_from_onet_uv(onet_uv) == flag).float().mean()


@torch.no_grad()
def onet_flag_accuracy(
    model: KeypointNet, data: PairDataset, device: torch.device, max_pairs: int | None = None, batch_size: int = 16
) -> float | None:
    """Share of the views of (evenly spaced) pairs whose O-Net flag is right.

    None without an O-Net or without true flags (data not in a canonical frame).
    """
    if model.onet is None or not data.canonical:
        return None
    was_training = model.training
    model.eval()
    idx = spaced_indices(len(data), max_pairs)
    right = total = 0
    for batch in DataLoader(torch.utils.data.Subset(data, idx), batch_size=batch_size, shuffle=False):
        batch = to_device(batch, device, channels_last=False)
        for tag in ("a", "b"):
            uv = model.onet(batch[f"image_{tag}"])["uv"]
            right += float(flag_accuracy(uv, batch[f"flag_{tag}"])) * uv.shape[0]
            total += uv.shape[0]
    model.train(was_training)
    return right / total


def summarize_errors(errors_deg: np.ndarray) -> dict[str, float]:
    """Training's validation figures: ``pairs``, ``mean_deg`` and ``median_deg`` of :func:`rotation_error_summary`."""
    s = rotation_error_summary(errors_deg)
    return {"pairs": int(np.size(errors_deg)), "mean_deg": s["mean"], "median_deg": s["median"]}


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The tight box ``(x0, y0, w, h)`` around a mask's True pixels (pixel ``x0`` to ``x0 + w - 1``).

    Raises:
        ValueError: for an empty mask.
    """
    rows, cols = np.flatnonzero(np.any(mask, axis=1)), np.flatnonzero(np.any(mask, axis=0))
    if rows.size == 0:
        raise ValueError("mask_box: the mask is empty")
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


KEYPOINT_COVERAGE = ("in_box", "extent_u", "extent_v")  # keypoint_coverage's figures without a mask


def keypoint_coverage(uv: np.ndarray, box: Sequence[float], mask: np.ndarray | None = None) -> dict[str, float]:
    """How one image's keypoints sit on its object: on it, and spread over it.

    The box is the object's tight box, ``(x0, y0, w, h)`` in the pixel-centre convention
    of ``uv``: it covers pixels ``x0 .. x0 + w - 1``, so the area ``x0 - 0.5 .. x0 + w - 0.5``.

    Args:
        uv: (N, 2) keypoint pixels.
        box: the object's box.
        mask: optional (H, W) bool silhouette in the same pixels.
    Returns:
        ``in_box``: share of the keypoints inside the box; ``extent_u`` and ``extent_v``: the
        keypoints' range in u and v over the box's width and height (1: from one end of the
        object to the other); with ``mask``, ``in_mask``: share on a silhouette pixel (the one
        each keypoint falls in; outside the image counts as off).
    """
    uv = np.asarray(uv, np.float64)
    x0, y0, w, h = (float(b) for b in box)
    lo, hi = np.array([x0 - 0.5, y0 - 0.5]), np.array([x0 + w - 0.5, y0 + h - 0.5])
    out = {
        "in_box": float(np.all((uv >= lo) & (uv <= hi), axis=1).mean()),
        "extent_u": float(np.ptp(uv[:, 0]) / w),
        "extent_v": float(np.ptp(uv[:, 1]) / h),
    }
    if mask is not None:
        px = np.floor(uv + 0.5).astype(int)  # pixel k covers k - 0.5 <= x < k + 0.5
        H, W = mask.shape
        ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
        on = np.zeros(len(uv), bool)
        on[ok] = mask[px[ok, 1], px[ok, 0]]
        out["in_mask"] = float(on.mean())
    return out
