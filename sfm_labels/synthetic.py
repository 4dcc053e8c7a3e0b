"""Image sequences with exact ground-truth poses, for tests, the benchmark and self-checks.

* :func:`colmap_sequence`: pycolmap's ``synthesize_dataset`` + ``synthesize_images``
  (random cameras around a cloud of textured blobs, with lens distortion).
* :func:`orbit_sequence`: a procedural textured object (kpn_core.shapes) rendered
  by kpn_core.render from a camera orbiting it; with ``turntable=True`` the camera
  stays put and the object turns in front of a fixed photo background instead
  (the case the motion gate must refuse).

Both return the ground truth as ``{image file name: cam_from_world (4, 4)}`` (OpenCV).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import torch


def colmap_sequence(
    out_dir: str | os.PathLike,
    num_frames: int = 10,
    width: int = 640,
    height: int = 480,
    num_points: int = 150,
    distortion: float = 0.02,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Write pycolmap's synthetic images and return their poses.

    Returns:
        (ground truth poses, (3, 3) K in OpenCV convention).
    """
    import pycolmap

    from .camera import camera_from_colmap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, num_frames
    opts.num_points3D = num_points
    opts.camera_width, opts.camera_height = width, height
    opts.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    opts.camera_params = [1.25 * width, width / 2.0, height / 2.0, distortion]
    opts.num_points2D_without_point3D = 0
    rec = pycolmap.synthesize_dataset(opts)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(out_dir))
    gt = {}
    for im in rec.images.values():
        T = np.eye(4)
        T[:3] = im.cam_from_world().matrix()
        gt[im.name] = T
    cam = next(iter(rec.cameras.values()))
    return gt, camera_from_colmap(cam.model.name, cam.width, cam.height, cam.params).K


def orbit_cameras(
    num_frames: int, arc_deg: float, elevation_deg: float, distance: float, start_deg: float = 0.0
) -> np.ndarray:
    """(N, 4, 4) cam_from_world of cameras on a circular arc around the origin, looking at it, z up."""
    az = np.radians(start_deg + np.linspace(0.0, arc_deg, num_frames))
    el = math.radians(elevation_deg)
    eye = distance * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, math.sin(el))], 1)
    from kpn_core.geometry import look_at

    e = torch.from_numpy(eye)
    return look_at(e, torch.zeros_like(e), torch.tensor([0.0, 0.0, 1.0], dtype=e.dtype).expand_as(e)).numpy()


def orbit_sequence(
    out_dir: str | os.PathLike,
    num_frames: int = 12,
    size: int = 256,
    arc_deg: float = 150.0,
    elevation_deg: float = 25.0,
    category: str = "car",
    fov_deg: float = 30.0,
    turntable: bool = False,
    masks_dir: str | os.PathLike | None = None,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Render a textured procedural object seen from an orbiting camera.

    Args:
        out_dir: where ``frame_000.png`` ... go.
        turntable: keep the camera at the first pose and turn the object instead,
            composited over one fixed photo (skimage's ``coffee``); the returned
            poses are then camera-from-object.
        masks_dir: also write the object silhouettes here (same names).
    Returns:
        (ground truth cam_from_world per file name, (3, 3) K).
    """
    from kpn_core.config import DEFAULT_CAMERA_DISTANCE
    from kpn_core.geometry import intrinsics_from_fov
    from kpn_core.render import builtin_background_files, composite, load_background, render_views
    from kpn_core.shapes import make_instance

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    K = intrinsics_from_fov(fov_deg, size, size).numpy()
    cams = orbit_cameras(num_frames, arc_deg, elevation_deg, DEFAULT_CAMERA_DISTANCE)
    instance = make_instance(category, np.random.default_rng(seed))
    rgb, depth = render_views(instance, cams, K, size, seed)
    background = None
    if turntable:
        photo = next(p for p in builtin_background_files() if p.name == "coffee.png")
        background = cv2.resize(load_background(photo, size), (size, size), interpolation=cv2.INTER_AREA)
    gt = {}
    for k in range(num_frames):
        name = f"frame_{k:03d}.png"
        mask = depth[k] > 0
        img = composite(rgb[k], mask, background)
        cv2.imwrite(str(out_dir / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if masks_dir is not None:
            Path(masks_dir).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(Path(masks_dir) / name), mask.astype(np.uint8) * 255)
        gt[name] = cams[k]
    return gt, K
