"""Keypoint template and object pose (kpn_core.object_pose), checked against SciPy and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kpn_core.object_pose import (
    keypoint_template,
    object_frame_points,
    object_pose,
    template_from_info,
    template_to_info,
)


def _rigid(R: np.ndarray, t: np.ndarray) -> torch.Tensor:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return torch.from_numpy(T)


def test_object_pose_recovers_a_known_pose_and_reports_the_residual():
    rng = np.random.default_rng(0)
    template = torch.from_numpy(rng.normal(size=(12, 3)))
    R = Rotation.from_euler("zyx", [40, -25, 170], degrees=True).as_matrix()
    t = np.array([0.3, -0.2, 7.0])
    points = template.numpy() @ R.T + t
    T, rms = object_pose(torch.from_numpy(points), template)
    np.testing.assert_allclose(T.numpy(), _rigid(R, t).numpy(), atol=1e-9)
    assert float(rms) < 1e-9
    # isotropic noise of std s per coordinate: rms ~ s * sqrt(3 (N - 2) / N) (6 dof fitted away)
    s = 0.05
    noisy = points + rng.normal(scale=s, size=points.shape)
    T2, rms2 = object_pose(torch.from_numpy(noisy), template)
    angle = Rotation.from_matrix(T2.numpy()[:3, :3] @ R.T).magnitude()
    assert np.degrees(angle) < 3.0
    assert 0.6 * s * np.sqrt(3) < float(rms2) < 1.2 * s * np.sqrt(3)


def test_object_pose_is_batched():
    rng = np.random.default_rng(1)
    template = torch.from_numpy(rng.normal(size=(5, 3)))
    Rs = Rotation.random(4, random_state=2).as_matrix()
    ts = rng.normal(size=(4, 3))
    pts = torch.from_numpy(np.einsum("bij,nj->bni", Rs, template.numpy()) + ts[:, None])
    T, rms = object_pose(pts, template)
    assert T.shape == (4, 4, 4) and rms.shape == (4,)
    np.testing.assert_allclose(T[:, :3, :3].numpy(), Rs, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3].numpy(), ts, atol=1e-9)


def test_template_is_the_median_in_the_object_frame():
    rng = np.random.default_rng(3)
    template = rng.normal(size=(6, 3))
    views = []
    for i in range(7):
        T = _rigid(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3))
        cam = template @ T.numpy()[:3, :3].T + T.numpy()[:3, 3]
        if i == 0:  # one view whose keypoints are garbage: the median ignores it
            cam = cam + 5.0
        views.append((torch.from_numpy(cam), T))
    obj = torch.stack([object_frame_points(c, T) for c, T in views])
    np.testing.assert_allclose(keypoint_template(obj).numpy(), template, atol=1e-9)


def test_template_round_trips_through_model_info_and_rejects_bad_shapes():
    t = torch.tensor([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5], [0.0, 0.0, -0.7]], dtype=torch.float64)
    info = template_to_info(t)
    np.testing.assert_allclose(template_from_info(info, 3).numpy(), t.numpy())
    assert template_from_info({}, 3) is None
    with pytest.raises(ValueError, match="keypoint_template"):
        template_from_info(info, 4)
    with pytest.raises(ValueError, match="keypoint_template"):
        template_from_info({"keypoint_template": [[0, 0, float("nan")]] * 3}, 3)
