"""An object frame for SfM labels, voted by a model's O-Net: orientation flags without a canonical frame.

SfM labels (sfm-labels build) know every view's camera in one arbitrary world frame per
sequence, but not where the object's front is, so they give no orientation flags and
fine-tuning cannot train the O-Net. The flag of a view is a function of one unknown
per sequence, the front direction ``d`` in the world frame (kpn_core.geometry.orientation_flag:
1 where ``centre + d`` projects right of ``centre - d``). The O-Net of the model being
fine-tuned predicts a flag for every view; it is wrong on some views of a new camera, but
right on most, and the ``d`` that agrees with most of them is the front the model itself
would choose. Re-expressing the sequence in a frame with +x along that ``d`` turns the
SfM labels into labels with flags that agree with each other across all views, which the
O-Net and the keypoint network can then be trained on.

Conventions: OpenCV cameras (docs/conventions.md); ``cam_from_world`` (N, 4, 4);
object units as the model's (the front/back points at +-1 along x).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass

import numpy as np
import torch

from .dataset import Dataset, load_dataset
from .dataset_writer import DatasetWriter, view_record
from .geometry import camera_centers, project, ray_convergence, transform_points

DIRECTIONS = 4096  # candidate front directions (a Fibonacci sphere): ~3.2 degrees apart


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def flags_for_directions(cam_from_world: np.ndarray, K: np.ndarray, centre: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(N, M) bool: the orientation flag of each view if the object's front were ``dirs[m]``.

    Args:
        cam_from_world: (N, 4, 4); K: (N, 3, 3); centre: (3,) object centre (world);
        dirs: (M, 3) unit front directions (world).
    """
    front, back = centre + dirs, centre - dirs  # (M, 3) each
    u = [project(transform_points(cam_from_world, p), K)[..., 0] for p in (front, back)]  # (N, M) each
    return u[0] > u[1]


@dataclass(frozen=True)
class Vote:
    """The front direction of one sequence and how many of the O-Net's flags agree with it."""

    front: np.ndarray  # (3,) unit, world frame
    centre: np.ndarray  # (3,) world frame
    agreement: float  # share of the views whose O-Net flag the voted front reproduces
    views: int


def vote_front(cam_from_world: np.ndarray, K: np.ndarray, flags: np.ndarray, directions: int = DIRECTIONS) -> Vote:
    """The front direction that reproduces the most O-Net flags of one sequence.

    The object centre is where the optical axes meet (least squares): the cameras look
    at the object. Between a direction and its opposite, which give opposite flags, the
    one agreeing with the majority wins.

    Args:
        cam_from_world: (N, 4, 4) cameras of one sequence; K: (N, 3, 3);
        flags: (N,) the O-Net's 0/1 flags.
    """
    cam_from_world, K = np.asarray(cam_from_world, np.float64), np.asarray(K, np.float64)
    centers = camera_centers(cam_from_world)
    axes = cam_from_world[:, 2, :3]  # each camera's +z (viewing direction) in the world frame
    centre, _ = ray_convergence(centers, axes)
    dirs = fibonacci_sphere(directions)
    flags = np.asarray(flags, bool)
    agree = (flags_for_directions(cam_from_world, K, centre, dirs) == flags[:, None]).mean(axis=0)
    # Every direction of the best region reproduces the same flags; its centroid is the
    # estimate farthest from the region's edges, where views start to disagree.
    best = dirs[agree >= agree.max() - 1e-12]
    front = best.mean(axis=0)
    front /= max(float(np.linalg.norm(front)), 1e-12)
    agreement = float((flags_for_directions(cam_from_world, K, centre, front[None])[:, 0] == flags).mean())
    if agreement < agree.max():  # the best directions form separate regions: keep one of them
        front, agreement = best[0], float(agree.max())
    return Vote(front=front, centre=centre, agreement=agreement, views=len(flags))


def world_from_voted(vote: Vote, cam_from_world: np.ndarray) -> np.ndarray:
    """(4, 4) the voted object frame in the world: +x the front, +z the cameras' mean up, origin the centre."""
    x = vote.front / np.linalg.norm(vote.front)
    up = -np.asarray(cam_from_world, np.float64)[:, 1, :3].mean(axis=0)  # OpenCV: -y is up in the image
    z = up - (up @ x) * x
    if np.linalg.norm(z) < 1e-6:  # looking along the front from above: any perpendicular
        z = np.cross(x, [1.0, 0.0, 0.0] if abs(x[0]) < 0.9 else [0.0, 1.0, 0.0])
    z /= np.linalg.norm(z)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = vote.centre
    return T


def onet_flags(model_path: str | os.PathLike, data: Dataset, batch_size: int = 32) -> dict[str, int]:
    """View id -> the model's O-Net flag (0/1), on the images as the model sees them."""
    from .checkpoint import load_model
    from .eval import predict_views

    model, _ = load_model(model_path)
    if model.onet is None:
        raise ValueError(f"{model_path}: the model has no O-Net to vote with")
    model.eval()
    ids = sorted(data.views)
    with torch.no_grad():
        preds = predict_views(model, data, ids, model.cfg.image_size, batch_size, progress=False)
    return {v: int(f) for v, f in zip(ids, preds.flag, strict=True)}


def write_voted_dataset(
    model_path: str | os.PathLike, src: str | os.PathLike, out: str | os.PathLike, directions: int = DIRECTIONS
) -> dict[str, Vote]:
    """Copy a dataset with each object's world frame replaced by its voted object frame.

    Relative poses are unchanged (every view of an object gets the same change of world
    frame); the copy says ``canonical_frame: true`` with ``frame_voted_by`` naming the
    model, so that training computes orientation flags from it. Landmarks are dropped
    (they were in the old frame). Returns object -> :class:`Vote`.
    """
    data = load_dataset(src)
    flags = onet_flags(model_path, data)
    by_object: dict[str, list[str]] = {}
    for vid, v in sorted(data.views.items()):
        by_object.setdefault(v.object, []).append(vid)
    votes, frames = {}, {}
    for obj, ids in by_object.items():
        T = np.stack([data.views[i].cam_from_world for i in ids])
        K = np.stack([data.views[i].K for i in ids])
        votes[obj] = vote_front(T, K, np.array([flags[i] for i in ids]), directions)
        frames[obj] = world_from_voted(votes[obj], T)
    meta = {k: v for k, v in data.meta.items() if k not in ("format", "version")}
    meta.update(canonical_frame=True, frame_voted_by=str(model_path), landmark_names=[])
    with DatasetWriter(out, meta) as w:
        for vid, v in sorted(data.views.items()):
            name = vid.replace("/", "_")
            rel = f"images/{name}{v.image.suffix}"  # the files are copied as they are: only the poses change
            shutil.copyfile(v.image, w.path(rel))
            mask = None
            if v.mask is not None:
                mask = f"masks/{name}{v.mask.suffix}"
                shutil.copyfile(v.mask, w.path(mask))
            w.add_view(view_record(vid, rel, mask, v.K, v.cam_from_world @ frames[v.object], v.object, **v.extra))
        for a, b in data.pairs:
            w.add_pair(a, b)
    return votes


def voted_flag_accuracy(votes: dict[str, Vote]) -> float:
    """View-weighted share of O-Net flags that agree with their sequence's voted front."""
    n = sum(v.views for v in votes.values())
    return float(sum(v.agreement * v.views for v in votes.values()) / n) if n else float("nan")


__all__ = ["Vote", "vote_front", "world_from_voted", "flags_for_directions", "write_voted_dataset", "onet_flags",
           "fibonacci_sphere", "voted_flag_accuracy"]
