"""Confidence: is there an object of the category in the crop, and is its flag right?

Every prediction carries a score in [0, 1]::

    confidence = object_score * flag_score

* ``object_score``: probability that the crop shows an object of the model's
  category, a logistic model over features the network already computes
  (:data:`OBJECT_FEATURES`): how peaked the keypoint maps are, how well the 3D
  keypoints fit the model's keypoint template by a rigid motion (an object of the
  category gives its template's shape; a photo without one gives an arbitrary
  cloud), and how far their depth is from the training camera's distance.
* ``flag_score``: probability that the O-Net's orientation flag is right, a
  logistic model of the O-Net's margin ``|u_front - u_back|`` (the two points
  projecting close together is where flips happen) over a floor of one half: the
  O-Net picks the likelier of two flags, so a margin of zero is a coin toss, not a
  sure flip. 1 without an O-Net.

Both are fitted by :func:`calibrate` on held-out renders (positives, with true
flags) and on photographs without the object (negatives), and stored in the model
file's info under ``confidence``. The object model weighs the two classes equally
(how often a crop shows no object depends on where the camera is); the flag model
does not, so its score is a calibrated probability (with balanced classes and 97%
of the calibration flags right, flags that were right 61% of the time scored 0.00).
The threshold stored with them maximises the balanced accuracy of ``confidence`` on
that calibration set, or, given a false-positive budget, the recall among thresholds
that let at most that share of the photo crops through (:func:`budget_threshold`).
Without a stored calibration, :data:`UNCALIBRATED` applies (object score 1, flag
score from the margin with a fixed slope): a number that orders predictions, not a
probability.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

OBJECT_FEATURES = ("log_map_spread", "log_template_rms", "log_depth_ratio_sq")
INFO_KEY = "confidence"
EPS = 1e-4
FLAG_FLOOR = 0.5  # the flag score of a zero O-Net margin: a coin toss


def confidence_features(
    uv: Tensor,
    z: Tensor,
    spread_px: Tensor,
    onet_uv: Tensor | None,
    K: Tensor,
    image_side: int,
    template: Tensor | None,
    depth_offset: float,
) -> dict[str, Tensor]:
    """Per-image features of network outputs at the network's input resolution.

    Args:
        uv: (B, N, 2) keypoint pixels; z: (B, N) depths; spread_px: (B, N) map
            spreads ``sqrt(E|x - E x|^2)`` in pixels (kpn_core.fast.map_spread_px).
        onet_uv: (B, 2, 2) O-Net front/back pixels, or None without an O-Net.
        K: (B, 3, 3) or (3, 3) intrinsics of the S x S network input; image_side: S.
        template: (N, 3) keypoint template, or None (its feature is then 0).
        depth_offset: the training camera distance (object units).
    Returns:
        dict of (B,) float64 tensors: the :data:`OBJECT_FEATURES` and ``log_onet_margin``
        (margin over the image side; 0 without an O-Net).
    """
    from .geometry import unproject
    from .object_pose import object_pose

    uv, z, S = uv.double(), z.double(), float(image_side)
    feats = {"log_map_spread": torch.log(spread_px.double().mean(-1) / S + EPS)}
    if template is not None:
        Kb = K.double().expand(uv.shape[0], 3, 3)
        _, rms = object_pose(unproject(uv, z, Kb), template.double())
        feats["log_template_rms"] = torch.log(rms + EPS)
    else:
        feats["log_template_rms"] = torch.zeros(uv.shape[0], dtype=torch.float64)
    feats["log_depth_ratio_sq"] = torch.log(z.mean(-1).clamp_min(EPS) / depth_offset) ** 2
    if onet_uv is not None:
        margin = (onet_uv[:, 0, 0] - onet_uv[:, 1, 0]).double().abs() / S
        feats["log_onet_margin"] = torch.log(margin + EPS)
    else:
        feats["log_onet_margin"] = torch.zeros(uv.shape[0], dtype=torch.float64)
    return feats


def output_features(
    out: dict[str, Tensor], K_model, image_side: int, template: Tensor | None, depth_offset: float
) -> dict[str, Tensor]:
    """:func:`confidence_features` of a batch of inference outputs (kpn_core.fast: ``uv``, ``z``,
    ``spread`` and ``onet_uv`` when the model has an O-Net), with the training camera ``K_model`` (3, 3)."""
    B = out["uv"].shape[0]
    K = torch.as_tensor(K_model, dtype=torch.float64).expand(B, 3, 3)
    onet_uv = out.get("onet_uv")
    return confidence_features(
        out["uv"].cpu(), out["z"].cpu(), out["spread"].cpu(), None if onet_uv is None else onet_uv.cpu(),
        K, image_side, template, depth_offset,
    )  # fmt: skip


@dataclass
class ConfidenceModel:
    """Two logistic models and a threshold (see the module docstring).

    ``object_weights`` apply to the :data:`OBJECT_FEATURES` standardised by
    ``feature_mean`` / ``feature_std``; ``flag_weight`` / ``flag_bias`` to
    ``log_onet_margin``, the logistic rising from ``flag_floor`` to 1; ``flag_bias`` None (a
    model without an O-Net) means flag score 1. ``flag_floor`` is 0 in files calibrated before
    it existed (2026-12-22: classes balanced, no floor), whose scores it keeps as they were.
    """

    object_weights: list[float]
    object_bias: float
    feature_mean: list[float]
    feature_std: list[float]
    flag_weight: float
    flag_bias: float | None
    threshold: float
    calibration: dict[str, Any] = dataclasses.field(default_factory=dict)  # what it was fitted on, and its AUROC
    flag_floor: float = 0.0

    def object_score(self, feats: dict[str, Tensor]) -> Tensor:
        x = torch.stack([feats[k] for k in OBJECT_FEATURES], dim=-1)
        x = (x - torch.tensor(self.feature_mean, dtype=x.dtype)) / torch.tensor(self.feature_std, dtype=x.dtype)
        return torch.sigmoid(x @ torch.tensor(self.object_weights, dtype=x.dtype) + self.object_bias)

    def flag_score(self, feats: dict[str, Tensor]) -> Tensor:
        if self.flag_bias is None:
            return torch.ones_like(feats["log_onet_margin"])
        rise = torch.sigmoid(self.flag_weight * feats["log_onet_margin"] + self.flag_bias)
        return self.flag_floor + (1.0 - self.flag_floor) * rise

    def scores(self, feats: dict[str, Tensor]) -> dict[str, Tensor]:
        """``object_score``, ``flag_score`` and ``confidence``, each (B,) float64 in [0, 1]."""
        obj, flag = self.object_score(feats), self.flag_score(feats)
        return {"object_score": obj, "flag_score": flag, "confidence": obj * flag}

    def to_info(self) -> dict[str, Any]:
        return {INFO_KEY: dataclasses.asdict(self)}

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> ConfidenceModel:
        """The calibration stored in a model file's info, else :data:`UNCALIBRATED`.

        Raises:
            ValueError: a stored calibration with missing or malformed fields.
        """
        raw = info.get(INFO_KEY)
        if raw is None:
            return UNCALIBRATED
        try:
            m = cls(**raw)
            ok = len(m.object_weights) == len(m.feature_mean) == len(m.feature_std) == len(OBJECT_FEATURES)
            values = [*m.object_weights, *m.feature_mean, *m.feature_std, m.object_bias, m.flag_weight, m.threshold]
            values += [] if m.flag_bias is None else [m.flag_bias]
            if not ok or not all(math.isfinite(float(v)) for v in values) or min(m.feature_std) <= 0:
                raise ValueError("weights, means and stds must be finite lists of one value per feature")
            if not 0.0 <= float(m.flag_floor) < 1.0:
                raise ValueError(f"flag_floor must be in [0, 1), got {m.flag_floor}")
        except (TypeError, ValueError) as e:
            raise ValueError(f"model info {INFO_KEY!r}: malformed calibration ({e})") from None
        return m


# Uncalibrated: every crop counts as an object; the flag score falls from ~1 to 0.75
# as the O-Net margin shrinks to ~2% of the image side, and on to its floor, 0.5.
UNCALIBRATED = ConfidenceModel(
    object_weights=[0.0] * len(OBJECT_FEATURES),
    object_bias=50.0,
    feature_mean=[0.0] * len(OBJECT_FEATURES),
    feature_std=[1.0] * len(OBJECT_FEATURES),
    flag_weight=2.0,
    flag_bias=2.0 * 3.9,
    threshold=0.5,
    calibration={"fitted": False},
    flag_floor=FLAG_FLOOR,
)


# ----------------------------------------------------------------------------- fitting


def fit_logistic(
    x: np.ndarray, y: np.ndarray, l2: float = 1e-3, balanced: bool = True, floor: float = 0.0
) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by L-BFGS (SciPy): ``P(y = 1) = floor + (1 - floor) sigmoid(x w + b)``.

    Args:
        x: (M, F) features (standardise them first); y: (M,) 0/1 labels.
        balanced: weigh the two classes equally (a 50/50 prior) instead of as they come
            (a calibrated probability at the data's own rate).
        floor: in [0, 1), the probability at ``x w + b -> -inf`` (0: plain logistic regression).
    Returns:
        (weights (F,), bias).
    """
    from scipy.optimize import minimize

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or len(x) != len(y) or len(np.unique(y)) < 2:
        raise ValueError("logistic regression needs (M, F) features and labels of both classes")
    if not 0.0 <= floor < 1.0:
        raise ValueError(f"floor must be in [0, 1), got {floor}")
    pos = y.mean()
    w_cls = np.where(y > 0, 0.5 / pos, 0.5 / (1 - pos)) if balanced else np.ones_like(y)
    log_floor = np.log(floor) if floor > 0 else -np.inf
    log_rise = np.log1p(-floor)

    def loss(theta):
        w, b = theta[:-1], theta[-1]
        s = x @ w + b
        log_sig, log_1m_sig = -np.logaddexp(0.0, -s), -np.logaddexp(0.0, s)  # log sigmoid(+-s), stably
        log_p = np.logaddexp(log_floor, log_rise + log_sig)  # log P(y = 1)
        log_1m_p = log_rise + log_1m_sig
        nll = -w_cls * (y * log_p + (1 - y) * log_1m_p)
        # d(-log p)/ds = -(1 - floor) sigmoid(s) sigmoid(-s) / p;  d(-log(1 - p))/ds = sigmoid(s)
        grad_s = w_cls * ((1 - y) * np.exp(log_sig) - y * np.exp(log_rise + log_sig + log_1m_sig - log_p))
        g = np.concatenate([x.T @ grad_s + 2 * l2 * w, [grad_s.sum()]]) / len(x)
        return nll.mean() + l2 * (w @ w) / len(x), g

    res = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B")
    return res.x[:-1], float(res.x[-1])


def calibration_error(scores: np.ndarray, labels: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error: the mean over equal-count bins of the scores of
    ``|mean score - share of labels 1|``, weighted by the bins' sizes.

    Args:
        scores: (M,) predicted probabilities; labels: (M,) 0/1 outcomes.
    """
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, np.float64)
    if len(scores) == 0 or len(scores) != len(labels):
        raise ValueError("calibration error needs as many labels as scores, at least one")
    order = np.argsort(scores, kind="stable")
    parts = np.array_split(order, min(bins, len(scores)))
    return float(sum(len(p) * abs(scores[p].mean() - labels[p].mean()) for p in parts) / len(scores))


def auroc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties half."""
    from scipy.stats import mannwhitneyu

    pos, neg = np.asarray(scores_pos, np.float64), np.asarray(scores_neg, np.float64)
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError("AUROC needs at least one positive and one negative score")
    return float(mannwhitneyu(pos, neg).statistic / (len(pos) * len(neg)))


def threshold_candidates(scores_pos: np.ndarray, scores_neg: np.ndarray) -> np.ndarray:
    """(C,) ascending thresholds, one per distinct way to split the scores in [0, 1]: the midpoints
    between neighbouring distinct scores, half the lowest, and halfway from the highest to 1."""
    s = np.unique(np.concatenate([scores_pos, scores_neg]))
    return np.concatenate([[s[0] / 2], (s[1:] + s[:-1]) / 2, [(s[-1] + 1) / 2]])


def balanced_threshold(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """The threshold maximising (TPR + TNR) / 2 (of :func:`threshold_candidates`)."""
    cands = threshold_candidates(scores_pos, scores_neg)
    tpr = (scores_pos[None, :] >= cands[:, None]).mean(1)
    tnr = (scores_neg[None, :] < cands[:, None]).mean(1)
    return float(cands[np.argmax(tpr + tnr)])


def budget_threshold(scores_pos: np.ndarray, scores_neg: np.ndarray, max_false_positive_rate: float) -> float:
    """The threshold with the most recall that lets at most ``max_false_positive_rate`` of the negatives through.

    Neyman-Pearson over :func:`threshold_candidates`: among those where the share of negatives
    at or over the threshold is within the budget, the ones with the highest share of positives
    at or over it; of those, the highest (no false positive is let in that buys no recall).
    """
    if not 0.0 <= max_false_positive_rate < 1.0:
        raise ValueError(f"a false-positive rate budget must be in [0, 1), got {max_false_positive_rate}")
    cands = threshold_candidates(scores_pos, scores_neg)
    fpr = (scores_neg[None, :] >= cands[:, None]).mean(1)
    tpr = (scores_pos[None, :] >= cands[:, None]).mean(1)
    tpr = np.where(fpr <= max_false_positive_rate, tpr, -1.0)  # the last candidate, over every score, passes
    return float(cands[np.flatnonzero(tpr == tpr.max())[-1]])


def calibrate(
    pos: dict[str, np.ndarray],
    flag_right: np.ndarray,
    neg: dict[str, np.ndarray],
    has_onet: bool = True,
    max_false_positive_rate: float | None = None,
) -> ConfidenceModel:
    """Fit the confidence model.

    Args:
        pos: features (:func:`confidence_features`, as numpy (P,)) of views showing the object.
        flag_right: (P,) bool, whether the O-Net flag of each positive view was right.
        neg: features of crops without the object (M,).
        has_onet: False for a model without an O-Net (flag score 1).
        max_false_positive_rate: None for the balanced threshold; else the budget of
            :func:`budget_threshold` (share of ``neg`` allowed at or over the threshold).
    Returns:
        the fitted :class:`ConfidenceModel`, with its AUROC on this data (car views vs
        crops without the object) and sizes in ``calibration``.
    """
    xp = np.stack([pos[k] for k in OBJECT_FEATURES], -1)
    xn = np.stack([neg[k] for k in OBJECT_FEATURES], -1)
    x = np.concatenate([xp, xn])
    mean, std = x.mean(0), x.std(0) + 1e-6
    w, b = fit_logistic((x - mean) / std, np.concatenate([np.ones(len(xp)), np.zeros(len(xn))]))
    flag_right = np.asarray(flag_right, bool)
    if has_onet and 0 < flag_right.sum() < len(flag_right):
        fw, fb = fit_logistic(pos["log_onet_margin"][:, None], flag_right.astype(float), balanced=False,
                              floor=FLAG_FLOOR)  # fmt: skip
        fw = float(fw[0])
    elif has_onet:  # every flag right (or wrong): no slope to fit; keep the uncalibrated shape
        fw, fb = UNCALIBRATED.flag_weight, UNCALIBRATED.flag_bias
    else:
        fw, fb = 0.0, None
    model = ConfidenceModel(w.tolist(), b, mean.tolist(), std.tolist(), fw, fb, 0.5,
                            flag_floor=FLAG_FLOOR if has_onet else 0.0)  # fmt: skip
    sp = model.scores({k: torch.from_numpy(np.asarray(v, np.float64)) for k, v in pos.items()})["confidence"].numpy()
    sn = model.scores({k: torch.from_numpy(np.asarray(v, np.float64)) for k, v in neg.items()})["confidence"].numpy()
    if max_false_positive_rate is None:
        model.threshold = balanced_threshold(sp, sn)
    else:
        model.threshold = budget_threshold(sp, sn, max_false_positive_rate)
    model.calibration = {
        "threshold_rule": "balanced" if max_false_positive_rate is None
        else f"false-positive rate <= {max_false_positive_rate:g}",
        "fitted": True,
        "positives": int(len(xp)),
        "negatives": int(len(xn)),
        "auroc": auroc(sp, sn),
        "flag_accuracy": float(flag_right.mean()) if len(flag_right) else None,
    }
    return model


__all__ = [
    "OBJECT_FEATURES",
    "ConfidenceModel",
    "UNCALIBRATED",
    "FLAG_FLOOR",
    "auroc",
    "balanced_threshold",
    "budget_threshold",
    "calibrate",
    "calibration_error",
    "confidence_features",
    "output_features",
    "fit_logistic",
]
