"""SfM stage: SIFT features, matching and mapping with pycolmap, each in a child process.

Each stage is a function taking paths and returning its output path (hloc style);
the native work runs in :mod:`sfm_labels.worker` under a timeout, so a COLMAP abort
or hang becomes a :class:`ReconstructionError` instead of taking the caller down.
:func:`load_sparse_model` is the COLMAP boundary: it turns the largest model into a
:class:`SparseModel` of numpy arrays in this project's conventions (OpenCV camera
axes, pixel centres at integers, 4x4 ``cam_from_world``).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpn_core.geometry import camera_centers

from .camera import COLMAP_PIXEL_OFFSET, Camera, camera_from_colmap, colmap_params_string

logger = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 3600.0
EXHAUSTIVE_MAX_IMAGES = 150  # beyond this, even photo sets are matched sequentially
SEQUENTIAL_OVERLAP = 15


class ReconstructionError(RuntimeError):
    """COLMAP crashed, failed or timed out; the message names the stage and the log."""


def _log_reason(log: Path) -> str:
    """The most telling line of a stage's log: the last error (glog E/F line, exception), else the last line."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    errors = [ln for ln in lines if re.match(r"^[EF]\d{8} ", ln) or re.match(r"^\w*(Error|Exception)\b", ln)
              or "Check failed" in ln]
    return (errors or lines or [""])[-1][:300]


def _kill(proc: subprocess.Popen) -> None:
    """Kill a worker and anything it started (it leads its own process group)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def run_stage(stage: str, params: dict, work: Path, timeout: float = DEFAULT_TIMEOUT_S) -> Path:
    """Run one worker stage in a child process; returns its log file.

    Raises:
        ReconstructionError: non-zero exit, death by a signal (COLMAP abort), or timeout.
    """
    work.mkdir(parents=True, exist_ok=True)
    spec, log = work / f"{stage}.json", work / f"{stage}.log"
    spec.write_text(json.dumps({"stage": stage, **params}))
    env = dict(os.environ, GLOG_logtostderr="1", GLOG_minloglevel="0", SFM_LABELS_PARENT_PID=str(os.getpid()))
    with log.open("w") as logf:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sfm_labels.worker", str(spec)],
            stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill(proc)
            raise ReconstructionError(f"COLMAP {stage} did not finish within {timeout:g} s (log: {log})") from None
        except BaseException:  # Ctrl-C: the child has its own session, so the terminal's SIGINT missed it
            _kill(proc)
            raise
    if rc != 0:
        how = f"was killed by {signal.Signals(-rc).name}" if rc < 0 else f"failed with exit status {rc}"
        raise ReconstructionError(f"COLMAP {stage} {how}: {_log_reason(log)} (log: {log})")
    return log


def extract_features(
    database: Path,
    image_dir: Path,
    image_names: list[str],
    image_size: tuple[int, int],
    camera_model: str = "SIMPLE_RADIAL",
    focal: float | None = None,
    max_image_size: int = 1600,
    max_num_features: int = 8192,
    threads: int = 2,
    timeout: float = DEFAULT_TIMEOUT_S,
    mask_dir: Path | None = None,
) -> Path:
    """SIFT features of the staged images into a fresh database with one shared camera.

    Args:
        image_size: (H, W) of the staged images (for a known ``focal``).
        focal: initial focal length in staged pixels (known, or an EXIF prior; whether it
            is refined is decided at mapping), or None for COLMAP's default guess.
        mask_dir: COLMAP feature masks (:func:`write_feature_masks`): features only where
            the mask is nonzero, so an object moved in front of a fixed camera is
            reconstructed as the object's motion, not the background's stillness.
    Returns:
        the database path.
    """
    if database.exists():  # extraction appends: a stale database would mix two runs
        database.unlink()
    h, w = image_size
    params = {
        "database": str(database), "image_dir": str(image_dir), "image_names": image_names,
        "camera_model": camera_model, "threads": threads, "max_image_size": max_image_size,
        "max_num_features": max_num_features,
        "camera_params": colmap_params_string(camera_model, w, h, focal) if focal else "",
        "mask_dir": str(mask_dir) if mask_dir is not None else "",
    }
    run_stage("features", params, database.parent, timeout)
    return database


def write_feature_masks(masks: dict[str, np.ndarray], out_dir: Path, erode_px: int = 0) -> Path:
    """Write object masks the way COLMAP's feature extraction reads them.

    COLMAP takes ``out_dir / (image_name + ".png")`` for each image (``a.png`` ->
    ``a.png.png``) and extracts no feature where it is 0.

    Args:
        masks: image name -> (H, W) bool object mask of the staged image.
        erode_px: shrink each mask by this many pixels first, so that keypoints on the
            silhouette, whose descriptors mix object and background, are left out.
    Returns:
        ``out_dir``.
    """
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    side = 2 * erode_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side)) if erode_px > 0 else None
    for name, m in masks.items():
        m = m.astype(np.uint8) * 255
        if kernel is not None:
            m = cv2.erode(m, kernel)
        if not cv2.imwrite(str(out_dir / f"{name}.png"), m):
            raise OSError(f"could not write the feature mask of {name} in {out_dir}")
    return out_dir


def match_features(
    database: Path, method: str = "exhaustive", threads: int = 2, timeout: float = DEFAULT_TIMEOUT_S
) -> Path:
    """Match and geometrically verify image pairs (``exhaustive`` or ``sequential``)."""
    if method not in ("exhaustive", "sequential"):
        raise ValueError(f"matching method must be exhaustive or sequential, got {method!r}")
    params = {"database": str(database), "method": method, "threads": threads, "overlap": SEQUENTIAL_OVERLAP}
    run_stage("match", params, database.parent, timeout)
    return database


def map_images(
    database: Path,
    image_dir: Path,
    out: Path,
    mapper: str = "incremental",
    fix_focal: bool = False,
    threads: int = 2,
    seed: int = 0,
    timeout: float = DEFAULT_TIMEOUT_S,
) -> Path | None:
    """Incremental (COLMAP) or global (GLOMAP) mapping; returns the largest model's folder.

    Returns:
        ``out / "best"``, or None when COLMAP built no model at all.
    """
    if mapper not in ("incremental", "global"):
        raise ValueError(f"mapper must be incremental or global, got {mapper!r}")
    params = {
        "database": str(database), "image_dir": str(image_dir), "out": str(out), "mapper": mapper,
        "fix_focal": fix_focal, "threads": threads, "seed": seed,
    }
    run_stage("map", params, database.parent, timeout)
    best = out / "best"
    return best if best.is_dir() else None


@dataclass
class SparseModel:
    """A reconstruction in this project's conventions.

    Attributes:
        camera: the shared camera (OpenCV K and distortion).
        names: (N,) registered image names, in input order.
        cam_from_world: (N, 4, 4) float64, OpenCV axes.
        points: (P, 3) float64 3D points, world frame.
        track_length: (P,) number of images observing each point.
        point_error: (P,) mean reprojection error of each point in pixels.
        obs_uv: per image name, (M, 2) OpenCV pixel coordinates of its observed points.
        obs_point: per image name, (M,) indices into ``points`` of those observations.
        num_models: how many separate models COLMAP built (the largest is this one).
    """

    camera: Camera
    names: list[str]
    cam_from_world: np.ndarray
    points: np.ndarray
    track_length: np.ndarray
    point_error: np.ndarray
    obs_uv: dict[str, np.ndarray]
    obs_point: dict[str, np.ndarray]
    num_models: int = 1

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame: ``-R^T t``."""
        return camera_centers(self.cam_from_world)

    def mean_reprojection_error(self) -> float:
        """Observation-weighted mean reprojection error in pixels (COLMAP's definition)."""
        if len(self.points) == 0:
            return float("inf")
        return float(np.sum(self.point_error * self.track_length) / np.sum(self.track_length))


def load_sparse_model(model_dir: Path, order: list[str]) -> SparseModel:
    """Read a COLMAP model and convert it to a :class:`SparseModel` (the COLMAP boundary).

    Args:
        model_dir: folder with cameras/images/points3D files.
        order: image names in input order; registered images are listed in it.
    """
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    if rec.num_cameras() != 1:
        raise ReconstructionError(f"expected one shared camera, the model has {rec.num_cameras()}")
    cam = next(iter(rec.cameras.values()))
    camera = camera_from_colmap(cam.model.name, cam.width, cam.height, cam.params)
    point_ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    index = {int(pid): i for i, pid in enumerate(point_ids)}
    points = np.array([rec.points3D[int(p)].xyz for p in point_ids], dtype=np.float64).reshape(-1, 3)
    track = np.array([rec.points3D[int(p)].track.length() for p in point_ids], dtype=np.int64)
    error = np.array([rec.points3D[int(p)].error for p in point_ids], dtype=np.float64)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    names = [n for n in order if n in by_name]
    T = np.zeros((len(names), 4, 4))
    obs_uv, obs_point = {}, {}
    for k, name in enumerate(names):
        im = by_name[name]
        T[k, :3, :] = im.cam_from_world().matrix()  # world-to-camera, OpenCV axes already
        T[k, 3, 3] = 1.0
        uv, pid = [], []
        for p2 in im.points2D:
            if p2.has_point3D():
                uv.append(p2.xy)
                pid.append(index[int(p2.point3D_id)])
        obs_uv[name] = np.asarray(uv, dtype=np.float64).reshape(-1, 2) - COLMAP_PIXEL_OFFSET
        obs_point[name] = np.asarray(pid, dtype=np.int64)
    n_models = 1
    summary = model_dir.parent / "models.json"
    if summary.is_file():
        n_models = len(json.loads(summary.read_text()))
    return SparseModel(camera, names, T, points, track, error, obs_uv, obs_point, n_models)


@dataclass
class PairMotion:
    """Image motion of the raw feature matches of one image pair.

    Attributes:
        a, b: image names.
        matches: number of raw (not geometrically verified) matches.
        static_fraction: fraction of matches that moved at most ``static_px`` pixels.
        median_motion: median displacement of the matches, in pixels.
        moving_fraction: fraction of matches that moved more than ``moving_px`` pixels.
        moving_motion: median displacement of those moving matches, in pixels (0 if none).
    """

    a: str
    b: str
    matches: int
    static_fraction: float
    median_motion: float
    moving_fraction: float = 0.0
    moving_motion: float = 0.0


def pair_motions(
    database: Path, static_px: float = 1.0, min_matches: int = 15, moving_px: float = 3.0
) -> list[PairMotion]:
    """Displacement statistics of the raw matches of every matched pair in the database.

    Raw matches are used on purpose: when only the object moves in front of a static
    camera, the verified inliers may follow the object, but the static background
    still matches at the same pixel.
    """
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {i: np.asarray(db.read_keypoints(i))[:, :2] for i in names}
        pair_ids, matches = db.read_all_matches()
    finally:
        db.close()
    out = []
    for pair_id, m in zip(pair_ids, matches, strict=True):
        m = np.asarray(m)
        if len(m) < min_matches:
            continue
        ia, ib = pycolmap.pair_id_to_image_pair(int(pair_id))
        d = np.linalg.norm(keypoints[ia][m[:, 0]] - keypoints[ib][m[:, 1]], axis=1)
        moving = d > moving_px
        out.append(PairMotion(names[ia], names[ib], len(m), float(np.mean(d <= static_px)), float(np.median(d)),
                              float(np.mean(moving)), float(np.median(d[moving])) if moving.any() else 0.0))
    return out
