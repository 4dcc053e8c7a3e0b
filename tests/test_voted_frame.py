"""The O-Net-voted object frame of SfM labels, against the true canonical frame (kpn_core.voted_frame)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpn_core.geometry import intrinsics_from_fov, look_at, orientation_flag, vector_angle
from kpn_core.voted_frame import fibonacci_sphere, flags_for_directions, vote_front, world_from_voted


def orbit_cameras(rng: np.random.Generator, n: int = 30) -> np.ndarray:
    """(n, 4, 4) cam_from_object of cameras at distance 7 on the upper hemisphere, looking at the origin."""
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(np.radians(5), np.radians(60), n)
    eye = 7 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return look_at(eye, np.zeros_like(eye), np.tile([0.0, 0.0, 1.0], (n, 1)))


def random_world(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) world_from_object: the arbitrary world frame of an SfM reconstruction."""
    S = np.eye(4)
    S[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    S[:3, 3] = rng.normal(0, 3, 3)
    return S


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vote_recovers_the_front_from_flags_that_are_30_percent_wrong(seed):
    rng = np.random.default_rng(seed)
    cam_from_object = orbit_cameras(rng)
    K = np.tile(intrinsics_from_fov(20.0, 64, 64).numpy().astype(np.float64), (len(cam_from_object), 1, 1))
    true_flags = orientation_flag(cam_from_object, K).astype(bool)  # the oracle: the canonical frame's flags
    world_from_object = random_world(rng)
    cam_from_world = cam_from_object @ np.linalg.inv(world_from_object)
    wrong = rng.permutation(len(true_flags))[: int(0.3 * len(true_flags))]
    onet = true_flags.copy()
    onet[wrong] = ~onet[wrong]

    vote = vote_front(cam_from_world, K, onet)

    np.testing.assert_allclose(vote.centre, world_from_object[:3, 3], atol=1e-6)  # the cameras look at the object
    voted = world_from_voted(vote, cam_from_world)
    recovered = orientation_flag(cam_from_world @ voted, K).astype(bool)
    # the O-Net's errors outvoted: at least 90% of the flags right (measured: 29-30 of 30 views
    # for seeds 0-2; a view looking almost along the front sits on the edge of the vote)
    assert (recovered == true_flags).mean() >= 0.9
    assert vote.agreement == pytest.approx(0.7, abs=0.04)
    front = world_from_object[:3, 0]
    assert vector_angle(vote.front, front) < 30.0  # flags pin the front to a cone around the true one
    R = voted[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # relative poses survive the change of frame
    a, b = cam_from_world[0] @ voted, cam_from_world[1] @ voted
    np.testing.assert_allclose(a @ np.linalg.inv(b), cam_from_world[0] @ np.linalg.inv(cam_from_world[1]), atol=1e-9)


def test_flags_for_directions_match_orientation_flag():
    rng = np.random.default_rng(5)
    cam_from_object = orbit_cameras(rng, 12)
    K = np.tile(intrinsics_from_fov(30.0, 64, 64).numpy().astype(np.float64), (12, 1, 1))
    dirs = Rotation.random(8, random_state=rng).as_matrix()[:, :, 0]  # (8, 3) unit vectors
    got = flags_for_directions(cam_from_object, K, np.zeros(3), dirs)
    for m, d in enumerate(dirs):
        frame = np.eye(4)
        frame[:3, :3] = Rotation.align_vectors([d], [[1.0, 0.0, 0.0]])[0].as_matrix()  # object +x along d
        expected = orientation_flag(cam_from_object @ frame, K).astype(bool)
        np.testing.assert_array_equal(got[:, m], expected)


def test_flags_no_front_explains_still_give_a_unit_front_and_the_best_agreement():
    rng = np.random.default_rng(9)
    cam_from_object = orbit_cameras(rng, 24)
    K = np.tile(intrinsics_from_fov(20.0, 64, 64).numpy().astype(np.float64), (24, 1, 1))
    flags = rng.integers(0, 2, 24).astype(bool)  # a random O-Net: no direction reproduces all of it
    vote = vote_front(cam_from_object, K, flags)
    assert np.linalg.norm(vote.front) == pytest.approx(1.0)
    best = (flags_for_directions(cam_from_object, K, vote.centre, fibonacci_sphere(4096)) == flags[:, None]).mean(0)
    assert vote.agreement == pytest.approx(best.max())  # the vote is as good as the best candidate
