"""Synthetic training data: pairs of rendered views of one category with known poses.

The pipeline follows the paper's data (see ../shared/notes/reference-implementation.md)
with a camera that also suits real detector crops:

* **Objects**: procedural instances (kpn_core.shapes) or a folder of mesh files,
  all in the canonical object frame (+x front, +z up, longest side spans [-1, 1]).
* **Viewpoints**: camera direction uniform (by area) on the upper hemisphere, any
  azimuth, aimed at the origin with up = +z; then the camera *position* is shifted
  by U[-j, j] per axis without re-aiming, so the object sits slightly off-centre.
  The two views of a pair are independent.
* **Camera**: square-pixel pinhole, ``fov_deg`` horizontal field of view at
  ``distance`` (defaults kpn_core.config.DEFAULT_FOV_DEG / DEFAULT_CAMERA_DISTANCE),
  principal point at the image centre.
* **Light**: one key light from above at a random azimuth and one from straight
  above, plus ambient, fixed per instance so both views of a pair share it.
* **Backgrounds**: random crops of real photographs composited behind the object
  (builtin: scikit-image's photos; or any folder; or none = black), with the
  anti-aliased coverage as alpha. The mask is the object's silhouette (pixels at
  least half covered), never the background.

Determinism: every instance draws its shape, cameras and background crops from its
own ``SeedSequence([seed, index])``, so a dataset depends on the seed only (not on
the number of workers), and object ids contain the seed, so another seed gives a
disjoint set of procedural instances (a held-out test set is one more command).

The pyrender renderer is kpn_core.renderer and the background photos kpn_core.photos;
this module is the dataset generator itself: its config, the camera model (with its
domain randomisation), the per-instance jobs that worker processes run, and the preview.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless; must precede any OpenGL import

import collections
import concurrent.futures
import logging
import math
import multiprocessing
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from . import config as kpn_config
from .dataset import DatasetWriter, view_record
from .geometry import intrinsics_from_fov, look_at, project, transform_points
from .photos import background_files, composite, load_background, random_crop
from .procs import die_with_parent
from .renderer import Renderer, draw_lights, landmark_visibility
from .shapes import (
    CATEGORIES,
    LANDMARK_NAMES,
    MESH_SUFFIXES,
    Instance,
    discover_mesh_files,
    load_mesh_file,
    make_instance,
)

logger = logging.getLogger(__name__)
# Half-width of the paper's view at the object (distance 30, 5-degree field of view):
# its jitter of 0.2 is relative to this, and ours is rescaled to the same fraction.
SPLITS = ("all", "train", "test")  # of mesh files (RenderConfig.split)
PAPER_HALF_WIDTH = 30.0 * math.tan(math.radians(2.5))
MAX_ELEVATION_DEG = 89.0  # look_at with up = +z degenerates when looking straight down
BACKGROUNDS_PER_INSTANCE = 4  # photos an instance's views crop from
PREVIEW_VIEWS = 32  # views on the preview sheet: both views of the first pair of each object


@dataclass
class RenderConfig:
    """Everything that determines a rendered dataset (stored in meta.json "generator").

    Attributes:
        category: ``car``, ``chair`` or ``plane`` (names the dataset; picks the
            procedural generator when ``meshes`` is None).
        models: number of instances. None: 100 procedural instances, or every mesh
            file of ``meshes``.
        pairs_per_model: pairs per instance; each pair is two new independent views.
        size: image side in pixels (square images).
        seed: the only source of randomness.
        fov_deg: horizontal field of view.
        distance: camera distance from the object centre (object units; longest side 2).
        jitter: camera position shift after aiming, per axis, in the paper's units
            (0.2 = the paper's); scaled by the view's half-width relative to the paper's.
        elevation_deg: (min, max) camera elevation above the ground plane (z = 0).
        backgrounds: ``builtin``, ``none`` or a directory of images (recursive).
        meshes: directory of mesh files to render instead of procedural shapes.
        split: with ``meshes``: ``all``, or ``train`` / ``test`` to keep the files whose
            path hash puts them in the (1 - test_fraction) / test_fraction part.
        test_fraction: size of the ``test`` split of mesh files.
        workers: render processes (each with its own EGL context).
        preview: also write ``preview.png`` (a contact sheet with landmarks) in the dataset.
        png_compression: zlib level of the written PNGs (0-9); low is fast.

    Domain randomisation (each view or pair draws its own; neutral values reproduce the
    paper's camera and the original fixed light model):

        fov_deg: a number, or ``(min, max)``: each view's field of view is uniform in it,
            and its distance is then ``distance * tan(10 deg) / tan(fov / 2)``, so the
            object fills the frame as it does at ``distance`` with a 20-degree lens.
        scale: the object's apparent size varies by a factor U[1 - scale, 1 + scale]
            (the camera distance is divided by it), as a detector's box varies.
        shift: the object's centre lands U[-shift, shift] of the image side off the
            image centre, per axis (the camera turns about its centre; K stays centred).
        roll_deg: ``(min, max)`` in-plane camera rotation about the optical axis.
        light_elevation_deg: ``(min, max)`` elevation of the key light (random azimuth).
        light_intensity: ``(min, max)`` factor on both directional lights' intensities.
        light_colour: tint of each light, up to this much off white per channel.
        ambient: ``(min, max)`` ambient light level.
        material_tint: per instance, colours times a tint up to this much off white.
        roughness: ``(min, max)`` per-instance glTF roughness; metallic: ``(min, max)``.
    """

    category: str = "car"
    models: int | None = None
    pairs_per_model: int = 100
    size: int = 128
    seed: int = 0
    fov_deg: float = kpn_config.DEFAULT_FOV_DEG
    distance: float = kpn_config.DEFAULT_CAMERA_DISTANCE
    jitter: float = 0.2
    elevation_deg: tuple[float, float] = (0.0, 90.0)
    backgrounds: str = "builtin"
    meshes: str | None = None
    split: str = "all"
    test_fraction: float = 0.1
    workers: int = 1
    preview: bool = False
    png_compression: int = 1
    scale: float = 0.15
    shift: float = 0.1
    roll_deg: tuple[float, float] = (0.0, 0.0)
    light_elevation_deg: tuple[float, float] = (20.0, 80.0)
    light_intensity: tuple[float, float] = (0.6, 1.4)
    light_colour: float = 0.2
    ambient: tuple[float, float] = (0.15, 0.45)
    material_tint: float = 0.2
    roughness: tuple[float, float] = (0.3, 1.0)
    metallic: tuple[float, float] = (0.0, 0.3)

    @property
    def fov_range(self) -> tuple[float, float]:
        """(min, max) field of view in degrees (equal for a fixed one)."""
        f = self.fov_deg
        return (float(f), float(f)) if isinstance(f, (int, float)) else (float(f[0]), float(f[1]))

    def validate(self) -> RenderConfig:
        """Raise ValueError naming the first bad field; returns self."""
        if self.category not in CATEGORIES:
            raise ValueError(f"category {self.category!r} is not one of {list(CATEGORIES)}")
        if self.models is not None and self.models < 1:
            raise ValueError(f"models must be at least 1, got {self.models}")
        if self.pairs_per_model < 1:
            raise ValueError(f"pairs_per_model must be at least 1, got {self.pairs_per_model}")
        if not 16 <= self.size <= 4096:
            raise ValueError(f"size must be in [16, 4096] pixels, got {self.size}")
        f = self.fov_deg
        if not (isinstance(f, (int, float)) or (isinstance(f, (tuple, list)) and len(f) == 2)):
            raise ValueError(f"fov_deg must be a number or (min, max), got {f!r}")
        lo_f, hi_f = self.fov_range
        if not 0.5 <= lo_f <= hi_f <= 120:
            raise ValueError(f"fov_deg must be within [0.5, 120] (min <= max), got {f}")
        if not 0 <= self.scale < 0.5:
            raise ValueError(f"scale must be in [0, 0.5), got {self.scale}")
        if not 0 <= self.shift <= 0.3:
            raise ValueError(f"shift must be in [0, 0.3] of the image side, got {self.shift}")
        nearest = min(view_distance(self, hi_f), self.distance) / (1 + self.scale)
        if self.distance <= 1.8 or nearest <= 1.8:
            raise ValueError(
                f"the camera must stay farther than 1.8 from the centre (the object's bounding radius is up to "
                f"sqrt(3)): distance {self.distance}, nearest view {nearest:.2f} (lower the fov range or scale)"
            )
        for name, lo_b, hi_b in (
            ("roll_deg", -180, 180),
            ("light_elevation_deg", -90, 90),
            ("light_intensity", 0, 10),
            ("ambient", 0, 2),
            ("roughness", 0, 1),
            ("metallic", 0, 1),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (tuple, list)) and len(v) == 2 and lo_b <= v[0] <= v[1] <= hi_b):
                raise ValueError(f"{name} must be (min, max) within [{lo_b}, {hi_b}], got {v!r}")
        for name in ("light_colour", "material_tint"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.jitter < 0:
            raise ValueError(f"jitter must be non-negative, got {self.jitter}")
        lo, hi = self.elevation_deg
        if not -90 <= lo <= hi <= 90:
            raise ValueError(f"elevation_deg must be (min, max) within [-90, 90], got {self.elevation_deg}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got {self.split!r}")
        if self.split != "all" and self.meshes is None:
            raise ValueError("split applies to --meshes; procedural sets are split by seed (use another --seed)")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be in [0, 9], got {self.png_compression}")
        return self


# The renderer before domain randomisation: paper cameras at one framing, the original light
# model (now drawn per pair) and untinted materials. render_dataset(..., **PLAIN_LOOK).
PLAIN_LOOK = dict(
    scale=0.0,
    shift=0.0,
    roll_deg=(0.0, 0.0),
    light_elevation_deg=(35.0, 75.0),
    light_intensity=(1.0, 1.0),
    light_colour=0.0,
    ambient=(0.25, 0.4),
    material_tint=0.0,
    roughness=(0.7, 0.7),
    metallic=(0.0, 0.0),
)


# ----------------------------------------------------------------------------- cameras


def intrinsics(cfg: RenderConfig, fov_deg: float | None = None) -> np.ndarray:
    """(3, 3) float64 K of the stored images (pixel-centre convention, centred), at ``fov_deg``
    (default: the lower end of ``cfg.fov_deg``)."""
    return intrinsics_from_fov(cfg.fov_range[0] if fov_deg is None else fov_deg, cfg.size, cfg.size).numpy()


def view_distance(cfg: RenderConfig, fov_deg: float) -> float:
    """Camera distance at ``fov_deg`` before the scale draw: ``distance`` for a fixed field of view,
    else the distance that frames the object as ``distance`` does at DEFAULT_FOV_DEG."""
    lo, hi = cfg.fov_range
    if lo == hi:
        return cfg.distance
    ref = math.tan(math.radians(kpn_config.DEFAULT_FOV_DEG) / 2)
    return cfg.distance * ref / math.tan(math.radians(fov_deg) / 2)


def jitter_scale(cfg: RenderConfig, distance: float | None = None, fov_deg: float | None = None) -> float:
    """Camera shift bound in object units: ``jitter`` rescaled from the paper's framing to ours
    (to the view's own distance and field of view when given)."""
    d = cfg.distance if distance is None else distance
    f = cfg.fov_range[0] if fov_deg is None else fov_deg
    return cfg.jitter * d * math.tan(math.radians(f) / 2) / PAPER_HALF_WIDTH


def sample_cameras(
    rng: np.random.Generator,
    n: int,
    cfg: RenderConfig,
    distance: np.ndarray | None = None,
    fov_deg: np.ndarray | None = None,
) -> np.ndarray:
    """Random cam_from_world matrices, the paper's viewpoint model.

    The viewing direction is uniform by area on the spherical zone between the
    elevations ``cfg.elevation_deg`` (sin(elevation) uniform) with uniform azimuth;
    the camera looks at the origin with up = +z, then its centre moves by
    U[-s, s]^3 (s = :func:`jitter_scale`) while its orientation stays. ``distance``
    and ``fov_deg`` (n,) give each view its own distance and jitter bound.

    Returns:
        (n, 4, 4) float64 cam_from_world (OpenCV axes).
    """
    lo, hi = (math.radians(min(e, MAX_ELEVATION_DEG)) for e in cfg.elevation_deg)
    elev = np.arcsin(rng.uniform(math.sin(lo), math.sin(hi), n))
    azim = rng.uniform(0.0, 2 * math.pi, n)
    d = np.full(n, cfg.distance) if distance is None else np.asarray(distance, dtype=np.float64)
    f = np.full(n, cfg.fov_range[0]) if fov_deg is None else np.asarray(fov_deg, dtype=np.float64)
    eye = d[:, None] * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    bound = cfg.jitter * d * np.tan(np.radians(f) / 2) / PAPER_HALF_WIDTH
    shift = rng.uniform(-1.0, 1.0, (n, 3)) * bound[:, None]
    up = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    # the orientation looking from eye at the origin, the centre moved by shift
    T = look_at(eye, np.zeros((n, 3)), up)
    T[:, :3, 3] = -np.einsum("nij,nj->ni", T[:, :3, :3], eye + shift)
    return T


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def sample_views(
    cam_rng: np.random.Generator, view_rng: np.random.Generator, n: int, cfg: RenderConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Cameras with domain randomisation: the paper's viewpoints, then lens, size, roll, off-centre.

    Per view: field of view U(cfg.fov_deg), distance :func:`view_distance` divided by
    U[1 - scale, 1 + scale], the paper's viewpoint at that distance
    (:func:`sample_cameras`, from ``cam_rng``); then the camera turns about its own
    centre: a roll U(roll_deg) about the optical axis, and a turn that moves the image
    of the point it was aimed at by U[-shift, shift] x size pixels per axis. The
    stored K and cam_from_world are exactly those rendered with.

    Returns:
        cams (n, 4, 4) float64 cam_from_world; Ks (n, 3, 3) float64.
    """
    lo, hi = cfg.fov_range
    fov = view_rng.uniform(lo, hi, n) if hi > lo else np.full(n, lo)
    scale = view_rng.uniform(1 - cfg.scale, 1 + cfg.scale, n)
    roll = np.radians(view_rng.uniform(*cfg.roll_deg, n))
    off = view_rng.uniform(-cfg.shift, cfg.shift, (n, 2)) * cfg.size
    dist = np.array([view_distance(cfg, f) for f in fov]) / scale
    T = sample_cameras(cam_rng, n, cfg, distance=dist, fov_deg=fov)
    Ks = np.stack([intrinsics(cfg, f) for f in fov])
    for i in range(n):
        c, s_ = math.cos(roll[i]), math.sin(roll[i])
        R_roll = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        target = np.linalg.inv(Ks[i]) @ np.array([Ks[i][0, 2] + off[i, 0], Ks[i][1, 2] + off[i, 1], 1.0])
        R_turn = _rotation_between(np.array([0.0, 0.0, 1.0]), target / np.linalg.norm(target))
        R_extra = R_turn @ R_roll
        T[i, :3, :3] = R_extra @ T[i, :3, :3]
        T[i, :3, 3] = R_extra @ T[i, :3, 3]
    return T, Ks


def draw_material(rng: np.random.Generator, cfg: RenderConfig):
    """Per-instance surface parameters (:class:`kpn_core.renderer.Material`)."""
    from .renderer import Material

    tint = 1.0 - rng.uniform(0.0, cfg.material_tint, 3) if cfg.material_tint > 0 else np.ones(3)
    return Material(
        tuple(float(t) for t in tint), float(rng.uniform(*cfg.roughness)), float(rng.uniform(*cfg.metallic))
    )


# ----------------------------------------------------------------------------- jobs


@dataclass
class _Job:
    """One instance to render: all a worker needs, derived in the parent from the seed."""

    index: int
    object_id: str
    cams: np.ndarray  # (V, 4, 4)
    Ks: np.ndarray  # (V, 3, 3)
    mesh_file: str | None = None


@dataclass
class _Result:
    index: int
    object_id: str
    records: list[dict]
    error: str | None = None
    landmark_names: tuple[str, ...] = ()


_WORKER: dict = {}


def _init_worker(
    cfg: RenderConfig, K: np.ndarray, root: str, backgrounds: list[Path], pool: bool = False, main_pid: int = 0
) -> None:
    """Per-process state: the EGL renderer, K, the dataset's temporary root, the background files."""
    if pool:  # Ctrl-C reaches the whole process group; only the parent should act on it
        import signal

        # never outlive the forkserver (which dies with the main process): no orphans after a SIGKILL
        die_with_parent(also_watch=main_pid or None)

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        # the geometry of a view is a few 4x4 products: one thread, the pool uses the cores
        import torch

        torch.set_num_threads(1)
    # Mesa's software rasterizer (llvmpipe, used when there is no GPU) otherwise starts
    # one thread per core in every worker; rasterizing a small image in the calling
    # thread is faster than synchronizing them, and workers already use the cores.
    # Only read when the first EGL display opens; a user's own setting wins.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    _WORKER.update(cfg=cfg, K=K, root=Path(root), backgrounds=backgrounds, renderer=Renderer(cfg.size, K, cfg.distance))


def _close_worker() -> None:
    if "renderer" in _WORKER:
        _WORKER.pop("renderer").close()


def instance_seeds(seed: int, index: int) -> dict[str, np.random.SeedSequence]:
    """The independent random streams of instance ``index`` of a dataset with ``seed``.

    Keys: ``cameras``, ``shape``, ``lights``, ``backgrounds``, ``views`` (lens, size,
    roll, off-centre draws), ``material``. Deriving everything
    from ``SeedSequence([seed, index])`` makes a dataset independent of how
    instances are spread over workers, and lets anyone rebuild an instance.
    """
    root = np.random.SeedSequence([seed, index])
    cams, inst, views = root.spawn(3)  # spawn keys are positional: the first two are those of spawn(2)
    shape, lights, backgrounds, material = inst.spawn(4)
    return {
        "cameras": cams,
        "shape": shape,
        "lights": lights,
        "backgrounds": backgrounds,
        "views": views,
        "material": material,
    }


def procedural_instance(category: str, seed: int, index: int) -> Instance:
    """Instance ``index`` of a procedural dataset rendered with ``seed`` (the same mesh and landmarks)."""
    instance = make_instance(category, np.random.default_rng(instance_seeds(seed, index)["shape"]))
    instance.mesh.metadata["kpn_procedural"] = True  # closed, outward-facing: one-sided rendering is safe
    return instance


def _render_job(job: _Job) -> _Result:
    """Build (or load) one instance, render and write its views; returns their records."""
    cfg: RenderConfig = _WORKER["cfg"]
    root, renderer = _WORKER["root"], _WORKER["renderer"]
    seeds = instance_seeds(cfg.seed, job.index)
    if job.mesh_file is None:
        instance = procedural_instance(cfg.category, cfg.seed, job.index)
    else:
        try:
            instance = load_mesh_file(job.mesh_file)
            instance = with_sidecar_landmarks(job.mesh_file, instance)
        except ValueError as e:
            return _Result(job.index, job.object_id, [], str(e))
    light_rng = np.random.default_rng(seeds["lights"])
    renderer.set_instance(instance, light_rng, draw_material(np.random.default_rng(seeds["material"]), cfg))
    bg_rng = np.random.default_rng(seeds["backgrounds"])
    files, photos = _WORKER["backgrounds"], []
    if files:
        picks = bg_rng.choice(len(files), size=min(BACKGROUNDS_PER_INSTANCE, len(files)), replace=False)
        photos = [p for p in (load_background(files[i], cfg.size) for i in picks) if p is not None]
    # Huffman-only deflate is faster than the default strategy and smaller on photos;
    # masks (two values) compress best with the default one.
    png_rgb = [
        cv2.IMWRITE_PNG_COMPRESSION,
        cfg.png_compression,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    ]
    png_mask = [cv2.IMWRITE_PNG_COMPRESSION, cfg.png_compression]
    (root / "images" / job.object_id).mkdir(parents=True, exist_ok=True)
    (root / "masks" / job.object_id).mkdir(parents=True, exist_ok=True)
    records = []
    digits = max(3, len(str(len(job.cams) - 1)))
    for k, (T, K) in enumerate(zip(job.cams, job.Ks, strict=True)):
        if k % 2 == 0:  # new lights for every pair; both views of a pair share them
            renderer.set_lights(
                draw_lights(light_rng, cfg.light_elevation_deg, cfg.light_intensity, cfg.light_colour, cfg.ambient)
            )
        view = renderer.render(T, K)
        mask = view.mask
        bg = random_crop(bg_rng, photos[int(bg_rng.integers(len(photos)))], cfg.size) if photos else None
        image = composite(view.rgb, view.alpha, bg)
        name = f"v{k:0{digits}d}.png"
        img_rel, mask_rel = f"images/{job.object_id}/{name}", f"masks/{job.object_id}/{name}"
        if not cv2.imwrite(str(root / img_rel), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), png_rgb):
            raise OSError(f"could not write {root / img_rel}")
        if not cv2.imwrite(str(root / mask_rel), mask.astype(np.uint8) * 255, png_mask):
            raise OSError(f"could not write {root / mask_rel}")
        extra = {}
        if instance.landmarks is not None:
            extra["landmarks_visible"] = [bool(v) for v in landmark_visibility(instance.landmarks, T, K, view.depth)]
        records.append(
            view_record(
                f"{job.object_id}-v{k:0{digits}d}", img_rel, mask_rel, K, T, job.object_id, instance.landmarks, **extra
            )
        )
    return _Result(job.index, job.object_id, records, landmark_names=tuple(instance.landmark_names))


def landmarks_file(mesh_file: str | os.PathLike) -> Path:
    """Where the landmarks of a mesh file may be: ``NAME.landmarks.json`` beside ``NAME.EXT``."""
    return Path(mesh_file).with_suffix(".landmarks.json")


def with_sidecar_landmarks(mesh_file: str | os.PathLike, instance: Instance) -> Instance:
    """``instance`` with the landmarks of its mesh file's ``NAME.landmarks.json``, if there is one.

    The file holds ``{"names": [L names], "points": [[x, y, z], ...]}`` in the mesh
    file's own coordinates; they get the same normalization as the mesh (rotation,
    centring, scale to longest side 2), fitted from the file's vertices to the loaded
    ones. Raises ValueError naming the file when it is malformed.
    """
    side = landmarks_file(mesh_file)
    if not side.is_file():
        return instance
    import json

    import trimesh

    try:
        data = json.loads(side.read_text())
        names = [str(n) for n in data["names"]]
        pts = np.asarray(data["points"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{side}: not a landmarks file ({type(e).__name__}: {e})") from None
    if pts.ndim != 2 or pts.shape != (len(names), 3) or not np.isfinite(pts).all() or not names:
        raise ValueError(f"{side}: needs 'names' (L) and 'points' (L, 3) finite, got {len(names)} names, {pts.shape}")
    raw = trimesh.load(mesh_file, force="mesh", process=False)
    used = np.unique(raw.faces)
    X = np.concatenate([raw.vertices[used], np.ones((len(used), 1))], 1)
    A, *_ = np.linalg.lstsq(X, instance.mesh.vertices[used], rcond=None)  # (4, 3): the normalization
    if np.abs(X @ A - instance.mesh.vertices[used]).max() > 1e-6:
        raise ValueError(f"{mesh_file}: could not follow the mesh normalization for its landmarks")
    lm = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ A
    return Instance(instance.mesh, lm, tuple(names), instance.source)


def object_id(cfg: RenderConfig, index: int, mesh_file: Path | None = None, mesh_root: Path | None = None) -> str:
    """Instance id: ``<category>-s<seed>-<index>`` for procedural shapes (disjoint across
    seeds), the file's path under the mesh root (slashes as '_') for mesh files."""
    if mesh_file is None:
        return f"{cfg.category}-s{cfg.seed}-{index:06d}"
    rel = mesh_file.relative_to(mesh_root)
    if rel.name == "model_normalized.obj" and rel.parent.name == "models":  # ShapeNet: <synset>/<model id>/models/
        rel = rel.parent.parent
    else:
        rel = rel.with_suffix("")
    return "_".join(rel.parts)


def split_of(rel_path: str, test_fraction: float) -> str:
    """``test`` or ``train`` for a mesh file, from a stable hash (CRC32) of its relative path."""
    return "test" if zlib.crc32(rel_path.encode()) / 2**32 < test_fraction else "train"


def _mesh_sources(cfg: RenderConfig) -> tuple[Path | None, list[Path | None]]:
    """The mesh root and the list of mesh files to render (``[None] * M`` for procedural)."""
    if cfg.meshes is None:
        return None, [None] * (cfg.models or 100)
    root = Path(cfg.meshes)
    files = discover_mesh_files(root)
    if cfg.split != "all":
        files = [f for f in files if split_of(f.relative_to(root).as_posix(), cfg.test_fraction) == cfg.split]
    if not files:
        where = "" if cfg.split == "all" else f" in split {cfg.split!r}"
        raise ValueError(f"--meshes {root}: no mesh files ({' '.join(MESH_SUFFIXES)}){where}")
    return root, files[: cfg.models] if cfg.models else files


def _jobs(cfg: RenderConfig, mesh_root: Path | None, sources: list[Path | None]) -> Iterator[_Job]:
    for i, src in enumerate(sources):
        seeds = instance_seeds(cfg.seed, i)
        cams, Ks = sample_views(
            np.random.default_rng(seeds["cameras"]), np.random.default_rng(seeds["views"]), 2 * cfg.pairs_per_model, cfg
        )
        yield _Job(i, object_id(cfg, i, src, mesh_root), cams, Ks, None if src is None else str(src))


def _run_jobs(cfg: RenderConfig, root: Path, backgrounds: list[Path], jobs: Iterator[_Job]) -> Iterator[_Result]:
    """Results in job order, from this process (workers == 1) or a process pool.

    Workers come from a forkserver: they start from a clean process (no inherited
    EGL context or torch threads) and each opens its own EGL context. A worker that
    dies makes the pool raise BrokenProcessPool instead of hanging. The forkserver
    and the workers die with this process (``kpn_core.procs.die_with_parent``), so a
    SIGKILL leaves no orphans.
    """
    K = intrinsics(cfg)
    if cfg.workers == 1:
        _init_worker(cfg, K, str(root), backgrounds)
        try:
            yield from map(_render_job, jobs)
        finally:
            _close_worker()
        return
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["kpn_core._forkserver_guard", "kpn_core.render"])
    with concurrent.futures.ProcessPoolExecutor(
        cfg.workers,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(cfg, K, str(root), backgrounds, True, os.getpid()),
    ) as pool:
        window: collections.deque = collections.deque()
        try:
            for job in jobs:
                window.append(pool.submit(_render_job, job))
                if len(window) >= 3 * cfg.workers:
                    yield window.popleft().result()
            while window:
                yield window.popleft().result()
        except BaseException:
            for f in window:
                f.cancel()
            raise


# ----------------------------------------------------------------------------- preview


def preview_sheet(root: str | os.PathLike, records: list[dict], columns: int = 8, min_size: int = 128) -> np.ndarray:
    """A contact sheet of views with their landmarks drawn.

    Visible landmarks are discs, occluded ones rings (``landmarks_visible``), in the
    colours kpn_core.viz fixes per landmark index. Tiles smaller than ``min_size``
    are enlarged (nearest neighbour) so the points stay readable.

    Args:
        root: dataset directory the records' paths are relative to.
        records: views.jsonl records (dicts), in the order to show.
    Returns:
        (H, W, 3) uint8 RGB.
    """
    from .data import read_rgb
    from .viz import contact_sheet, draw_points

    tiles = []
    for rec in records:
        img = read_rgb(Path(root) / rec["image"])
        scale = max(1, -(-min_size // img.shape[0]))
        if scale > 1:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        if rec.get("landmarks") is not None:
            T, K = np.asarray(rec["cam_from_world"]), np.asarray(rec["K"])
            uv = project(transform_points(T, np.asarray(rec["landmarks"])), K)
            uv = (uv + 0.5) * scale - 0.5  # pixel-centre convention survives the upscale
            vis = rec.get("landmarks_visible")
            img = draw_points(img, uv, visible=None if vis is None else np.array(vis))
        tiles.append(img)
    return contact_sheet(tiles, columns=columns)


def _preview_pick(picked: list[dict], records: list[dict], max_views: int) -> None:
    """Keep the first pair of each object (up to ``max_views`` views) for the preview."""
    if len(picked) + 2 <= max_views and len(records) >= 2:
        picked += records[:2]


# ----------------------------------------------------------------------------- entry point


def dataset_meta(cfg: RenderConfig) -> dict:
    """meta.json content of a rendered dataset (without format/version, which the writer adds)."""
    procedural = cfg.meshes is None
    return {
        "image_size": [cfg.size, cfg.size],
        "category": cfg.category,
        "source": "render",
        "landmark_names": list(LANDMARK_NAMES[cfg.category]) if procedural else [],
        "canonical_frame": True,
        "seed": cfg.seed,
        "generator": {"name": "kpn render", "shapes": "procedural" if procedural else "mesh files", **asdict(cfg)},
    }


def render_dataset(
    out: str | os.PathLike,
    config: RenderConfig | None = None,
    *,
    overwrite: bool = False,
    progress: bool = True,
    **fields,
) -> Path:
    """Render a dataset (format v1) into ``out``, atomically.

    Examples::

        render_dataset("data/cars", category="car", models=100, pairs_per_model=100)
        render_dataset(tmp, category="chair", models=2, pairs_per_model=2, size=64, seed=1, backgrounds="none")

    Args:
        out: dataset directory to create (must not exist unless ``overwrite``).
        config: a full :class:`RenderConfig`; ``fields`` override its fields (or the
            defaults when ``config`` is None).
        overwrite: replace an existing ``out`` (only once the new dataset is complete).
        progress: show a tqdm progress bar.
    Returns:
        ``out``. Views are ``images/<object>/vNNN.png`` with masks under ``masks/``;
        view 2k and 2k+1 of an object form its k-th pair.
    Raises:
        ValueError / FileNotFoundError / FileExistsError: bad settings or paths, or no
        loadable mesh; nothing is left at ``out`` on any failure or interrupt.
    """
    from tqdm import tqdm

    cfg = RenderConfig(**{**(asdict(config) if config else {}), **fields}).validate()
    for name in (
        "elevation_deg",
        "roll_deg",
        "light_elevation_deg",
        "light_intensity",
        "ambient",
        "roughness",
        "metallic",
    ):
        setattr(cfg, name, tuple(getattr(cfg, name)))
    if not isinstance(cfg.fov_deg, (int, float)):
        cfg.fov_deg = tuple(cfg.fov_deg)
    mesh_root, sources = _mesh_sources(cfg)  # before the writer: bad paths fail early
    backgrounds = background_files(cfg.backgrounds)
    if backgrounds and not any(load_background(p, cfg.size) is not None for p in backgrounds):
        # stops at the first photo that loads; when none does, every view would be rendered on black
        raise ValueError(
            f"--backgrounds {cfg.backgrounds}: none of its {len(backgrounds)} image file(s) can be read "
            f"(use --backgrounds none for black on purpose)"
        )
    n_views = 0
    with DatasetWriter(out, dataset_meta(cfg), overwrite=overwrite) as writer:
        failed: list[str] = []
        picked: list[dict] = []
        names_seen: dict[str, tuple[str, ...]] = {}
        bar = tqdm(
            total=len(sources) * 2 * cfg.pairs_per_model,
            unit="img",
            disable=not progress,
            desc=f"render {cfg.category}",
        )
        with bar:
            for res in _run_jobs(cfg, writer.root, backgrounds, _jobs(cfg, mesh_root, sources)):
                if res.error:
                    failed.append(res.error)
                    logger.warning("skipping mesh: %s", res.error)
                    bar.total -= 2 * cfg.pairs_per_model
                    bar.refresh()
                    continue
                names_seen[res.object_id] = res.landmark_names
                for rec in res.records:
                    writer.add_view(rec)
                for k in range(0, len(res.records), 2):
                    writer.add_pair(res.records[k]["id"], res.records[k + 1]["id"])
                n_views += len(res.records)
                _preview_pick(picked, res.records, PREVIEW_VIEWS)
                bar.update(len(res.records))
        if failed:
            logger.warning("skipped %d of %d mesh files under %s", len(failed), len(sources), mesh_root)
        if n_views == 0:
            raise ValueError(f"--meshes {mesh_root}: no loadable mesh among {len(sources)} files")
        if mesh_root is not None:
            kinds = set(names_seen.values())
            if len(kinds) > 1:
                obj = next(o for o, n in names_seen.items() if n != names_seen[next(iter(names_seen))])
                raise ValueError(
                    f"--meshes {mesh_root}: {obj} has other landmarks than the first file "
                    "(every file needs the same NAME.landmarks.json names, or none has one)"
                )
            writer.meta["landmark_names"] = list(kinds.pop())
        writer.meta["generator"]["rendered_models"] = len(sources) - len(failed)
        writer.meta["generator"]["skipped_meshes"] = len(failed)
        if cfg.preview:
            from .viz import save_png

            save_png(writer.root / "preview.png", preview_sheet(writer.root, picked))
    logger.info("wrote %d views of %d models to %s", n_views, len(sources) - len(failed), out)
    return Path(out)
