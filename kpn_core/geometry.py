"""Camera and rigid-body geometry: small, pure, batched torch functions.

Conventions (the only ones in the project, see docs/conventions.md):

* Camera frame: OpenCV. x right, y down, z forward (depth is positive in front).
* Pixels: (u, v) = (column, row); the centre of the top-left pixel is (0, 0), as
  in ``cv2.projectPoints``. An image of width W spans u in [-0.5, W - 0.5].
* Rigid transforms are 4x4 homogeneous matrices named ``T_dst_src`` (or
  ``dst_from_src``): ``x_dst = T_dst_src @ x_src``. ``cam_from_world`` maps world
  points into a camera frame.
* Rotation angles are in radians unless a name ends in ``_deg``.

Every function broadcasts over leading batch dimensions ``*`` and takes torch tensors
or numpy arrays: given numpy arrays, it computes in float64 and returns numpy arrays
(``_numpy_io``), so numpy code (rendering, SfM, ROS messages) uses these functions
instead of copies. The Procrustes fit and the geodesic angle are written here rather
than taken from a library (roma, pytorch3d): measured on this project, they are faster
and more accurate near 0 and 180 degrees.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

F = TypeVar("F", bound=Callable)


def _numpy_io(fn: F) -> F:
    """Let ``fn`` take numpy arrays: they become float64 tensors, and the result a numpy array.

    Calls without numpy arguments go straight to ``fn`` (tensors in, tensors out).
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in (*args, *kwargs.values())):
            return fn(*args, **kwargs)

        def to_torch(a):
            if not isinstance(a, np.ndarray):
                return a
            a = np.ascontiguousarray(a, dtype=np.float64)  # torch takes no negative strides
            return torch.from_numpy(a if a.flags.writeable else a.copy())  # and warns on read-only memory

        out = fn(*map(to_torch, args), **{k: to_torch(v) for k, v in kwargs.items()})
        return out.numpy()

    return wrapper  # type: ignore[return-value]


@_numpy_io
def transform_points(T_b_a: Tensor, points_a: Tensor) -> Tensor:
    """Apply a rigid (or any affine) transform to points.

    Args:
        T_b_a: (*, 4, 4) transform from frame a to frame b.
        points_a: (*, N, 3) points in frame a.
    Returns:
        (*, N, 3) the same points in frame b.
    """
    R = T_b_a[..., :3, :3]
    t = T_b_a[..., :3, 3]
    return points_a @ R.transpose(-1, -2) + t.unsqueeze(-2)


@_numpy_io
def invert_rigid(T_b_a: Tensor) -> Tensor:
    """Invert a rigid transform exactly using R^T (no general matrix inverse).

    Args:
        T_b_a: (*, 4, 4) rigid transform.
    Returns:
        (*, 4, 4) T_a_b.
    """
    R = T_b_a[..., :3, :3]
    t = T_b_a[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T_b_a)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


@_numpy_io
def relative_pose(cam_from_world_a: Tensor, cam_from_world_b: Tensor) -> Tensor:
    """Transform taking points from camera a's frame to camera b's frame.

    ``T_b_a = cam_from_world_b @ inv(cam_from_world_a)``; its rotation block is the
    paper's relative rotation ``R = (M1 M0^-1)[:3, :3]``.

    Args:
        cam_from_world_a: (*, 4, 4).
        cam_from_world_b: (*, 4, 4).
    Returns:
        (*, 4, 4) T_b_a.
    """
    return cam_from_world_b @ invert_rigid(cam_from_world_a)


@_numpy_io
def project(points_cam: Tensor, K: Tensor, eps: float | Tensor = 1e-6) -> Tensor:
    """Pinhole projection of camera-frame points to pixels (no distortion).

    Args:
        points_cam: (*, N, 3) points in the camera frame (z > 0 in front).
        K: (*, 3, 3) intrinsics in pixels.
        eps: depths are clamped to at least ``eps`` so points on or behind the
            image plane give large but finite coordinates; a tensor broadcasts
            against the depths, shape (*, N, 1).
    Returns:
        (*, N, 2) pixel coordinates (u, v).
    """
    z = points_cam[..., 2:3].clamp(min=eps)
    xy = points_cam[..., :2] / z
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy, s = K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    u = fx.unsqueeze(-1) * xy[..., 0] + s.unsqueeze(-1) * xy[..., 1] + cx.unsqueeze(-1)
    v = fy.unsqueeze(-1) * xy[..., 1] + cy.unsqueeze(-1)
    return torch.stack([u, v], dim=-1)


@_numpy_io
def unproject(uv: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Lift pixels with depth (z, not ray length) to camera-frame points.

    Args:
        uv: (*, N, 2) pixel coordinates.
        depth: (*, N) z coordinate of each point in the camera frame.
        K: (*, 3, 3) intrinsics in pixels.
    Returns:
        (*, N, 3) points with ``project(points, K) == uv`` and ``points[..., 2] == depth``.
    """
    fx, fy = K[..., 0, 0].unsqueeze(-1), K[..., 1, 1].unsqueeze(-1)
    cx, cy, s = K[..., 0, 2].unsqueeze(-1), K[..., 1, 2].unsqueeze(-1), K[..., 0, 1].unsqueeze(-1)
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return torch.stack([x * depth, y * depth, depth], dim=-1)


@_numpy_io
def rotation_angle(R: Tensor) -> Tensor:
    """Geodesic angle of rotation matrices, stable for all angles in [0, pi].

    Uses ``atan2(|axis * sin|, cos)`` from the skew and trace parts, which stays
    accurate near 0 and pi where ``acos((tr - 1) / 2)`` loses precision.

    Args:
        R: (*, 3, 3) rotation matrices.
    Returns:
        (*,) angles in radians.
    """
    cos = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0
    skew = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )
    sin = torch.linalg.vector_norm(skew, dim=-1) / 2.0
    return torch.atan2(sin, cos)


@_numpy_io
def rotation_distance(R_a: Tensor, R_b: Tensor) -> Tensor:
    """Angle of the rotation taking R_a to R_b: ``rotation_angle(R_a^T R_b)``.

    Args:
        R_a, R_b: (*, 3, 3).
    Returns:
        (*,) radians in [0, pi].
    """
    return rotation_angle(R_a.transpose(-1, -2) @ R_b)


@_numpy_io
def vector_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle between vectors, ``atan2(|a x b|, a . b)``: accurate near 0 and pi, where ``acos`` is not.

    Args:
        a, b: (*, 3); zero vectors give angle 0.
    Returns:
        (*,) radians in [0, pi].
    """
    return torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(a, b), dim=-1), (a * b).sum(-1))


@_numpy_io
def camera_centers(cam_from_world: Tensor) -> Tensor:
    """World position of each camera, ``-R^T t``.

    Args:
        cam_from_world: (*, 4, 4).
    Returns:
        (*, 3).
    """
    R, t = cam_from_world[..., :3, :3], cam_from_world[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t).squeeze(-1)


@_numpy_io
def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """cam_from_world of an OpenCV camera at ``eye`` looking at ``target``.

    The camera's y axis (image down) points away from ``up``, so ``up`` appears
    upward in the image. ``up`` must not be parallel to the viewing direction.

    Args:
        eye, target, up: (*, 3) in world coordinates.
    Returns:
        (*, 4, 4) cam_from_world.
    """
    z = target - eye
    z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    x = torch.linalg.cross(-up, z)  # right = down x forward (x = y cross z in a right-handed frame)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], dim=-2)  # rows are the camera axes in world coordinates
    T = torch.zeros(eye.shape[:-1] + (4, 4), dtype=eye.dtype, device=eye.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    T[..., 3, 3] = 1.0
    return T


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> Tensor:
    """Pixel-centre coordinates of an image.

    Returns:
        (H, W, 2) with ``grid[v, u] == (u, v)``.
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> Tensor:
    """Square-pixel pinhole K with the given horizontal field of view, centred.

    Returns:
        (3, 3) float64 K with ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2`` (the image
        centre under the pixel-centre convention above).
    """
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return torch.tensor(
        [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64
    )


@_numpy_io
def mean_focal(K: Tensor) -> Tensor:
    """Geometric mean of fx and fy: (*, 3, 3) -> (*,)."""
    return (K[..., 0, 0] * K[..., 1, 1]).sqrt()


@_numpy_io
def depth_at_focal(depth: Tensor, focal_ratio: Tensor | float) -> Tensor:
    """A network's keypoint depths moved to a lens of another focal length.

    A network judges the object's distance from its apparent size under the focal
    length it was trained with, ``f_train``. Through a lens of focal length ``f`` the
    same pixels show the object at ``f / f_train`` times that distance, but the object
    is as large as ever: its relief (each point's depth about their mean) stays as
    predicted. With ``r = f / f_train``::

        z' = r * mean(z) + (z - mean(z))

    Scaling every depth by ``r`` instead would scale the lifted points uniformly, which
    leaves every rotation from them unchanged and squashes (``r < 1``) or stretches the
    object's depth against its width.

    Args:
        depth: (*, N) depths of N keypoints.
        focal_ratio: ``f / f_train``, a float or (*,).
    Returns:
        (*, N) depths; equal to ``depth`` where ``focal_ratio`` is 1.
    """
    r = torch.as_tensor(focal_ratio, dtype=depth.dtype, device=depth.device)
    centre = depth.mean(dim=-1, keepdim=True)
    return depth + (r.unsqueeze(-1) - 1) * centre


@_numpy_io
def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics of an image resized by factors (sx, sy) (new size = old * s).

    Pixel centres map as ``u' + 0.5 = sx * (u + 0.5)``.

    Args:
        K: (*, 3, 3).
    Returns:
        (*, 3, 3).
    """
    S = [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]]
    return torch.tensor(S, dtype=K.dtype, device=K.device) @ K


@_numpy_io
def crop_intrinsics(K: Tensor, x0: float, y0: float) -> Tensor:
    """Intrinsics of the crop whose top-left pixel is (x0, y0) in the original image.

    Args:
        K: (*, 3, 3).
    Returns:
        (*, 3, 3) with the principal point shifted by (-x0, -y0).
    """
    out = K.clone()
    out[..., 0, 2] = K[..., 0, 2] - x0
    out[..., 1, 2] = K[..., 1, 2] - y0
    return out


def orientation_points(dtype=torch.float32, device=None) -> Tensor:
    """Object-frame points whose projections define the orientation flag.

    Returns:
        (2, 3): the front point (+1, 0, 0) and the back point (-1, 0, 0).
    """
    return torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=dtype, device=device)


@_numpy_io
def orientation_flag(cam_from_object: Tensor, K: Tensor) -> Tensor:
    """The paper's orientation flag: 1 where the object's front projects right of its back.

    Computed from the projections of (+1, 0, 0) and (-1, 0, 0), never from a
    single matrix entry (a bug of earlier ports).

    Args:
        cam_from_object: (*, 4, 4).
        K: (*, 3, 3).
    Returns:
        (*,) float tensor of 0.0 / 1.0.
    """
    pts = orientation_points(cam_from_object.dtype, cam_from_object.device)
    uv = project(transform_points(cam_from_object, pts), K)
    return (uv[..., 0, 0] > uv[..., 1, 0]).to(cam_from_object.dtype)


@_numpy_io
def procrustes(points_a: Tensor, points_b: Tensor, weights: Tensor | None = None) -> Tensor:
    """Least-squares rigid transform aligning two corresponding point sets (Kabsch/Umeyama).

    Finds ``T_b_a`` minimising ``sum_i w_i ||R a_i + t - b_i||^2`` with ``det(R) = +1``
    (the determinant fix flips the axis of the smallest singular value). The 3x3 SVD
    runs in float64: its backward pass divides by differences of singular values, and
    float32 turns near-degenerate sets into NaN gradients. Callers that differentiate
    through this should keep point sets non-degenerate (e.g. the paper's pose noise).

    Args:
        points_a: (*, N, 3).
        points_b: (*, N, 3) corresponding points.
        weights: optional (*, N) non-negative weights.
    Returns:
        (*, 4, 4) T_b_a in the dtype of ``points_a``.
    """
    dtype = points_a.dtype
    a, b = points_a.double(), points_b.double()
    w = torch.ones(a.shape[:-1], dtype=a.dtype, device=a.device) if weights is None else weights.double()
    w = (w / w.sum(dim=-1, keepdim=True).clamp(min=1e-12)).unsqueeze(-1)  # (*, N, 1)
    ca, cb = (w * a).sum(dim=-2, keepdim=True), (w * b).sum(dim=-2, keepdim=True)
    cov = ((b - cb) * w).transpose(-1, -2) @ (a - ca)  # (*, 3, 3) = sum w (b - cb)(a - ca)^T
    U, _, Vh = torch.linalg.svd(cov)
    d = torch.det(U @ Vh).sign()
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = U @ D @ Vh
    t = cb.squeeze(-2) - (R @ ca.squeeze(-2).unsqueeze(-1)).squeeze(-1)
    T = torch.zeros(a.shape[:-2] + (4, 4), dtype=a.dtype, device=a.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T.to(dtype)


def ray_convergence(centers: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares point closest to a set of rays (the cameras' optical axes).

    Minimises ``sum_i |(I - d_i d_i^T)(x - c_i)|^2``.

    Args:
        centers: (N, 3) ray origins; directions: (N, 3) unit directions.
    Returns:
        (point (3,), conditioning): conditioning is the smallest eigenvalue of the
        normal matrix over N, in [0, 2/3]; near 0 the rays are (nearly) parallel.
    """
    P = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]  # (N, 3, 3)
    A, b = P.sum(0), np.einsum("nij,nj->i", P, centers)
    return np.linalg.lstsq(A, b, rcond=None)[0], float(np.linalg.eigvalsh(A)[0] / len(centers))
