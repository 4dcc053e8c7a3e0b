"""Reference object motion from depth images, to check SfM on real RGB-D sequences.

Not used by ``sfm-labels build``: this is the independent reference the benchmark and
the tests compare SfM's relative poses against, for an object moved in front of a
fixed RGB-D camera (e.g. ViSP's ``mbt-depth/castel`` sequence, benchmarks/castel.py).

* :func:`backproject`: a depth image to a point cloud in the depth camera's frame
  (OpenCV axes: x right, y down, z forward; metres).
* :func:`static_background`: pixels whose depth stays put over the whole sequence
  (the background, for a fixed camera); everything else valid is the moving object.
* :func:`icp`: rigid point-to-plane ICP in numpy/SciPy, trimmed (far correspondences
  dropped), returning ``T`` with ``X_b = R X_a + t`` for the object's points.
* :func:`object_motion`: chains consecutive ICP estimates and refines every pair
  directly, giving ``T_b_a`` (4, 4) per pair in the colour camera's frame, the same
  quantity as ``cam_from_world_b @ inv(cam_from_world_a)`` of an SfM model in which
  the object is the world.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None, step: int = 1) -> np.ndarray:
    """Points of a depth image in its camera's frame.

    Args:
        depth_m: (H, W) depth in metres along z (0 = invalid).
        K: (3, 3) intrinsics of the depth camera (pixel centres at integers).
        mask: optional (H, W) bool; only these pixels.
        step: take every ``step``-th pixel in each direction.
    Returns:
        (P, 3) float64 points.
    """
    h, w = depth_m.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = depth_m[::step, ::step].astype(np.float64)
    ok = z > 0
    if mask is not None:
        ok &= mask[::step, ::step]
    u, v, z = u[ok], v[ok], z[ok]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def static_background(depths_m: np.ndarray, tol_m: float = 0.004, min_valid: float = 0.5) -> np.ndarray:
    """Pixels whose depth does not change over a fixed-camera sequence.

    Args:
        depths_m: (T, H, W) depth images in metres (0 = invalid).
        tol_m: a pixel is static when every valid depth is within this of its median.
        min_valid: ... and it is valid in at least this fraction of the frames.
    Returns:
        (H, W) bool, True for the static background.
    """
    valid = depths_m > 0
    d = np.where(valid, depths_m, np.nan)
    med = np.nanmedian(d, axis=0)
    dev = np.nanmax(np.abs(d - med[None]), axis=0)
    return (valid.mean(axis=0) >= min_valid) & (dev <= tol_m)


def normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """(P, 3) unit normals by PCA of each point's ``k`` nearest neighbours (sign arbitrary)."""
    tree = cKDTree(points)
    _, idx = tree.query(points, k=min(k, len(points)))
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def _rigid_from_small(x: np.ndarray) -> np.ndarray:
    """4x4 transform of a rotation vector x[:3] (Rodrigues) and translation x[3:]."""
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(x[:3].reshape(3, 1))[0]
    T[:3, 3] = x[3:]
    return T


def icp(
    src: np.ndarray,
    dst: np.ndarray,
    init: np.ndarray | None = None,
    iterations: int = 40,
    max_dist_m: float = 0.01,
    dst_normals: np.ndarray | None = None,
    tol: float = 1e-7,
) -> tuple[np.ndarray, dict]:
    """Rigid point-to-plane ICP: the ``T`` that maps ``src`` onto ``dst``.

    Each iteration pairs every transformed source point with its nearest destination
    point, drops pairs farther than ``max_dist_m`` (and than 3x the median distance),
    and solves the linearized point-to-plane least squares (Low 2004).

    Args:
        src: (P, 3), dst: (Q, 3) points (metres).
        init: (4, 4) starting transform (default identity).
        dst_normals: (Q, 3) normals of ``dst`` (computed when None).
    Returns:
        (T (4, 4) with ``dst ~ T[:3, :3] @ src + T[:3, 3]``, info with ``rmse_m``
        (point-to-plane, inliers), ``inlier_fraction`` and ``iterations``).
    """
    T = np.eye(4) if init is None else init.copy()
    n = normals(dst) if dst_normals is None else dst_normals
    tree = cKDTree(dst)
    info = {"rmse_m": float("inf"), "inlier_fraction": 0.0, "iterations": 0}
    for it in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        dist, j = tree.query(p, distance_upper_bound=max_dist_m)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        ok &= dist <= 3.0 * np.median(dist[ok]) + 1e-6
        p, q, nq = p[ok], dst[j[ok]], n[j[ok]]
        r = np.einsum("pi,pi->p", q - p, nq)
        A = np.concatenate([np.cross(p, nq), nq], axis=1)  # d(n.(Rp + t))/d(omega, t)
        x, *_ = np.linalg.lstsq(A, r, rcond=None)
        T = _rigid_from_small(x) @ T
        info = {"rmse_m": float(np.sqrt(np.mean((r - A @ x) ** 2))), "inlier_fraction": float(ok.mean()),
                "iterations": it + 1}
        if np.linalg.norm(x) < tol:
            break
    return T, info


def object_motion(
    clouds: list[np.ndarray],
    pairs: list[tuple[int, int]],
    color_from_depth: np.ndarray | None = None,
    max_dist_m: float = 0.01,
) -> tuple[dict[tuple[int, int], np.ndarray], dict[tuple[int, int], dict]]:
    """Relative motion of the object between frames, from its depth point clouds.

    Consecutive frames are registered first (identity start), then each requested pair
    (a, b) is refined directly, starting from the chained consecutive estimates.

    Args:
        clouds: per frame, (P_t, 3) object points in the depth camera's frame.
        pairs: (a, b) frame indices.
        color_from_depth: (4, 4) transform from depth-camera to colour-camera
            coordinates; the motions are expressed in the colour camera (default identity).
    Returns:
        ({(a, b): T_b_a (4, 4)}, with ``X_b = T_b_a X_a`` in colour-camera coordinates,
        {(a, b): ICP info}).
    """
    ns = [normals(c) for c in clouds]
    chain = [np.eye(4)]  # T_t_0
    for t in range(1, len(clouds)):
        T, _ = icp(clouds[t - 1], clouds[t], dst_normals=ns[t], max_dist_m=max_dist_m)
        chain.append(T @ chain[-1])
    C = np.eye(4) if color_from_depth is None else color_from_depth
    C_inv = np.linalg.inv(C)
    out, infos = {}, {}
    for a, b in pairs:
        init = chain[b] @ np.linalg.inv(chain[a])
        T, info = icp(clouds[a], clouds[b], init=init, dst_normals=ns[b], max_dist_m=max_dist_m)
        out[(a, b)] = C @ T @ C_inv
        infos[(a, b)] = info
    return out, infos
