"""Image sequences with exact ground-truth poses, for tests, the benchmark and self-checks.

* :func:`colmap_sequence`: pycolmap's ``synthesize_dataset`` + ``synthesize_images``
  (random cameras around a cloud of textured blobs, with lens distortion).
* :func:`orbit_sequence`: a procedural textured object (kpn_core.shapes) rendered
  by kpn_core.render from a camera orbiting it; with ``turntable=True`` the camera
  stays put and the object turns in front of a fixed photo background instead
  (the case the motion gate must refuse).

Both return a :class:`GroundTruth`: per image file name its ``cam_from_world`` (4, 4,
OpenCV), the true intrinsics, and 3D points of the scene in the same world frame.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch


@dataclass
class GroundTruth:
    """Exact geometry of a synthetic sequence.

    Attributes:
        poses: image file name -> (4, 4) cam_from_world.
        K: (3, 3) intrinsics (OpenCV convention) of the images.
        points: (N, 3) points on the object (mesh vertices, or COLMAP's 3D points).
    """

    poses: dict[str, np.ndarray]
    K: np.ndarray
    points: np.ndarray


def colmap_sequence(
    out_dir: str | os.PathLike,
    num_frames: int = 10,
    width: int = 640,
    height: int = 480,
    num_points: int = 150,
    distortion: float = 0.02,
    seed: int = 0,
) -> GroundTruth:
    """Write pycolmap's synthetic images (SIMPLE_RADIAL camera, ``distortion`` = k) and their truth."""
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
    K = camera_from_colmap(cam.model.name, cam.width, cam.height, cam.params).K
    return GroundTruth(gt, K, np.array([p.xyz for p in rec.points3D.values()]))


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


def feature_texture(rng: np.random.Generator, size: int = 1024, blobs: int = 4000) -> np.ndarray:
    """(size, size, 3) uint8 texture of sharp random discs and boxes over colour noise.

    Distinct blobs and corners at several scales are what SIFT detects and matches
    reliably across viewpoints (smooth noise alone gives few, unstable features).
    """
    noise = cv2.GaussianBlur(rng.standard_normal((size, size, 3)).astype(np.float32), (0, 0), 3.0)
    img = np.clip(128 + 400 * noise, 0, 255).astype(np.uint8)
    for _ in range(blobs):
        c = tuple(int(x) for x in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(2, 14))
        if rng.uniform() < 0.5:
            cv2.circle(img, (x, y), r, c, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (x - r, y - r), (x + r, y + int(rng.integers(1, 2 * r))), c, -1)
    return img


def _with_ground(mesh, texture, half: float = 2.0):
    """The mesh plus a textured square floor under it (same texture image)."""
    import trimesh

    z = float(mesh.bounds[0, 2])
    corners = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    floor = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    uv = np.concatenate([mesh.visual.uv, [[0, 0], [1, 0], [1, 1], [0, 1]]])
    both = trimesh.util.concatenate([trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), floor])
    both.visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    return both


def orbit_sequence(
    out_dir: str | os.PathLike,
    num_frames: int = 12,
    size: int = 256,
    arc_deg: float = 150.0,
    elevation_deg: float = 25.0,
    category: str = "car",
    fov_deg: float = 45.0,
    distance: float = 3.5,
    turntable: bool = False,
    ground: bool = True,
    masks_dir: str | os.PathLike | None = None,
    seed: int = 0,
) -> GroundTruth:
    """Render a procedural object (kpn_core.shapes), retextured with :func:`feature_texture`, from an orbit.

    Args:
        out_dir: where ``frame_000.png`` ... go.
        fov_deg, distance: a phone-like field of view and an object filling much of it
            (a narrow view of a small object leaves SfM's focal length ill-posed).
        turntable: keep the camera at the first pose and turn the object instead,
            composited over one fixed photo (skimage's ``coffee``, no ground); the
            returned poses are then camera-from-object.
        ground: put the object on a textured ground plane (like a table: features
            over a wide depth range, as in a real capture, and not on the object only).
        masks_dir: also write the object silhouettes here (same names).
    Returns:
        the poses, K and the object's mesh vertices.
    """
    import trimesh
    from PIL import Image

    from kpn_core.geometry import intrinsics_from_fov
    from kpn_core.photos import builtin_background_files, composite, load_background
    from kpn_core.renderer import render_views
    from kpn_core.shapes import make_instance

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    K = intrinsics_from_fov(fov_deg, size, size).numpy()
    cams = orbit_cameras(num_frames, arc_deg, elevation_deg, distance)
    rng = np.random.default_rng(seed)
    instance = make_instance(category, rng)
    vertices = np.asarray(instance.mesh.vertices, dtype=np.float64).copy()
    # the procedural atlas is subtle; SfM on a handful of small frames needs strong texture
    texture = Image.fromarray(feature_texture(rng))
    instance.mesh.visual = trimesh.visual.TextureVisuals(uv=instance.mesh.visual.uv, image=texture)
    alone = render_views(instance, cams, K, size, seed)  # the object alone: its silhouettes
    depth, rgb = alone.depth, alone.rgb
    if ground and not turntable:
        scene = dataclasses.replace(instance, mesh=_with_ground(instance.mesh, texture))
        rgb = render_views(scene, cams, K, size, seed).rgb
    background = None
    if turntable:
        photo = next(p for p in builtin_background_files() if p.name == "coffee.png")
        background = cv2.resize(load_background(photo, size), (size, size), interpolation=cv2.INTER_AREA)
    gt = {}
    for k in range(num_frames):
        name = f"frame_{k:03d}.png"
        mask = depth[k] > 0
        img = composite(rgb[k], mask, background) if turntable else rgb[k]
        cv2.imwrite(str(out_dir / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if masks_dir is not None:
            Path(masks_dir).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(Path(masks_dir) / name), mask.astype(np.uint8) * 255)
        gt[name] = cams[k]
    return GroundTruth(gt, K, vertices)
