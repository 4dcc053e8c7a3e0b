"""Relative pose of two views from their 3D keypoints (Procrustes, paper Sec. 4) and its covariance."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .geometry import procrustes, transform_points

if TYPE_CHECKING:
    from .predict import Prediction


def pose_from_keypoints(pred_a: Prediction, pred_b: Prediction) -> tuple[np.ndarray, float]:
    """Rigid transform between two views from their keypoints (Procrustes, paper Sec. 4).

    Args:
        pred_a, pred_b: predictions of the same object in views a and b.
    Returns:
        (T_b_a (4, 4) float64 with ``points_b ~ T_b_a points_a``, residual RMS: the root
        mean squared 3D distance ``||R a_i + t - b_i||`` after alignment, object units).
    """
    a, b = np.asarray(pred_a.points_cam, np.float64), np.asarray(pred_b.points_cam, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"pose_from_keypoints needs two (N, 3) point sets of one model, got {a.shape} and {b.shape}")
    T = procrustes(a, b)
    r = transform_points(T, a) - b
    return T, float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


def pose_covariance(points_a: np.ndarray, T_b_a: np.ndarray, residual_rms: float) -> np.ndarray:
    """First-order covariance of a Procrustes pose from its alignment residual.

    Model: ``b_i = R a_i + t + e_i`` with isotropic noise ``e_i ~ N(0, sigma^2 I)``.
    Perturb the estimate as ``R = exp([dtheta]_x) R_hat`` (rotation vector in frame b)
    and ``t = t_hat + dt``; the residual Jacobian of point i is
    ``J_i = [I, -[p_i]_x]`` with ``p_i = R_hat a_i`` (columns: dt, dtheta), and

        Cov = sigma^2 (sum_i J_i^T J_i)^-1,   sigma^2 = N rms^2 / (N - 2)

    where ``N rms^2 = sum_i ||r_i||^2`` spread over 3N coordinates minus 6 pose
    parameters (the unbiased estimate 3N rms^2 / (3N - 6) per coordinate). Noise
    in both point sets is folded into the one ``sigma``. A pseudo-inverse keeps
    collinear sets finite (their unobservable rotation gets no information).

    Args:
        points_a: (N, 3) points of view a, N >= 3.
        T_b_a: (4, 4) the estimate.
        residual_rms: from :func:`pose_from_keypoints`.
    Returns:
        (6, 6) covariance ordered (tx, ty, tz, rx, ry, rz) as ROS PoseWithCovariance,
        translation in object units, rotation in radians.
    """
    a = np.asarray(points_a, np.float64)
    n = len(a)
    if n < 3:
        raise ValueError(f"pose_covariance needs at least 3 points, got {n}")
    sigma2 = 3 * n * residual_rms**2 / (3 * n - 6)
    p = a @ np.asarray(T_b_a, np.float64)[:3, :3].T  # (N, 3) rotated points, frame b
    # sum_i J_i^T J_i in closed form, with [p]_x^T = -[p]_x and [p]_x^T [p]_x = |p|^2 I - p p^T:
    # [[N I, -[s]_x], [[s]_x, sum_i |p_i|^2 I - p_i p_i^T]], s = sum_i p_i.
    S = _skew(p.sum(axis=0))
    H = np.empty((6, 6))
    H[:3, :3] = n * np.eye(3)
    H[:3, 3:], H[3:, :3] = -S, S
    H[3:, 3:] = np.sum(p * p) * np.eye(3) - p.T @ p
    return sigma2 * np.linalg.pinv(H)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# Floors of the pose covariance: keypoints are estimated to about half a pixel, so no
# pose is known better than this, even when the alignment residual is zero.
COV_FLOOR_TRANSLATION = 1e-4  # object units^2 (0.01 units std)
COV_FLOOR_ROTATION = math.radians(0.5) ** 2  # rad^2


def pair_flip_probability(flag_score_a: float, flag_score_b: float) -> float:
    """Probability that the relative pose of two views is flipped, from their flag scores.

    A wrong flag mirrors a view's keypoint order; the relative pose is about 180 degrees off
    when exactly one of the two flags is wrong (both wrong mirror both orders alike, and the
    pose between them is right). With independent views and ``q = 1 - flag_score``:
    ``q_a (1 - q_b) + q_b (1 - q_a)``; 0.5 when either flag is a coin toss.
    """
    qa, qb = 1.0 - float(flag_score_a), 1.0 - float(flag_score_b)
    return qa * (1.0 - qb) + qb * (1.0 - qa)


def inflate_for_flip(cov: np.ndarray, flip_probability: float) -> np.ndarray:
    """A pose covariance that accounts for a possible orientation flip, and never reaches zero.

    A wrong orientation flag mirrors the keypoint order, which turns the pose by about
    180 degrees: with probability ``p`` the rotation error is ~pi, so each rotation
    variance grows by ``p * pi^2`` (the second moment of that mixture component). The
    floors :data:`COV_FLOOR_TRANSLATION` and :data:`COV_FLOOR_ROTATION` are added to
    the diagonal.

    Args:
        cov: (6, 6) covariance (tx, ty, tz, rx, ry, rz).
        flip_probability: in [0, 1], e.g. ``1 - flag_score`` (for a relative pose of two
            views: :func:`pair_flip_probability`).
    Returns:
        (6, 6) symmetric positive definite covariance.
    """
    p = float(np.clip(flip_probability, 0.0, 1.0))
    out = 0.5 * (np.asarray(cov, np.float64) + np.asarray(cov, np.float64).T)
    out[np.diag_indices(3)] += COV_FLOOR_TRANSLATION
    rot = np.arange(3, 6)
    out[rot, rot] += COV_FLOOR_ROTATION + p * math.pi**2
    return out


def object_pose_covariance(
    template: np.ndarray, cam_from_object: np.ndarray, residual_rms: float, flip_probability: float
) -> np.ndarray:
    """Covariance of an object pose fitted to the keypoint template (kpn_core.object_pose).

    :func:`pose_covariance` of the template (the "view a" points, in the object frame)
    aligned to the camera-frame keypoints, inflated by :func:`inflate_for_flip`.

    Returns:
        (6, 6) covariance (tx, ty, tz, rx, ry, rz) in the camera frame, object units and radians.
    """
    return inflate_for_flip(pose_covariance(template, cam_from_object, residual_rms), flip_probability)
