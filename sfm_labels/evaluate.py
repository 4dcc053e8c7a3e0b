"""Accuracy of relative poses against ground truth (the standard SfM pose metrics).

For every pair of ground-truth views (a, b) the estimated and true relative poses
``T_b_a = cam_from_world_b @ inv(cam_from_world_a)`` (kpn_core.geometry.relative_pose,
the training code's definition) are compared by

* rotation error: the angle of ``R_est^T R_gt`` (kpn_core.geometry.rotation_distance),
* translation direction error: the angle between the unit translation vectors
  (scale-free, so independent of the similarity SfM cannot recover),

with a pair whose view is missing from the estimate counted as 180 degrees in both.
"""
from __future__ import annotations

from itertools import combinations

import numpy as np
import torch

from kpn_core.geometry import relative_pose, rotation_distance


def relative_pose_errors(
    estimate: dict[str, np.ndarray], truth: dict[str, np.ndarray], pairs: list[tuple[str, str]] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation-direction errors in degrees per pair.

    Args:
        estimate, truth: view key -> (4, 4) cam_from_world (any similarity-related frames).
        pairs: pairs of keys of ``truth``; default every pair.
    Returns:
        (rotation_deg (M,), translation_deg (M,)); 180 where a view is not in ``estimate``.
    """
    pairs = list(combinations(sorted(truth), 2)) if pairs is None else pairs
    rot = np.full(len(pairs), 180.0)
    trans = np.full(len(pairs), 180.0)
    found = [i for i, (a, b) in enumerate(pairs) if a in estimate and b in estimate]
    if not found:
        return rot, trans

    def rel(poses):
        A = torch.from_numpy(np.stack([poses[pairs[i][0]] for i in found])).double()
        B = torch.from_numpy(np.stack([poses[pairs[i][1]] for i in found])).double()
        return relative_pose(A, B)

    Te, Tg = rel(estimate), rel(truth)
    rot[found] = torch.rad2deg(rotation_distance(Te[:, :3, :3], Tg[:, :3, :3])).numpy()
    te, tg = Te[:, :3, 3], Tg[:, :3, 3]
    cos = (te * tg).sum(-1) / (te.norm(dim=-1) * tg.norm(dim=-1)).clamp(min=1e-12)
    trans[found] = torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0))).numpy()
    return rot, trans


def pose_auc(errors_deg: np.ndarray, threshold_deg: float) -> float:
    """Area under the recall-vs-error curve up to ``threshold_deg``, normalized to [0, 1].

    The curve is the empirical CDF of the errors (recall at error e), integrated
    with the trapezoid rule from 0 to the threshold, as in SuperGlue and the
    Image Matching Challenge. 1 means every error is 0.
    """
    e = np.sort(np.asarray(errors_deg, dtype=np.float64))
    if len(e) == 0:
        return 0.0
    recall = np.arange(1, len(e) + 1) / len(e)
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    last = np.searchsorted(e, threshold_deg)
    x = np.concatenate([e[:last], [threshold_deg]])
    y = np.concatenate([recall[:last], [recall[last - 1]]])
    return float(np.trapezoid(y, x) / threshold_deg)


def summarize(rot_deg: np.ndarray, trans_deg: np.ndarray) -> dict:
    """The figures the tests and the benchmark report."""
    return {
        "pairs": int(len(rot_deg)),
        "rotation_median_deg": float(np.median(rot_deg)),
        "rotation_max_deg": float(np.max(rot_deg)),
        "rotation_auc5": pose_auc(rot_deg, 5.0),
        "translation_median_deg": float(np.median(trans_deg)),
        "translation_auc5": pose_auc(trans_deg, 5.0),
        "missing_pairs": int(np.sum(rot_deg >= 180.0)),
    }


def evaluate_dataset(root, truth_poses: dict[str, np.ndarray]) -> dict:
    """:func:`summarize` of a written sfm dataset against true poses keyed by source image.

    Args:
        root: dataset directory (``kpn_core.dataset.load_dataset``).
        truth_poses: input file name (a view's ``source_image``) -> (4, 4) cam_from_world.
    """
    from kpn_core.dataset import load_dataset

    ds = load_dataset(root)
    est = {str(v.extra["source_image"]): v.cam_from_world for v in ds.views.values()}
    return summarize(*relative_pose_errors(est, truth_poses))
