"""Losses against closed forms, naive loop oracles, OpenCV and SciPy; gradients at degenerate points."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kpn_core.config import LossConfig
from kpn_core.geometry import intrinsics_from_fov, look_at, project, relative_pose, transform_points, unproject
from kpn_core.losses import (
    consistency_loss,
    estimate_rotation,
    landmark_loss,
    orientation_loss,
    pose_loss,
    rigidity_loss,
    rotation_angle_loss,
    safe_sqrt,
    separation_loss,
    silhouette_loss,
    supervised_loss,
    total_loss,
    variance_loss,
)

D = torch.float64


def random_cameras(rng: np.random.Generator, batch: int, distance: float = 7.0) -> torch.Tensor:
    """(B, 4, 4) cam_from_world of cameras on a sphere looking at the origin."""
    d = rng.normal(size=(batch, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    eye = torch.tensor(distance * d, dtype=D)
    return look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=D).expand_as(eye))


def rigid_pair(seed: int = 0, batch: int = 3, n: int = 6, size: int = 64):
    """Keypoints that are exact projections of one object-frame point set in two views."""
    rng = np.random.default_rng(seed)
    points = torch.tensor(rng.uniform(-1, 1, (batch, n, 3)), dtype=D)
    cam_a, cam_b = random_cameras(rng, batch), random_cameras(rng, batch)
    K = intrinsics_from_fov(20.0, size, size).expand(batch, 3, 3)
    pa, pb = transform_points(cam_a, points), transform_points(cam_b, points)
    return dict(
        uv_a=project(pa, K),
        z_a=pa[..., 2],
        uv_b=project(pb, K),
        z_b=pb[..., 2],
        K=K,
        T_b_a=relative_pose(cam_a, cam_b),
        pa=pa,
        pb=pb,
        size=size,
    )


def consistency_oracle(uv_a, z_a, uv_b, z_b, K, T_b_a, size, per_direction: bool = False):
    """Naive loop with cv2.projectPoints: mean squared [-1, 1] error, a -> b plus b -> a."""
    uv_a, z_a, uv_b, z_b, K, T_b_a = (t.numpy() for t in (uv_a, z_a, uv_b, z_b, K, T_b_a))
    half = size / 2.0
    B, N = z_a.shape
    terms = []
    for src_uv, src_z, dst_uv, inverse in ((uv_a, z_a, uv_b, False), (uv_b, z_b, uv_a, True)):
        total = 0.0
        for b in range(B):
            T = np.linalg.inv(T_b_a[b]) if inverse else T_b_a[b]
            rvec, _ = cv2.Rodrigues(T[:3, :3])
            for i in range(N):
                ray = np.linalg.solve(K[b], np.array([src_uv[b, i, 0], src_uv[b, i, 1], 1.0]))
                X = ray * src_z[b, i]
                proj, _ = cv2.projectPoints(X.reshape(1, 1, 3), rvec, T[:3, 3], K[b], None)
                total += float(np.sum(((proj.ravel() - dst_uv[b, i]) / half) ** 2)) / (N * B)
        terms.append(total)
    return tuple(terms) if per_direction else sum(terms)


# ----------------------------------------------------------------------------- consistency


def test_consistency_is_zero_for_projections_of_one_rigid_point_set():
    p = rigid_pair()
    loss = consistency_loss(p["uv_a"], p["z_a"], p["uv_b"], p["z_b"], p["K"], p["K"], p["T_b_a"], (64, 64))
    assert float(loss) < 1e-20


def test_consistency_matches_an_opencv_loop_when_perturbed():
    p = rigid_pair(seed=1)
    rng = np.random.default_rng(5)
    uv_b = p["uv_b"] + torch.tensor(rng.normal(0, 2.0, p["uv_b"].shape), dtype=D)
    z_a = p["z_a"] + 0.1
    loss = consistency_loss(p["uv_a"], z_a, uv_b, p["z_b"], p["K"], p["K"], p["T_b_a"], (64, 64))
    expected = consistency_oracle(p["uv_a"], z_a, uv_b, p["z_b"], p["K"], p["T_b_a"], 64)
    assert float(loss) > 1e-4
    assert float(loss) == pytest.approx(expected, rel=1e-9)


def test_consistency_of_a_pure_pixel_shift_in_view_b():
    """Shifting view b's keypoints by (1, 0) px costs exactly (1 / 32)^2 in the a -> b direction at 64 px."""
    p = rigid_pair(seed=2, size=64)
    shifted = p["uv_b"] + torch.tensor([1.0, 0.0], dtype=D)
    both = consistency_loss(p["uv_a"], p["z_a"], shifted, p["z_b"], p["K"], p["K"], p["T_b_a"], (64, 64))
    a_to_b, b_to_a = consistency_oracle(
        p["uv_a"], p["z_a"], shifted, p["z_b"], p["K"], p["T_b_a"], 64, per_direction=True
    )
    assert a_to_b == pytest.approx((1 / 32) ** 2, rel=1e-9)
    assert b_to_a > 0
    assert float(both) == pytest.approx((1 / 32) ** 2 + b_to_a, rel=1e-9)


def test_consistency_is_resolution_independent():
    p = rigid_pair(seed=3, size=64)
    uv_b = p["uv_b"] + 0.7
    small = consistency_loss(p["uv_a"], p["z_a"], uv_b, p["z_b"], p["K"], p["K"], p["T_b_a"], (64, 64))
    # The same geometry at 128 px: pixel-centre coordinates map as u' + 0.5 = 2 (u + 0.5).
    K2 = intrinsics_from_fov(20.0, 128, 128).expand_as(p["K"])
    up = lambda uv: 2.0 * (uv + 0.5) - 0.5  # noqa: E731
    big = consistency_loss(up(p["uv_a"]), p["z_a"], up(uv_b), p["z_b"], K2, K2, p["T_b_a"], (128, 128))
    assert float(big) == pytest.approx(float(small), rel=1e-9)


def test_consistency_of_a_depth_that_puts_a_keypoint_behind_the_other_camera_is_bounded():
    """Two nearly opposite views, view b's keypoints exact: a depth error in view a that lifts a keypoint
    behind camera b costs a large but bounded error (projected from a tenth of view b's depth), where
    the plain projection's 1e-6 depth floor gives an error of about 1e13 and a gradient to match."""
    K = intrinsics_from_fov(20.0, 64, 64)[None].to(D)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=D)
    cam_a = look_at(torch.tensor([7.0, 0.0, 0.5], dtype=D), torch.zeros(3, dtype=D), up)
    cam_b = look_at(torch.tensor([-7.0, 0.3, 0.5], dtype=D), torch.zeros(3, dtype=D), up)
    T_b_a = relative_pose(cam_a, cam_b)[None]
    world = torch.tensor([[[0.4, 0.1, 0.2], [-0.3, -0.2, 0.1]]], dtype=D)
    pa, pb = transform_points(cam_a[None], world), transform_points(cam_b[None], world)
    uv_a, uv_b = project(pa, K), project(pb, K)
    exact = consistency_loss(uv_a, pa[..., 2], uv_b, pb[..., 2], K, K, T_b_a, (64, 64))
    assert float(exact) < 1e-12
    z_a = pa[..., 2].clone()
    z_a[0, 0] = 14.5  # 7.5 units too deep: past camera b, 7 units behind view a's car
    z_a.requires_grad_()
    wild = consistency_loss(uv_a, z_a, uv_b, pb[..., 2], K, K, T_b_a, (64, 64))
    wild.backward()
    lifted = transform_points(T_b_a, unproject(uv_a, z_a.detach(), K))
    assert float(lifted[0, 0, 2]) < 0  # the premise: the lifted keypoint is behind camera b
    plain = (((project(lifted, K) - uv_b) / 32) ** 2).sum(-1).mean()
    assert float(plain) > 1e10  # what the 1e-6 floor would cost
    assert 1.0 < float(wild.detach()) < 1e4 and torch.isfinite(z_a.grad).all()


def test_consistency_gradients_reach_both_views():
    p = rigid_pair(seed=4)
    uv_a = p["uv_a"].clone().requires_grad_()
    uv_b = (p["uv_b"] + 1.0).requires_grad_()
    consistency_loss(uv_a, p["z_a"], uv_b, p["z_b"], p["K"], p["K"], p["T_b_a"], (64, 64)).backward()
    assert uv_a.grad.abs().sum() > 0 and uv_b.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- rotation and pose


def test_procrustes_recovers_a_random_rotation_exactly():
    rng = np.random.default_rng(0)
    R = Rotation.random(4, random_state=1).as_matrix()
    a = rng.normal(size=(4, 10, 3))
    b = a @ R.transpose(0, 2, 1) + rng.normal(size=(4, 1, 3))
    R_hat = estimate_rotation(torch.tensor(a), torch.tensor(b)).numpy()
    np.testing.assert_allclose(R_hat, R, atol=1e-12)


def test_estimate_rotation_fixes_reflections():
    """A mirrored set has a best orthogonal fit with det -1; the estimate must be a rotation."""
    rng = np.random.default_rng(2)
    a = rng.normal(size=(1, 8, 3))
    b = a * np.array([1.0, 1.0, -1.0])
    R_hat = estimate_rotation(torch.tensor(a), torch.tensor(b))
    assert float(torch.det(R_hat)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("angle_deg", [0.0, 1e-4, 0.5, 37.0, 90.0, 150.0, 179.0, 180.0])
def test_angle_loss_equals_scipy_rotation_magnitude(angle_deg):
    rng = np.random.default_rng(int(angle_deg * 10))
    R = Rotation.random(random_state=3).as_matrix()
    axis = rng.normal(size=3)
    delta = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    R_hat = R @ delta
    loss = float(rotation_angle_loss(torch.tensor(R_hat), torch.tensor(R)))
    expected = Rotation.from_matrix(R.T @ R_hat).magnitude()
    assert loss == pytest.approx(expected, abs=1e-7)
    # the paper's formula, literally
    paper = 2 * math.asin(min(1.0, np.linalg.norm(R_hat - R) / (2 * math.sqrt(2))))
    assert loss == pytest.approx(paper, abs=1e-7)


def test_pose_loss_without_noise_is_zero_for_a_rigid_pair_and_noise_is_reproducible():
    p = rigid_pair(seed=5, n=8)
    R = p["T_b_a"][:, :3, :3]
    assert float(pose_loss(p["pa"], p["pb"], R, 0.0)) < 1e-6
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    noisy = pose_loss(p["pa"], p["pb"], R, 0.1, g())
    assert float(noisy) > 1e-4
    assert float(noisy) == float(pose_loss(p["pa"], p["pb"], R, 0.1, g()))


def test_pose_loss_matches_scipy_on_a_wrong_rotation():
    p = rigid_pair(seed=6, n=8)
    R_wrong = torch.tensor(Rotation.random(3, random_state=4).as_matrix())
    loss = float(pose_loss(p["pa"], p["pb"], R_wrong, 0.0))
    R_true = p["T_b_a"][:, :3, :3].numpy()
    expected = np.mean([Rotation.from_matrix(R_wrong[i].numpy().T @ R_true[i]).magnitude() for i in range(3)])
    assert loss == pytest.approx(expected, abs=1e-9)


def test_pose_loss_needs_three_keypoints():
    with pytest.raises(ValueError, match="at least 3 keypoints"):
        pose_loss(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), torch.eye(3)[None], 0.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pose_loss_gradients_are_finite_at_degenerate_points(dtype):
    p = rigid_pair(seed=7, n=6)
    R = p["T_b_a"][:, :3, :3].to(dtype)
    cases = {
        "identical rotations": (p["pa"].to(dtype), p["pb"].to(dtype)),
        "collapsed keypoints": (torch.ones(3, 6, 3, dtype=dtype), torch.ones(3, 6, 3, dtype=dtype)),
        "collinear keypoints": (
            torch.linspace(0, 1, 6, dtype=dtype)[None, :, None].expand(3, 6, 3).clone(),
            torch.linspace(0, 1, 6, dtype=dtype)[None, :, None].expand(3, 6, 3).clone(),
        ),
    }
    for name, (a, b) in cases.items():
        a, b = a.clone().requires_grad_(), b.clone().requires_grad_()
        loss = pose_loss(a, b, R, 0.0)
        loss.backward()
        assert torch.isfinite(loss), name
        assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all(), name


def test_angle_loss_gradient_is_finite_at_zero_and_at_the_clamp():
    R = torch.tensor(Rotation.random(random_state=5).as_matrix())
    for R_hat in (R.clone(), R @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))):  # 0 and 180 degrees
        R_hat = R_hat.clone().requires_grad_()
        loss = rotation_angle_loss(R_hat, R)
        loss.backward()
        assert torch.isfinite(R_hat.grad).all()
    x = torch.zeros(3, dtype=D, requires_grad=True)
    safe_sqrt(x).sum().backward()
    assert torch.equal(x.grad, torch.zeros(3, dtype=D))


def test_gradcheck_pose_and_angle_in_float64():
    p = rigid_pair(seed=8, batch=2, n=5)
    a = (
        p["pa"] + 0.05 * torch.randn(p["pa"].shape, generator=torch.Generator().manual_seed(0), dtype=D)
    ).requires_grad_()
    b = p["pb"].clone().requires_grad_()
    R = p["T_b_a"][:, :3, :3]
    assert torch.autograd.gradcheck(lambda a, b: pose_loss(a, b, R, 0.0), (a, b))
    R_hat = torch.tensor(Rotation.random(2, random_state=6).as_matrix(), requires_grad=True)
    assert torch.autograd.gradcheck(lambda r: rotation_angle_loss(r, R), (R_hat,))


def test_gradcheck_consistency_in_float64():
    p = rigid_pair(seed=9, batch=2, n=3)
    uv_a = (p["uv_a"] + 0.3).requires_grad_()
    z_a = p["z_a"].clone().requires_grad_()
    uv_b = p["uv_b"].clone().requires_grad_()
    z_b = (p["z_b"] - 0.2).requires_grad_()
    f = lambda ua, za, ub, zb: consistency_loss(ua, za, ub, zb, p["K"], p["K"], p["T_b_a"], (64, 64))  # noqa: E731
    assert torch.autograd.gradcheck(f, (uv_a, z_a, uv_b, z_b))


# ----------------------------------------------------------------------------- separation


def separation_oracle(points: np.ndarray, delta: float) -> float:
    B, N, _ = points.shape
    total = 0.0
    for b in range(B):
        for i in range(N):
            for j in range(N):
                if i != j:
                    total += max(0.0, delta - float(np.sum((points[b, i] - points[b, j]) ** 2)))
    return total / (2 * N) / B


def test_separation_hand_value():
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [1.0, 0, 0]]], dtype=D)
    # only the pair (0, 1) is closer than delta: 0.05 - 0.01 = 0.04, counted in both orders, / (2 * 3)
    assert float(separation_loss(pts, 0.05)) == pytest.approx(0.08 / 6, rel=1e-12)


def test_separation_matches_a_loop_and_is_zero_when_far_apart():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.2, 0.2, (3, 7, 3))
    assert float(separation_loss(torch.tensor(pts), 0.05)) == pytest.approx(separation_oracle(pts, 0.05), rel=1e-12)
    far = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]], dtype=D)
    assert float(separation_loss(far, 0.05)) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_separation_gradient_is_finite_for_collapsed_keypoints(dtype):
    pts = torch.zeros(2, 5, 3, dtype=dtype, requires_grad=True)
    loss = separation_loss(pts, 0.05)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(20 * 0.05 / 10)  # all 20 ordered pairs at distance 0
    assert torch.isfinite(pts.grad).all()


def test_gradcheck_separation():
    rng = np.random.default_rng(4)
    pts = torch.tensor(rng.uniform(-0.1, 0.1, (2, 4, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: separation_loss(x, 0.05), (pts,))


# ----------------------------------------------------------------------------- silhouette and variance


def test_silhouette_hand_values():
    prob = torch.full((1, 2, 4, 4), 1.0 / 16, dtype=D)
    mask = torch.zeros(1, 4, 4, dtype=D)
    mask[:, :2] = 1.0  # half the pixels
    assert float(silhouette_loss(prob, mask)) == pytest.approx(-math.log(0.5 + 1e-12), rel=1e-12)
    assert float(silhouette_loss(prob, torch.ones(1, 4, 4, dtype=D))) == pytest.approx(0.0, abs=1e-11)
    assert float(silhouette_loss(prob, torch.zeros(1, 4, 4, dtype=D))) == pytest.approx(-math.log(1e-12))


def variance_oracle(prob: np.ndarray, uv: np.ndarray) -> float:
    B, N, H, W = prob.shape
    total = 0.0
    for b in range(B):
        for n in range(N):
            for v in range(H):
                for u in range(W):
                    du, dv = (u - uv[b, n, 0]) / (W / 2), (v - uv[b, n, 1]) / (H / 2)
                    total += prob[b, n, v, u] * (du * du + dv * dv)
    return total / (B * N)


def test_variance_hand_values():
    prob = torch.zeros(1, 1, 8, 8, dtype=D)
    prob[0, 0, 3, 2] = 1.0
    assert float(variance_loss(prob, torch.tensor([[[2.0, 3.0]]], dtype=D))) == 0.0
    # half the mass at u = 1 and half at u = 5 (same row): spread 2 px around u = 3, i.e. (2 / 4)^2
    prob = torch.zeros(1, 1, 8, 8, dtype=D)
    prob[0, 0, 4, 1] = prob[0, 0, 4, 5] = 0.5
    assert float(variance_loss(prob, torch.tensor([[[3.0, 4.0]]], dtype=D))) == pytest.approx(0.25, rel=1e-12)


def test_variance_matches_a_loop_and_gradcheck():
    rng = np.random.default_rng(6)
    logits = torch.tensor(rng.normal(size=(2, 3, 5, 6)))
    prob = torch.softmax(logits.flatten(2), -1).view_as(logits)
    uv = torch.tensor(rng.uniform(0, 5, (2, 3, 2)))
    assert float(variance_loss(prob, uv)) == pytest.approx(variance_oracle(prob.numpy(), uv.numpy()), rel=1e-12)
    prob = prob.clone().requires_grad_()
    uv = uv.clone().requires_grad_()
    assert torch.autograd.gradcheck(variance_loss, (prob, uv))
    mask = torch.tensor(rng.integers(0, 2, (2, 5, 6)), dtype=D)
    assert torch.autograd.gradcheck(lambda p: silhouette_loss(p, mask), (prob,))


# ----------------------------------------------------------------------------- orientation and landmarks


def test_orientation_hand_value_and_gradcheck():
    true = torch.tensor([[[40.0, 30.0], [20.0, 34.0]]], dtype=D)
    pred = true + torch.tensor([[[8.0, 0.0], [0.0, -16.0]]], dtype=D)
    # at 64 px: errors (8/32)^2 = 1/16 and (16/32)^2 = 1/4 among 4 coordinates
    assert float(orientation_loss(pred, true, (64, 64))) == pytest.approx((1 / 16 + 1 / 4) / 4, rel=1e-12)
    pred = pred.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda p: orientation_loss(p, true, (64, 64)), (pred,))


def test_landmark_loss_hand_value_and_size_check():
    p = rigid_pair(seed=10, batch=2, n=4)
    assert float(landmark_loss(p["uv_a"], p["z_a"], p["pa"], p["K"], (64, 64))) < 1e-20
    # depth off by 0.5 and u off by 16 px: 0.25 + (16/32)^2 per keypoint
    off = landmark_loss(p["uv_a"] + torch.tensor([16.0, 0.0], dtype=D), p["z_a"] + 0.5, p["pa"], p["K"], (64, 64))
    assert float(off) == pytest.approx(0.5, rel=1e-9)
    with pytest.raises(ValueError, match="one landmark per keypoint"):
        landmark_loss(p["uv_a"], p["z_a"], p["pa"][:, :3], p["K"], (64, 64))


# ----------------------------------------------------------------------------- combiners


def fake_outputs(p: dict, size: int = 64, n_onet: bool = True):
    """Network-like outputs for a rigid pair: peaked maps at the exact keypoints."""
    B, N = p["z_a"].shape
    out = []
    for tag in ("a", "b"):
        logits = torch.zeros(B, N, size, size, dtype=D)
        prob = torch.softmax(logits.flatten(2), -1).view_as(logits)
        o = {"uv": p[f"uv_{tag}"], "z": p[f"z_{tag}"], "prob": prob}
        if n_onet:
            o["onet_uv"] = torch.full((B, 2, 2), 32.0, dtype=D)
        out.append(o)
    return out


def test_total_loss_is_the_weighted_sum_of_its_parts():
    p = rigid_pair(seed=11, batch=2, n=5)
    out_a, out_b = fake_outputs(p)
    batch = {
        "K_a": p["K"],
        "K_b": p["K"],
        "T_b_a": p["T_b_a"],
        "mask_a": torch.ones(2, 64, 64, dtype=D),
        "mask_b": torch.ones(2, 64, 64, dtype=D),
        "onet_uv_a": torch.full((2, 2, 2), 40.0, dtype=D),
        "onet_uv_b": torch.full((2, 2, 2), 24.0, dtype=D),
    }
    cfg = LossConfig(pose_noise=0.0)
    total, parts = total_loss(out_a, out_b, batch, cfg)
    assert set(parts) == {"pose", "consistency", "separation", "silhouette", "variance", "orientation"}
    expected = sum(getattr(cfg, k) * float(v) for k, v in parts.items())
    assert float(total) == pytest.approx(expected, rel=1e-12)
    assert float(parts["consistency"]) < 1e-20 and float(parts["pose"]) < 1e-6
    assert float(parts["orientation"]) == pytest.approx(2 * (8 / 32) ** 2, rel=1e-12)
    # paper weights by default
    assert (cfg.pose, cfg.consistency, cfg.separation, cfg.silhouette, cfg.orientation, cfg.variance) == (
        0.2,
        1.0,
        1.0,
        1.0,
        1.0,
        0.5,
    )
    _, parts = total_loss(out_a, out_b, batch, cfg, orientation=False)
    assert "orientation" not in parts
    # the 3D consistency term is off at the paper's weights and joins the sum when weighted
    assert cfg.rigidity == 0.0 and "rigidity" not in parts
    cfg3 = LossConfig(pose_noise=0.0, rigidity=2.0)
    total3, parts3 = total_loss(out_a, out_b, batch, cfg3, orientation=False)
    assert float(parts3["rigidity"]) < 1e-20
    assert float(total3) == pytest.approx(sum(getattr(cfg3, k) * float(v) for k, v in parts3.items()), rel=1e-12)


# ----------------------------------------------------------------------------- rigidity (3D consistency)


def test_rigidity_is_zero_for_one_rigid_set_whatever_distance_and_size_each_view_gets():
    p = rigid_pair(seed=21, batch=4, n=7)
    R = p["T_b_a"][:, :3, :3]
    assert float(rigidity_loss(p["pa"], p["pb"], R)) < 1e-24
    shift = torch.tensor([0.3, -0.2, 1.5], dtype=D)  # a view placed at another distance, at another size
    assert float(rigidity_loss(0.5 * p["pa"] + shift, p["pb"], R)) < 1e-24


def shape_loop(a: np.ndarray, b: np.ndarray, rotation: Rotation) -> float:
    """Oracle: one pair's centred, unit-RMS point sets; a turned by SciPy's rotation against b."""
    a, b = a - a.mean(0), b - b.mean(0)
    a, b = a / np.sqrt(np.mean(np.sum(a**2, 1))), b / np.sqrt(np.mean(np.sum(b**2, 1)))
    return float(np.mean(np.sum((rotation.apply(a) - b) ** 2, axis=1)))


def test_rigidity_matches_a_scipy_loop_when_deformed_or_turned_wrong():
    p = rigid_pair(seed=22, batch=3, n=6)
    R = p["T_b_a"][:, :3, :3]
    b = p["pb"] + torch.tensor(np.random.default_rng(5).normal(0, 0.1, (3, 6, 3)), dtype=D)
    wrong = Rotation.from_euler("z", 90, degrees=True)  # the true rotation given 90 degrees off about b's z
    true = [Rotation.from_matrix(r) for r in R.numpy()]
    cases = ((R, true), (torch.tensor(wrong.as_matrix(), dtype=D) @ R, [wrong * r for r in true]))
    for R_given, rot in cases:
        loop = np.mean([shape_loop(p["pa"][i].numpy(), b[i].numpy(), rot[i]) for i in range(3)])
        assert loop > 1e-3
        assert float(rigidity_loss(p["pa"], b, R_given)) == pytest.approx(loop, rel=1e-10)


def test_rigidity_gradient_does_not_shrink_or_spread_the_keypoints():
    """Blind to scale: the gradient is orthogonal to scaling each view's centred set."""
    p = rigid_pair(seed=23, batch=2, n=8)
    a = p["pa"].clone().requires_grad_(True)
    b = (p["pb"] + torch.tensor(np.random.default_rng(6).normal(0, 0.1, (2, 8, 3)), dtype=D)).requires_grad_(True)
    rigidity_loss(a, b, p["T_b_a"][:, :3, :3]).backward()
    for pts, g in ((a, a.grad), (b, b.grad)):
        radial = pts.detach() - pts.detach().mean(1, keepdim=True)
        assert torch.all((g * radial).sum((1, 2)).abs() < 1e-12)
        assert float(g.abs().max()) > 1e-3


def test_supervised_loss_is_zero_at_the_landmarks():
    p = rigid_pair(seed=12, batch=2, n=4)
    out_a, out_b = fake_outputs(p, n_onet=False)
    batch = {"K_a": p["K"], "K_b": p["K"], "landmarks_a": p["pa"], "landmarks_b": p["pb"]}
    total, parts = supervised_loss(out_a, out_b, batch, LossConfig())
    assert set(parts) == {"landmarks"} and float(total) < 1e-20


def test_unsupervised_objective_recovers_the_pose_when_optimised_over_free_keypoints():
    """Pose + consistency + separation, minimised directly over (u, v, z), find keypoints that give the rotation.

    The network-free version of the learning test: from keypoints clustered at the image
    centre (rotation error about 90 degrees or more), 150 Adam steps bring the noise-free
    Procrustes error of every pair under 10 degrees (measured: 1.5 to 6.7, from 56 to 177).
    """
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    B, N, size = 6, 10, 32
    cam_a, cam_b = random_cameras(rng, B), random_cameras(rng, B)
    T_b_a = relative_pose(cam_a, cam_b).float()
    K = intrinsics_from_fov(20.0, size, size).float().expand(B, 3, 3)
    uv_a = (15.5 + torch.randn(B, N, 2, generator=gen)).requires_grad_()
    uv_b = (15.5 + torch.randn(B, N, 2, generator=gen)).requires_grad_()
    z_a = (7.0 + 0.01 * torch.randn(B, N, generator=gen)).requires_grad_()
    z_b = (7.0 + 0.01 * torch.randn(B, N, generator=gen)).requires_grad_()
    opt = torch.optim.Adam([uv_a, uv_b, z_a, z_b], lr=0.05)
    R = T_b_a[:, :3, :3]

    def errors() -> torch.Tensor:
        with torch.no_grad():
            R_hat = estimate_rotation(unproject(uv_a, z_a, K), unproject(uv_b, z_b, K))
            return torch.rad2deg(rotation_angle_loss(R_hat, R.double()))

    before = errors()
    for step in range(150):
        pa, pb = unproject(uv_a, z_a, K), unproject(uv_b, z_b, K)
        loss = (
            0.2 * pose_loss(pa, pb, R, 0.1, torch.Generator().manual_seed(step))
            + consistency_loss(uv_a, z_a, uv_b, z_b, K, K, T_b_a, (size, size))
            + separation_loss(pa, 0.05)
            + separation_loss(pb, 0.05)
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = errors()
    assert float(before.median()) > 45
    assert float(after.max()) < 10, after


def test_pose_loss_with_draws_is_the_mean_over_independent_draws():
    """K draws == the mean of K one-draw losses on the same noise (a loop oracle), and less noisy."""
    p = rigid_pair(seed=8, n=8)
    R = p["T_b_a"][:, :3, :3]
    K = 5
    gen = torch.Generator().manual_seed(3)
    noise = torch.randn((K, 2) + p["pa"].shape, generator=gen, dtype=p["pa"].dtype)
    one = [float(pose_loss(p["pa"] + 0.1 * noise[k, 0], p["pb"] + 0.1 * noise[k, 1], R, 0.0)) for k in range(K)]
    drawn = float(pose_loss(p["pa"], p["pb"], R, 0.1, torch.Generator().manual_seed(3), draws=K))
    assert drawn == pytest.approx(np.mean(one), abs=1e-9)
    # the spread over seeds falls roughly as 1 / sqrt(K)
    spread = {
        k: np.std(
            [float(pose_loss(p["pa"], p["pb"], R, 0.3, torch.Generator().manual_seed(s), draws=k)) for s in range(40)]
        )
        for k in (1, 16)
    }
    assert spread[16] < 0.5 * spread[1]
    with pytest.raises(ValueError, match="draws"):
        pose_loss(p["pa"], p["pb"], R, 0.1, draws=0)


def test_flag_loss_is_the_logistic_loss_of_the_margins_sign():
    """Closed form: softplus(-sign(m_true) m / s); its gradient pushes a wrong margin towards the right sign."""
    from kpn_core.losses import flag_loss

    true = torch.tensor([[[40.0, 30.0], [20.0, 30.0]], [[30.0, 30.0], [31.0, 30.0]]])  # margins +20, -1
    pred = torch.tensor([[[33.0, 30.0], [30.0, 30.0]], [[32.0, 30.0], [30.0, 30.0]]], requires_grad=True)  # +3, +2
    loss = flag_loss(pred, true, softness_px=2.0)
    expected = (math.log1p(math.exp(-3.0 / 2.0)) + math.log1p(math.exp(2.0 / 2.0))) / 2
    assert abs(loss.item() - expected) < 1e-6
    loss.backward()
    assert pred.grad[1, 0, 0] > 0 and pred.grad[1, 1, 0] < 0  # view 2 is wrong: descent moves front left, back right
    assert abs(pred.grad[0, 0, 0]) < abs(pred.grad[1, 0, 0])  # the right one costs less
