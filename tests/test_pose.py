"""Flip risk of a relative pose (kpn_core.pose.pair_flip_probability), against the geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpn_core.pose import pair_flip_probability


def _mirror_symmetric_keypoints(rng, pairs: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(2 P, 3) keypoints of an object symmetric about its y = 0 plane, and the permutation that mirrors them."""
    half = rng.normal(size=(pairs, 3)) * [1.0, 0.4, 0.3] + [0.0, 0.3, 0.0]
    points = np.concatenate([half, half * [1.0, -1.0, 1.0]])
    mirror = np.r_[np.arange(pairs, 2 * pairs), np.arange(pairs)]
    return points, mirror


def test_pair_flip_probability_closed_forms():
    assert pair_flip_probability(1.0, 1.0) == 0.0
    assert pair_flip_probability(0.5, 0.93) == pytest.approx(0.5)  # a coin toss on either side
    assert pair_flip_probability(0.9, 0.8) == pytest.approx(0.1 * 0.8 + 0.2 * 0.9)
    assert pair_flip_probability(0.0, 0.0) == 0.0  # both surely wrong: the orders agree again


def test_relative_pose_is_flipped_exactly_when_one_flag_is_wrong_at_the_predicted_rate():
    rng = np.random.default_rng(0)
    points, mirror = _mirror_symmetric_keypoints(rng)
    flag_a, flag_b = 0.7, 0.85
    flipped, trials = 0, 4000
    for _ in range(trials):
        R_a, R_b = Rotation.random(2, random_state=rng.integers(1 << 31))
        wrong_a, wrong_b = rng.uniform() > flag_a, rng.uniform() > flag_b
        # a wrong flag: the network puts keypoint i where the object's mirror keypoint is
        view_a = R_a.apply(points[mirror] if wrong_a else points)
        view_b = R_b.apply(points[mirror] if wrong_b else points)
        R_est, _ = Rotation.align_vectors(view_b - view_b.mean(0), view_a - view_a.mean(0))  # Kabsch, SciPy
        error = np.degrees((R_est * (R_b * R_a.inv()).inv()).magnitude())
        assert (error > 90.0) == (wrong_a != wrong_b) and (error < 1e-6 or error > 90.0)
        flipped += error > 90.0
    # binomial standard error at 4,000 trials: about 0.007
    assert flipped / trials == pytest.approx(pair_flip_probability(flag_a, flag_b), abs=0.025)
