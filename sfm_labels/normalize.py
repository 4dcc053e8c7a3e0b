"""Fix SfM's similarity ambiguity: a world frame centred on the object, at training scale.

SfM recovers poses up to a similarity (rotation, translation, scale). Renders put the
object at the origin and the camera ``DEFAULT_CAMERA_DISTANCE`` away, so the SfM world
is mapped by ``X_new = s * R @ (X_old - centre)`` where

* ``centre`` is the object centre: the trimmed bounding-box centre of the object's
  well-tracked 3D points (object points: inside the masks in most of their views
  when masks are given; otherwise the points near where the cameras' optical axes
  converge, since a capture keeps the object in view),
* ``s`` makes the median camera-to-centre distance equal the training distance,
* ``R`` is a convenience rotation (z = the capture's up direction, x towards the first
  camera) so pictures are upright; the frame is not the canonical object frame.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from kpn_core.config import DEFAULT_CAMERA_DISTANCE
from kpn_core.geometry import ray_convergence

from .reconstruct import SparseModel

TRIM_PERCENT = 2.0  # the bounding box ignores this percentage of points on each side, per axis


@dataclass(frozen=True)
class Similarity:
    """``X_new = scale * R @ (X_old - centre)``."""

    scale: float
    R: np.ndarray  # (3, 3)
    centre: np.ndarray  # (3,) in the old frame

    def apply_points(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) old-frame points to the new frame."""
        return self.scale * (X - self.centre) @ self.R.T

    def apply_poses(self, cam_from_world: np.ndarray) -> np.ndarray:
        """(N, 4, 4) cam_from_world of the old world to that of the new one.

        The camera frame is scaled with the world, so projections are unchanged:
        ``R' = R_c R^T`` and ``t' = s (R_c centre + t_c)``.
        """
        out = np.array(cam_from_world, dtype=np.float64, copy=True)
        Rc, tc = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
        out[:, :3, :3] = Rc @ self.R.T
        out[:, :3, 3] = self.scale * (np.einsum("nij,j->ni", Rc, self.centre) + tc)
        return out


def well_tracked(model: SparseModel, min_track: int = 3, max_error_px: float = 2.0) -> np.ndarray:
    """(P,) bool: points seen in at least ``min_track`` views with a small reprojection error."""
    return (model.track_length >= min_track) & (model.point_error <= max_error_px)


def trimmed_box_centre(X: np.ndarray, percent: float = TRIM_PERCENT) -> np.ndarray:
    """Centre of the per-axis percentile box of (N, 3) points."""
    lo, hi = np.percentile(X, [percent, 100.0 - percent], axis=0)
    return (lo + hi) / 2.0


def mask_object_points(model: SparseModel, masks: dict[str, np.ndarray], min_inside: float = 0.5) -> np.ndarray:
    """(P,) bool: points observed inside the object mask in at least ``min_inside`` of their views.

    Args:
        masks: per image name, (H, W) bool mask of the staged image.
    """
    inside = np.zeros(len(model.points))
    seen = np.zeros(len(model.points))
    for name in model.names:
        m = masks[name]
        uv = np.rint(model.obs_uv[name]).astype(np.int64)
        u, v = uv[:, 0].clip(0, m.shape[1] - 1), uv[:, 1].clip(0, m.shape[0] - 1)
        np.add.at(inside, model.obs_point[name], m[v, u])
        np.add.at(seen, model.obs_point[name], 1.0)
    return (seen > 0) & (inside >= min_inside * seen.clip(min=1))


def scene_object_points(model: SparseModel, candidates: np.ndarray, radius_factor: float = 0.8) -> np.ndarray:
    """(P,) bool: the candidate points that belong to the object the cameras look at.

    Without masks the object is taken to be what the capture kept in view: the points
    within a sphere around the convergence point of the optical axes (or the
    candidates' median when the axes are nearly parallel), of radius
    ``radius_factor`` times the half-width of the field of view at the median camera
    distance. The sphere is not re-centred on its points: their density follows
    visibility (the side the cameras saw), which would drag it towards the cameras.
    Background right next to the object (the floor under it) stays in.
    """
    X = model.points
    centers = model.centers
    axes = model.cam_from_world[:, 2, :3]  # each camera's viewing direction (row 3 of R)
    c0, cond = ray_convergence(centers, axes)
    if cond < 1e-3 or not np.all(np.isfinite(c0)):
        c0 = np.median(X[candidates], axis=0)
    cam = model.camera
    half_fov = max(cam.width, cam.height) / (2.0 * cam.focal)  # tan of the half field of view
    d_cam = float(np.median(np.linalg.norm(centers - c0, axis=1)))
    r = np.linalg.norm(X - c0, axis=1)
    radius = radius_factor * half_fov * d_cam
    keep = candidates & (r <= radius)
    while keep.sum() < 10 and radius < d_cam:  # a sparse object: widen the sphere
        radius *= 1.5
        keep = candidates & (r <= radius)
    return keep


def up_direction(centers: np.ndarray, cam_from_world: np.ndarray, planar: float = 0.1) -> np.ndarray:
    """World 'up' of a capture as a unit vector.

    The cameras' mean up axis (OpenCV: -y) is biased towards the object when they
    look down at it, so when the camera centres lie close to a plane (an orbit: the
    smallest spread is below ``planar`` times the middle one) that plane's normal is
    used instead, with the sign of the mean up axis.
    """
    up = -cam_from_world[:, 1, :3].mean(axis=0)
    up = up / max(np.linalg.norm(up), 1e-12)
    if len(centers) >= 3:
        sv, vecs = np.linalg.eigh(np.cov((centers - centers.mean(0)).T))
        if sv[0] < planar * sv[1]:
            n = vecs[:, 0]
            up = n if n @ up >= 0 else -n
    return up


def similarity_for(model: SparseModel, centre: np.ndarray, distance: float = DEFAULT_CAMERA_DISTANCE) -> Similarity:
    """The normalizing similarity for a given object centre (see the module docstring)."""
    centers = model.centers
    scale = distance / float(np.median(np.linalg.norm(centers - centre, axis=1)))
    z = up_direction(centers, model.cam_from_world)
    x = centers[0] - centre
    x = x - (x @ z) * z
    if np.linalg.norm(x) < 1e-9:  # first camera straight above the object: any horizontal x
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return Similarity(scale, np.stack([x, y, z]), np.asarray(centre, dtype=np.float64))


def normalize(
    model: SparseModel, masks: dict[str, np.ndarray] | None = None, distance: float = DEFAULT_CAMERA_DISTANCE
) -> tuple[SparseModel, Similarity, np.ndarray]:
    """Centre the world on the object and scale it to the training camera distance.

    Args:
        model: the reconstruction.
        masks: optional per-image (H, W) bool object masks of the staged images.
        distance: the median camera-to-object distance after normalization.
    Returns:
        (normalized model, the similarity applied, (P,) bool object-point selection).
    Raises:
        ValueError: when no object points can be found.
    """
    good = well_tracked(model)
    if good.sum() < 10:
        good = np.isfinite(model.point_error)
    obj = good & mask_object_points(model, masks) if masks is not None else scene_object_points(model, good)
    if obj.sum() < 5:
        raise ValueError(f"only {int(obj.sum())} 3D points on the object: cannot locate it")
    sim = similarity_for(model, trimmed_box_centre(model.points[obj]), distance)
    out = dataclasses.replace(
        model, cam_from_world=sim.apply_poses(model.cam_from_world), points=sim.apply_points(model.points)
    )
    return out, sim, obj

