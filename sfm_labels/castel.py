"""ViSP's ``mbt-depth/castel`` RGB-D sequence: fetch, object masks and reference motion from depth.

30 real 640x480 greyscale frames of a castle model moved in front of a fixed RGB-D
camera (Intel RealSense-like: a colour camera and a depth camera 2.5 cm apart), with
depth images, both cameras' intrinsics and the depth-from-colour transform. It ships in
Debian's ``visp-images-data`` package (Copyright 2005-2018 Inria, GPL-2; see the
package's ``usr/share/doc/visp-images-data/copyright``); nothing of it is committed here:
:func:`fetch` downloads the package with ``apt-get download`` and unpacks it with
``dpkg -x`` into a cache folder.

Everything here is derived from the depth images only, independently of SfM:

* object masks: pixels whose depth changes during the sequence (the background of a
  fixed camera does not), closed and filled, reprojected from the depth camera into the
  colour camera (:func:`object_masks`);
* reference relative motions: ICP of the object's depth points (:mod:`sfm_labels.rgbd`),
  expressed in the colour camera (:func:`reference_motion`).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import rgbd

PACKAGE = "visp-images-data"
SUBDIR = "usr/share/visp-images-data/ViSP-images/mbt-depth/castel"
DEPTH_SCALE_M = 0.000124986647  # metres per depth unit (ViSP's tutorial-mb-generic-tracker-rgbd)
K_COLOR = np.array([[615.1674804688, 0, 312.1889953613], [0, 615.1675415039, 243.4373779297], [0, 0, 1]])
K_DEPTH = np.array([[476.0536193848, 0, 311.4845581055], [0, 476.0534973145, 246.2832336426], [0, 0, 1]])
NUM_FRAMES = 30


class FetchError(RuntimeError):
    """The sequence could not be fetched; the message says why and what to do."""


def default_cache() -> Path:
    """``$KPN_DATA_CACHE`` or ``~/.cache/kpn``."""
    return Path(os.environ.get("KPN_DATA_CACHE", Path.home() / ".cache" / "kpn"))


def fetch(cache: str | os.PathLike | None = None) -> Path:
    """The castel folder, downloading and unpacking Debian's package the first time.

    Returns:
        the folder with ``castel/image_NNNN.pgm``, ``castel/depth_image_NNNN.bin``,
        ``depth_M_color.txt`` and the CAD model.
    Raises:
        FetchError: no ``apt-get``/``dpkg`` (not a Debian-like system), or the download
            failed (no package index: run ``apt-get update``; no network).
    """
    root = Path(cache) if cache is not None else default_cache()
    folder = root / PACKAGE / SUBDIR
    if (folder / "castel" / f"image_{NUM_FRAMES - 1:04d}.pgm").is_file():
        return folder
    for tool in ("apt-get", "dpkg"):
        if shutil.which(tool) is None:
            raise FetchError(f"{tool} not found: the castel sequence is fetched from Debian's {PACKAGE} package "
                             f"(apt-get download + dpkg -x); on another system unpack that .deb into {root / PACKAGE}")
    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        r = subprocess.run(["apt-get", "download", PACKAGE], cwd=tmp, capture_output=True, text=True)
        debs = list(Path(tmp).glob(f"{PACKAGE}_*.deb"))
        if r.returncode != 0 or not debs:
            last = (r.stderr.strip().splitlines() or [""])[-1]
            raise FetchError(f"apt-get download {PACKAGE} failed ({last}); run apt-get update, or check the network")
        unpacked = Path(tmp) / "x"
        subprocess.run(["dpkg", "-x", str(debs[0]), str(unpacked)], check=True, capture_output=True)
        target = root / PACKAGE
        if target.exists():
            shutil.rmtree(target)
        os.replace(unpacked, target)  # appears complete or not at all
    return folder


@dataclass
class Sequence:
    """The loaded sequence.

    Attributes:
        images: (T, H, W) uint8 greyscale colour-camera frames.
        depths: (T, H, W) float64 depth in metres (0 = invalid), depth camera.
        color_from_depth: (4, 4): X_color = color_from_depth @ X_depth.
        names: frame stems (``image_0000`` ...).
    """

    images: np.ndarray
    depths: np.ndarray
    color_from_depth: np.ndarray
    names: list[str]


def read_depth(path: Path) -> np.ndarray:
    """ViSP's raw depth file: uint32 height, uint32 width, then uint16 depths; metres (H, W)."""
    raw = np.fromfile(path, dtype=np.uint8)
    h, w = np.frombuffer(raw[:8].tobytes(), dtype="<u4")
    z = np.frombuffer(raw[8:8 + 2 * h * w].tobytes(), dtype="<u2").reshape(h, w)
    return z.astype(np.float64) * DEPTH_SCALE_M


def load(folder: Path, frames: list[int] | None = None) -> Sequence:
    frames = list(range(NUM_FRAMES)) if frames is None else frames
    seq = folder / "castel"
    images = np.stack([cv2.imread(str(seq / f"image_{i:04d}.pgm"), cv2.IMREAD_GRAYSCALE) for i in frames])
    depths = np.stack([read_depth(seq / f"depth_image_{i:04d}.bin") for i in frames])
    depth_from_color = np.loadtxt(folder / "depth_M_color.txt")
    return Sequence(images, depths, np.linalg.inv(depth_from_color), [f"image_{i:04d}" for i in frames])


def _fill(mask: np.ndarray, min_area: int) -> np.ndarray:
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(out, [c for c in cnts if cv2.contourArea(c) >= min_area], -1, 1, -1)
    return out > 0


def object_region_depth(depths: np.ndarray, tol_m: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """Where the object can be, in the depth camera, from what moved.

    Returns:
        (region (H, W) bool: the filled envelope of every pixel whose depth changed,
        static (H, W) bool: pixels whose depth never changed).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-invalid pixels
        static = rgbd.static_background(depths, tol_m)
    moved = np.max([(d > 0) & ~static for d in depths], axis=0).astype(np.uint8)
    moved = cv2.morphologyEx(moved, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    moved = cv2.morphologyEx(moved, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (31, 31)))
    return _fill(moved, 2000), static


def object_masks(seq: Sequence) -> np.ndarray:
    """(T, H, W) bool object masks of the colour frames, from the depth images alone.

    Each frame's valid depth inside the moving region is reprojected into the colour
    camera, splatted, closed and filled (holes where the depth sensor saw nothing stay).
    """
    region, _ = object_region_depth(seq.depths)
    h, w = seq.images.shape[1:]
    C = seq.color_from_depth
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (15, 15))
    out = []
    for d in seq.depths:
        P = rgbd.backproject(d, K_DEPTH, region) @ C[:3, :3].T + C[:3, 3]
        uv = P @ K_COLOR.T
        uv = np.round(uv[:, :2] / uv[:, 2:]).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        m = np.zeros((h, w), np.uint8)
        m[uv[ok, 1], uv[ok, 0]] = 1
        out.append(_fill(cv2.morphologyEx(m, cv2.MORPH_CLOSE, disk), 1500))
    return np.stack(out)


def reference_motion(
    seq: Sequence, pairs: list[tuple[int, int]], step: int = 3
) -> tuple[dict[tuple[int, int], np.ndarray], dict[tuple[int, int], dict]]:
    """Reference ``T_b_a`` (colour camera, object points a -> b) per pair, by ICP of depth points.

    The object's points of a frame are its valid depths that moved at some time in the
    sequence (the static background and never-moving pixels are left out).
    """
    region, static = object_region_depth(seq.depths)
    clouds = [rgbd.backproject(d, K_DEPTH, region & ~static, step=step) for d in seq.depths]
    return rgbd.object_motion(clouds, pairs, seq.color_from_depth)


def write_inputs(
    seq: Sequence, out: Path, masks: np.ndarray | None = None, blackout: bool = False
) -> tuple[Path, Path | None]:
    """Write the frames as PNGs (``out/images``) and the masks (``out/masks``) for sfm-labels.

    Args:
        blackout: black out everything outside the masks in the written images.
    Returns:
        (images folder, masks folder or None).
    """
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    mask_dir = None
    if masks is not None:
        mask_dir = out / "masks"
        mask_dir.mkdir(exist_ok=True)
    for k, name in enumerate(seq.names):
        im = seq.images[k]
        if blackout:
            im = np.where(masks[k], im, 0).astype(np.uint8)
        cv2.imwrite(str(img_dir / f"{name}.png"), im)
        if mask_dir is not None:
            cv2.imwrite(str(mask_dir / f"{name}.png"), masks[k].astype(np.uint8) * 255)
    return img_dir, mask_dir


def rotation_errors_deg(
    cam_from_world: dict[str, np.ndarray], reference: dict[tuple[int, int], np.ndarray], names: list[str]
) -> np.ndarray:
    """Angle of ``R_est^T R_ref`` per reference pair, degrees (180 where a frame is missing).

    Args:
        cam_from_world: frame stem -> (4, 4) of an SfM model (the object is its world).
        reference: (a, b) -> reference ``T_b_a`` (:func:`reference_motion`).
        names: frame stems by index.
    """
    out = []
    for (a, b), T in reference.items():
        A, B = cam_from_world.get(names[a]), cam_from_world.get(names[b])
        if A is None or B is None:
            out.append(180.0)
            continue
        R = B[:3, :3] @ A[:3, :3].T
        c = (np.trace(R.T @ T[:3, :3]) - 1.0) / 2.0
        out.append(float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))))
    return np.array(out)


def dataset_poses(root: str | os.PathLike) -> dict[str, np.ndarray]:
    """Frame stem -> (4, 4) cam_from_world of a dataset written by ``sfm-labels build``."""
    from kpn_core.dataset import load_dataset

    ds = load_dataset(root)
    return {Path(str(v.extra["source_image"])).stem: v.cam_from_world for v in ds.views.values()}
