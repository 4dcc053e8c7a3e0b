"""kpn_core.geometry against independent oracles: OpenCV and SciPy, and closed forms."""
import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kpn_core import geometry as g


def rigid(R: np.ndarray, t: np.ndarray) -> torch.Tensor:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return torch.from_numpy(T)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_K(rng) -> np.ndarray:
    return np.array([[rng.uniform(100, 400), rng.uniform(-2, 2), rng.uniform(20, 80)],
                     [0, rng.uniform(100, 400), rng.uniform(20, 80)], [0, 0, 1.0]])


def test_project_matches_opencv(rng):
    K = random_K(rng)
    K[0, 1] = 0.0  # cv2.projectPoints has no skew term
    R = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.1, -0.2, 6.0])
    pts_world = rng.uniform(-1, 1, (20, 3))
    ref, _ = cv2.projectPoints(pts_world, cv2.Rodrigues(R)[0], t, K, None)
    ours = g.project(g.transform_points(rigid(R, t), torch.from_numpy(pts_world)), torch.from_numpy(K))
    np.testing.assert_allclose(ours.numpy(), ref[:, 0], atol=1e-9)


def test_unproject_inverts_project(rng):
    K = torch.from_numpy(random_K(rng))
    pts = torch.from_numpy(rng.uniform(-1, 1, (2, 7, 3)) + [0, 0, 5])
    uv = g.project(pts, K)
    back = g.unproject(uv, pts[..., 2], K)
    torch.testing.assert_close(back, pts, atol=1e-12, rtol=0)


def test_invert_rigid_and_transform(rng):
    T = rigid(Rotation.random(random_state=2).as_matrix(), rng.normal(size=3))
    torch.testing.assert_close(g.invert_rigid(T), torch.linalg.inv(T), atol=1e-12, rtol=0)
    p = torch.from_numpy(rng.normal(size=(5, 3)))
    torch.testing.assert_close(g.transform_points(g.invert_rigid(T), g.transform_points(T, p)), p)


def test_relative_pose_maps_camera_a_points_to_camera_b(rng):
    Ta = rigid(Rotation.random(random_state=3).as_matrix(), rng.normal(size=3))
    Tb = rigid(Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    world = torch.from_numpy(rng.normal(size=(6, 3)))
    T_b_a = g.relative_pose(Ta, Tb)
    torch.testing.assert_close(g.transform_points(T_b_a, g.transform_points(Ta, world)), g.transform_points(Tb, world))
    # The paper's R = (M1 M0^-1)[:3, :3].
    torch.testing.assert_close(T_b_a[:3, :3], (Tb @ torch.linalg.inv(Ta))[:3, :3])


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, 0.5, 2.0, math.pi - 1e-6, math.pi])
def test_rotation_angle_matches_scipy(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = Rotation.from_rotvec(axis * angle)
    ours = g.rotation_angle(torch.from_numpy(R.as_matrix())).item()
    assert ours == pytest.approx(R.magnitude(), abs=1e-6)


def test_rotation_distance_random_batch():
    Ra, Rb = Rotation.random(50, random_state=5), Rotation.random(50, random_state=6)
    ref = (Ra.inv() * Rb).magnitude()
    ours = g.rotation_distance(torch.from_numpy(Ra.as_matrix()), torch.from_numpy(Rb.as_matrix()))
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-9)


def test_rotation_angle_gradient_finite_at_identity():
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    # atan2(0, 1) has a finite gradient, unlike acos((tr - 1) / 2) at tr = 3.
    g.rotation_angle(R).backward()
    assert torch.isfinite(R.grad).all()


def test_look_at_opencv_axes():
    eye = torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)
    T = g.look_at(eye, torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    R = T[:3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
    assert torch.det(R).item() == pytest.approx(1.0)
    origin_cam = g.transform_points(T, torch.zeros(1, 3, dtype=torch.float64))[0]
    torch.testing.assert_close(origin_cam, torch.tensor([0, 0, 5.0], dtype=torch.float64))  # straight ahead
    up_cam = g.transform_points(T, torch.tensor([[0, 0, 1.0]], dtype=torch.float64))[0]
    assert up_cam[1] < 0  # world up appears up in the image: negative camera y
    # Camera at +x looking at the origin: world +y is to the camera's right.
    right_cam = g.transform_points(T, torch.tensor([[0, 1.0, 0]], dtype=torch.float64))[0]
    assert right_cam[0] > 0


def test_intrinsics_from_fov_closed_form():
    K = g.intrinsics_from_fov(90.0, 128, 64)
    assert K[0, 0].item() == pytest.approx(64.0)
    assert (K[0, 2].item(), K[1, 2].item()) == (63.5, 31.5)
    # A point on the edge of the horizontal field of view lands on the image border (-0.5).
    uv = g.project(torch.tensor([[-1.0, 0.0, 1.0]], dtype=torch.float64), K)
    assert uv[0, 0].item() == pytest.approx(-0.5)


def test_scale_and_crop_intrinsics_match_cv2_resize(rng):
    K = torch.from_numpy(random_K(rng))
    p = torch.tensor([[0.2, -0.1, 3.0]], dtype=torch.float64)
    uv = g.project(p, K)[0]
    # A crop shifts the pixel; a resize by s maps pixel centres as u' + 0.5 = s (u + 0.5).
    uv_crop = g.project(p, g.crop_intrinsics(K, 10, 20))[0]
    torch.testing.assert_close(uv_crop, uv - torch.tensor([10.0, 20.0], dtype=torch.float64))
    uv_scaled = g.project(p, g.scale_intrinsics(K, 0.5, 0.25))[0]
    torch.testing.assert_close(uv_scaled, (uv + 0.5) * torch.tensor([0.5, 0.25], dtype=torch.float64) - 0.5)
    # The same against cv2.resize of an image with one bright pixel (exact 2x downsample).
    img = np.zeros((64, 64), np.float32)
    img[20:22, 30:32] = 1.0  # a 2x2 block whose centre is at (30.5, 20.5)
    small = cv2.resize(img, (32, 32), interpolation=cv2.INTER_AREA)
    v, u = np.unravel_index(np.argmax(small), small.shape)
    K0 = torch.eye(3, dtype=torch.float64)
    c = g.project(torch.tensor([[30.5, 20.5, 1.0]], dtype=torch.float64), g.scale_intrinsics(K0, 0.5, 0.5))[0]
    assert (round(c[0].item()), round(c[1].item())) == (u, v)


def test_orientation_flag_from_projections():
    K = g.intrinsics_from_fov(20.0, 64, 64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    origin = torch.zeros(3, dtype=torch.float64)
    # Camera on the object's left side (-y) looking at it: the front (+x) appears on the right.
    left = g.look_at(torch.tensor([0.0, -7.0, 1.0], dtype=torch.float64), origin, up)
    right = g.look_at(torch.tensor([0.0, 7.0, 1.0], dtype=torch.float64), origin, up)
    assert g.orientation_flag(left, K).item() == 1.0
    assert g.orientation_flag(right, K).item() == 0.0


def test_procrustes_recovers_rigid_motion(rng):
    R = Rotation.random(4, random_state=7).as_matrix()
    T = torch.stack([rigid(R[i], rng.normal(size=3)) for i in range(4)])
    a = torch.from_numpy(rng.normal(size=(4, 10, 3)))
    b = g.transform_points(T, a)
    torch.testing.assert_close(g.procrustes(a, b), T, atol=1e-10, rtol=0)


def test_procrustes_reflection_fix_and_weights(rng):
    a = torch.from_numpy(rng.normal(size=(12, 3)))
    mirrored = a * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a reflection, not a rotation
    R = g.procrustes(a, mirrored)[:3, :3]
    assert torch.det(R).item() == pytest.approx(1.0)
    # Zero weights ignore outliers entirely.
    T = rigid(Rotation.random(random_state=8).as_matrix(), np.array([1.0, 2.0, 3.0]))
    b = g.transform_points(T, a)
    b[0] += 100.0
    w = torch.ones(12, dtype=torch.float64)
    w[0] = 0
    torch.testing.assert_close(g.procrustes(a, b, w), T, atol=1e-10, rtol=0)


def test_procrustes_matches_scipy_align_vectors(rng):
    a = rng.normal(size=(15, 3))
    b = Rotation.random(random_state=9).apply(a) + rng.normal(scale=0.05, size=(15, 3))
    ac, bc = a - a.mean(0), b - b.mean(0)
    ref, _ = Rotation.align_vectors(bc, ac)
    ours = g.procrustes(torch.from_numpy(a), torch.from_numpy(b))[:3, :3].numpy()
    np.testing.assert_allclose(ours, ref.as_matrix(), atol=1e-9)


def test_pixel_grid_convention():
    grid = g.pixel_grid(3, 4)
    assert grid.shape == (3, 4, 2)
    assert grid[2, 1].tolist() == [1.0, 2.0]  # grid[v, u] == (u, v)


def test_numpy_in_numpy_out_equals_torch(rng):
    """Every function takes numpy arrays (float64 out) and agrees with its torch call."""
    T = np.stack([rigid(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)).numpy() for i in range(3)])
    K = random_K(rng)
    pts = rng.normal(size=(3, 5, 3)) + [0, 0, 6]
    calls = [
        (g.transform_points, (T, pts)),
        (g.invert_rigid, (T,)),
        (g.relative_pose, (T[0], T[1])),
        (g.project, (pts, K)),
        (g.unproject, (pts[..., :2], pts[..., 2], K)),
        (g.rotation_distance, (T[:, :3, :3], np.ascontiguousarray(T[::-1, :3, :3]))),
        (g.rotation_angle, (T[::-1, :3, :3],)),  # negative strides are copied
        (g.procrustes, (pts[0], pts[1])),
        (g.scale_intrinsics, (K, 0.5, 2.0)),
        (g.crop_intrinsics, (K, 3.0, 4.0)),
        (g.orientation_flag, (T, K)),
        (g.camera_centers, (T,)),
        (g.vector_angle, (pts[0], pts[1])),
        (g.look_at, (pts[0, 0], np.zeros(3), np.array([0.0, 0.0, 1.0]))),
    ]
    for fn, args in calls:
        out = fn(*args)
        ref = fn(*(torch.tensor(a.copy()) if isinstance(a, np.ndarray) else a for a in args))
        assert isinstance(out, np.ndarray) and out.dtype == np.float64, fn.__name__
        np.testing.assert_allclose(out, ref.numpy(), rtol=0, atol=1e-12, err_msg=fn.__name__)
    read_only = pts.copy()
    read_only.flags.writeable = False
    np.testing.assert_allclose(g.transform_points(T, read_only), g.transform_points(T, pts))


def test_camera_centers_and_vector_angle_closed_forms(rng):
    R = Rotation.random(random_state=3).as_matrix()
    c = rng.normal(size=3)
    T = rigid(R, -R @ c).numpy()
    np.testing.assert_allclose(g.camera_centers(T), c, atol=1e-12)
    np.testing.assert_allclose(g.transform_points(T, c[None]), [[0.0, 0.0, 0.0]], atol=1e-12)
    a = np.array([1.0, 0.0, 0.0])
    for angle in (0.0, 1e-9, 0.3, math.pi / 2, math.pi - 1e-9, math.pi):
        b = 2.5 * np.array([math.cos(angle), math.sin(angle), 0.0])
        assert abs(float(g.vector_angle(a, b)) - angle) < 1e-15 + 1e-12 * angle
    assert float(g.vector_angle(a, np.zeros(3))) == 0.0


def test_depth_at_focal_keeps_relief_and_moves_distance(rng):
    """Closed form: an object seen through a wider lens (f2 = r f1) from r times nearer fills the
    crop as it did; a network that reports it at f1's distance with the right relief, moved by
    depth_at_focal, gives back the true points, so Procrustes gets the true rotation, where
    scaling every depth by r squashes the object and does not."""
    f1 = float(g.intrinsics_from_fov(20.0, 64, 64)[0, 0])
    K2 = g.intrinsics_from_fov(40.0, 64, 64)
    r = float(K2[0, 0]) / f1
    obj = torch.from_numpy(rng.uniform(-1, 1, (12, 3)) * np.array([1.0, 0.45, 0.3]))
    R = torch.from_numpy(Rotation.random(random_state=1).as_matrix())
    points = obj @ R.T + torch.tensor([0.0, 0.0, 7.0 * r], dtype=torch.float64)
    uv = g.project(points, K2)
    z = points[:, 2]
    z_net = z.mean() / r + (z - z.mean())  # the object at f1's distance, with its relief
    moved = g.depth_at_focal(z_net, r)
    torch.testing.assert_close(moved, z)
    torch.testing.assert_close(moved.mean(), r * z_net.mean())
    torch.testing.assert_close(moved - moved.mean(), z_net - z_net.mean())
    torch.testing.assert_close(g.unproject(uv, moved, K2), points)
    R_moved = g.procrustes(obj, g.unproject(uv, moved, K2))[:3, :3]
    R_scaled = g.procrustes(obj, g.unproject(uv, z_net * r, K2))[:3, :3]
    assert math.degrees(g.rotation_distance(R_moved, R)) < 1e-6
    assert math.degrees(g.rotation_distance(R_scaled, R)) > 2.0
    # Per-item ratios over a batch; the training lens (ratio 1) changes nothing; numpy in, numpy out.
    batch = np.stack([z_net.numpy(), z_net.numpy()])
    out = g.depth_at_focal(batch, np.array([1.0, r]))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out[0], batch[0])
    np.testing.assert_allclose(out[1], z.numpy())
    np.testing.assert_allclose(g.mean_focal(np.stack([K2.numpy()] * 2)), [float(K2[0, 0])] * 2)
