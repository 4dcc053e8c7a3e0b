"""The keypoint template and the object's pose from one image.

KeypointNet's keypoints are ordered and object-centric: keypoint i lands on the same
part of every instance of the category. Their mean object-frame positions over
training views with known poses form a *template* (N, 3), in the canonical object
frame (kpn_core.geometry: +x front, +z up, longest side 2). One image's camera-frame
keypoints then give the object's pose in that camera by Procrustes:

    points_cam ~ R template + t,   cam_from_object = [R | t]

so a single view yields a 6-DoF pose, not only a relative one between two views.
The template is a per-keypoint median over views (robust to the views whose flag
or keypoints went wrong) and is stored in the model file's info as
``keypoint_template``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from .geometry import invert_rigid, procrustes, transform_points

TEMPLATE_KEY = "keypoint_template"


def object_frame_points(points_cam: Tensor, cam_from_object: Tensor) -> Tensor:
    """Camera-frame keypoints mapped to the object frame.

    Args:
        points_cam: (*, N, 3); cam_from_object: (*, 4, 4).
    Returns:
        (*, N, 3) object-frame points.
    """
    return transform_points(invert_rigid(cam_from_object), points_cam)


def keypoint_template(points_obj: Tensor) -> Tensor:
    """The template: per-keypoint, per-coordinate median of object-frame keypoints.

    Args:
        points_obj: (V, N, 3) keypoints of V views in the object frame.
    Returns:
        (N, 3) template.
    """
    if points_obj.ndim != 3 or points_obj.shape[-1] != 3 or len(points_obj) == 0:
        raise ValueError(f"keypoint_template needs (V, N, 3) points with V >= 1, got {tuple(points_obj.shape)}")
    return points_obj.median(dim=0).values


def object_pose(points_cam: Tensor, template: Tensor) -> tuple[Tensor, Tensor]:
    """Object pose in the camera frame from one view's keypoints (rigid Procrustes).

    Args:
        points_cam: (*, N, 3) camera-frame keypoints (OpenCV convention).
        template: (N, 3) object-frame template.
    Returns:
        (cam_from_object (*, 4, 4), residual RMS (*,)): the root mean squared distance
        ``||R template_i + t - points_i||`` after alignment, in the units of the points.
    """
    tmpl = template.to(points_cam.dtype).expand_as(points_cam)
    T = procrustes(tmpl, points_cam)
    residual = transform_points(T, tmpl) - points_cam
    rms = residual.square().sum(-1).mean(-1).sqrt()
    return T, rms


@torch.no_grad()
def template_from_views(
    model,
    dataset,
    view_ids: list[str] | None = None,
    size: int | None = None,
    max_views: int = 512,
    batch_size: int = 32,
    device: str | torch.device = "cpu",
) -> Tensor:
    """The keypoint template of a trained network over views with known poses.

    The keypoint network is given each view's TRUE orientation flag (the template
    describes the keypoints as they are when the flag is right), in eval mode.

    Args:
        model: a KeypointNet.
        dataset: a kpn_core.dataset.Dataset whose world frame is the canonical object frame.
        view_ids: the views to use (default: all), of which ``max_views`` evenly spaced ones.
        size: network input side (default: the model's).
    Returns:
        (N, 3) float64 template.
    """
    from .data import load_view
    from .geometry import orientation_flag, unproject

    if not dataset.canonical_frame:
        raise ValueError("a keypoint template needs views in the canonical object frame (rendered data)")
    from .metrics import spaced_indices

    ids = list(dataset.views) if view_ids is None else list(view_ids)
    ids = [ids[i] for i in spaced_indices(len(ids), max_views)]
    size = size or model.cfg.image_size
    was_training = model.training
    model.eval()
    points = []
    for start in range(0, len(ids), batch_size):
        views = [load_view(dataset.views[v], size) for v in ids[start : start + batch_size]]
        images = torch.stack([v["image"] for v in views]).to(device)
        K = torch.stack([v["K"] for v in views]).double().to(device)
        T = torch.stack([v["cam_from_world"] for v in views]).double().to(device)
        flag = orientation_flag(T, K).float()
        out = model.keypoints(images, flag)
        cam = unproject(out["uv"].double(), out["z"].double(), K)
        points.append(object_frame_points(cam, T).cpu())
    model.train(was_training)
    return keypoint_template(torch.cat(points))


def template_to_info(template: Tensor) -> dict[str, Any]:
    """The model-file info entry for a template (plain lists, JSON-ready)."""
    return {TEMPLATE_KEY: np.round(template.double().cpu().numpy(), 6).tolist()}


def template_from_info(info: dict[str, Any], num_keypoints: int) -> Tensor | None:
    """The template stored in a model file's info, or None for a file without one.

    Raises:
        ValueError: a template of the wrong shape or with non-finite values.
    """
    raw = info.get(TEMPLATE_KEY)
    if raw is None:
        return None
    t = torch.as_tensor(np.asarray(raw, dtype=np.float64))
    if t.shape != (num_keypoints, 3) or not torch.isfinite(t).all():
        raise ValueError(
            f"model info {TEMPLATE_KEY!r}: expected {num_keypoints} finite 3D points, got shape {tuple(t.shape)}"
        )
    return t


__all__ = [
    "TEMPLATE_KEY",
    "keypoint_template",
    "object_frame_points",
    "object_pose",
    "template_from_info",
    "template_from_views",
    "template_to_info",
]
