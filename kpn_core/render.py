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
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless; must precede any OpenGL import

import collections
import concurrent.futures
import contextlib
import functools
import logging
import math
import multiprocessing
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from . import config as kpn_config
from .dataset import DatasetWriter, view_record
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

# The colour photographs among scikit-image's bundled data (the rest are grey,
# synthetic charts or logos). They install with the package, so the default
# backgrounds need no download.
BUILTIN_BACKGROUNDS = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "motorcycle_left.png",
    "motorcycle_right.png",
    "retina.jpg",
    "rocket.jpg",
)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
# Half-width of the paper's view at the object (distance 30, 5-degree field of view):
# its jitter of 0.2 is relative to this, and ours is rescaled to the same fraction.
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
        if not 0.5 <= self.fov_deg <= 120:
            raise ValueError(f"fov_deg must be in [0.5, 120], got {self.fov_deg}")
        if self.distance <= 1.8:
            raise ValueError(
                f"distance must exceed 1.8 (the object's bounding radius is up to sqrt(3)), got {self.distance}"
            )
        if self.jitter < 0:
            raise ValueError(f"jitter must be non-negative, got {self.jitter}")
        lo, hi = self.elevation_deg
        if not -90 <= lo <= hi <= 90:
            raise ValueError(f"elevation_deg must be (min, max) within [-90, 90], got {self.elevation_deg}")
        if self.split not in ("all", "train", "test"):
            raise ValueError(f"split must be all, train or test, got {self.split!r}")
        if self.split != "all" and self.meshes is None:
            raise ValueError("split applies to --meshes; procedural sets are split by seed (use another --seed)")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be in [0, 9], got {self.png_compression}")
        return self


# ----------------------------------------------------------------------------- cameras


def intrinsics(cfg: RenderConfig) -> np.ndarray:
    """(3, 3) float64 K of the stored images (pixel-centre convention, centred)."""
    from .geometry import intrinsics_from_fov

    return intrinsics_from_fov(cfg.fov_deg, cfg.size, cfg.size).numpy()


def jitter_scale(cfg: RenderConfig) -> float:
    """Camera shift bound in object units: ``jitter`` rescaled from the paper's framing to ours."""
    return cfg.jitter * cfg.distance * math.tan(math.radians(cfg.fov_deg) / 2) / PAPER_HALF_WIDTH


def sample_cameras(rng: np.random.Generator, n: int, cfg: RenderConfig) -> np.ndarray:
    """Random cam_from_world matrices, the paper's viewpoint model.

    The viewing direction is uniform by area on the spherical zone between the
    elevations ``cfg.elevation_deg`` (sin(elevation) uniform) with uniform azimuth;
    the camera looks at the origin with up = +z, then its centre moves by
    U[-s, s]^3 (s = :func:`jitter_scale`) while its orientation stays.

    Returns:
        (n, 4, 4) float64 cam_from_world (OpenCV axes).
    """
    import torch

    from .geometry import look_at

    lo, hi = (math.radians(min(e, MAX_ELEVATION_DEG)) for e in cfg.elevation_deg)
    elev = np.arcsin(rng.uniform(math.sin(lo), math.sin(hi), n))
    azim = rng.uniform(0.0, 2 * math.pi, n)
    eye = cfg.distance * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    shift = rng.uniform(-1.0, 1.0, (n, 3)) * jitter_scale(cfg)
    T = look_at(
        torch.from_numpy(eye),
        torch.zeros(n, 3, dtype=torch.float64),
        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n, 3),
    ).numpy()
    R = T[:, :3, :3]
    T[:, :3, 3] = -np.einsum("nij,nj->ni", R, eye + shift)  # move the centre, keep the aim
    return T


def gl_camera_pose(cam_from_world: np.ndarray) -> np.ndarray:
    """pyrender/OpenGL camera node pose (world_from_cam, camera looking down -z, y up).

    Args:
        cam_from_world: (4, 4) OpenCV extrinsics.
    Returns:
        (4, 4) world_from_cam_gl = inv(cam_from_world) @ diag(1, -1, -1, 1).
    """
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    pose = np.eye(4)
    pose[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = -R.T @ t
    return pose


# ----------------------------------------------------------------------------- renderer


def _light_pose(direction: np.ndarray) -> np.ndarray:
    """Pose of a pyrender directional light shining along ``direction`` (its -z axis)."""
    z = -direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    return pose


def pyrender_mesh(mesh):
    """A pyrender Mesh of a trimesh, flat-shaded, with its texture or colours.

    Vertices are duplicated per face with the face normal (flat shading: robust to
    files with missing or inconsistent normals); one-sided only for our own closed,
    outward-oriented procedural meshes, double-sided for files.
    """
    import pyrender
    import trimesh

    tri = mesh.vertices[mesh.faces].reshape(-1, 3)
    normals = np.repeat(mesh.face_normals, 3, axis=0)
    visual = mesh.visual
    image = None
    if (
        isinstance(visual, trimesh.visual.TextureVisuals)
        and visual.uv is not None
        and len(visual.uv) == len(mesh.vertices)
    ):
        mat = visual.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
    procedural = mesh.metadata.get("kpn_procedural", False)
    if image is not None:
        tex = pyrender.Texture(source=np.asarray(image.convert("RGB")), source_channels="RGB")
        material = pyrender.MetallicRoughnessMaterial(
            baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=0.7, doubleSided=not procedural
        )
        prim = pyrender.Primitive(
            positions=tri, normals=normals, texcoord_0=visual.uv[mesh.faces].reshape(-1, 2), material=material
        )
    else:
        colors = None
        with contextlib.suppress(Exception):  # visuals trimesh cannot turn into colours: render grey
            colors = np.repeat(np.asarray(visual.face_colors)[:, :3], 3, axis=0).astype(np.float32) / 255.0
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0] if colors is not None else [0.6, 0.6, 0.6, 1.0],
            metallicFactor=0.0,
            roughnessFactor=0.7,
            doubleSided=True,
        )
        prim = pyrender.Primitive(positions=tri, normals=normals, color_0=colors, material=material)
    return pyrender.Mesh(primitives=[prim])


class Rendering(NamedTuple):
    """One rendered view (or a stack of them, with a leading V axis).

    pyrender draws into a 4x multisampled buffer: colour and alpha are averaged over
    the 4 samples of a pixel (anti-aliased edges), depth is copied from one sample.

    Attributes:
        rgb: (H, W, 3) uint8 object colour premultiplied by coverage (black where empty).
        alpha: (H, W) uint8 coverage of the pixel by the object, 0-255.
        depth: (H, W) float32 camera-frame z, 0 where empty; sampled at MSAA sample 0,
            which sits at DEPTH_SAMPLE_OFFSET from the pixel centre.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool silhouette: pixels at least half covered (their centre, for straight edges)."""
        return self.alpha >= 128


# Where the depth value of a pixel is measured, in pixels (du, dv) from its centre:
# sample 0 of the standard 4x MSAA pattern (measured on Mesa llvmpipe; tests check it).
DEPTH_SAMPLE_OFFSET = (-0.125, 0.375)


class Renderer:
    """An offscreen EGL renderer of one instance at a time (one per process).

    Usage::

        r = Renderer(128, K)                # or Renderer((480, 640), K): (H, W)
        r.set_instance(instance, rng)   # lights drawn from rng
        view = r.render(cam_from_world)   # a Rendering
    """

    def __init__(
        self, size: int | tuple[int, int], K: np.ndarray, distance: float = kpn_config.DEFAULT_CAMERA_DISTANCE
    ):
        """
        Args:
            size: image side, or (H, W) for non-square images.
            K: (3, 3) intrinsics in pixels of that image (OpenCV pixel-centre convention).
            distance: typical camera distance; sets the near/far planes around the object.
        """
        import pyrender

        self.height, self.width = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.K = np.asarray(K, dtype=np.float64)
        # pyrender's intrinsics put pixel *edges* at integers (OpenGL window
        # coordinates); ours put pixel centres there, hence the half-pixel shift.
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2] + 0.5, self.K[1, 2] + 0.5
        self.camera = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=max(0.05, distance - 2.5), zfar=distance + 3.0)
        self._flags = pyrender.RenderFlags.RGBA
        self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        self._scene = None
        self._cam_node = None

    def set_instance(self, instance: Instance, rng: np.random.Generator) -> None:
        """Build the scene of ``instance`` with lights drawn from ``rng``."""
        import pyrender

        scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=np.full(3, rng.uniform(0.25, 0.4)))
        scene.add(pyrender_mesh(instance.mesh))
        az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(35, 75))
        key = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        scene.add(pyrender.DirectionalLight(intensity=rng.uniform(2.5, 3.5)), pose=_light_pose(key))
        scene.add(
            pyrender.DirectionalLight(intensity=rng.uniform(1.0, 1.8)), pose=_light_pose(np.array([0.0, 0.0, -1.0]))
        )
        self._cam_node = scene.add(self.camera, pose=np.eye(4))
        self._scene = scene

    def render(self, cam_from_world: np.ndarray) -> Rendering:
        """Render the current instance seen by the OpenCV camera ``cam_from_world`` (4, 4)."""
        if self._scene is None:
            raise RuntimeError("Renderer.render called before set_instance")
        self._scene.set_pose(self._cam_node, gl_camera_pose(cam_from_world))
        rgba, depth = self._renderer.render(self._scene, flags=self._flags)
        return Rendering(rgba[..., :3], rgba[..., 3], depth)

    def close(self) -> None:
        self._renderer.delete()


def render_views(
    instance: Instance, cams: np.ndarray, K: np.ndarray, size: int | tuple[int, int], seed: int = 0
) -> Rendering:
    """Render an instance from several cameras (for tests and tools).

    Args:
        instance: what to render.
        cams: (V, 4, 4) cam_from_world.
        K: (3, 3) intrinsics of the image.
        size: image side, or (H, W).
        seed: draws the lights.
    Returns:
        a :class:`Rendering` of stacked arrays with a leading V axis.
    """
    r = Renderer(size, K, float(np.median(np.linalg.norm(cams[:, :3, 3], axis=-1))))
    try:
        r.set_instance(instance, np.random.default_rng(seed))
        out = [r.render(T) for T in cams]
    finally:
        r.close()
    return Rendering(*(np.stack(x) for x in zip(*out, strict=True)))


# ----------------------------------------------------------------------------- backgrounds


def builtin_background_files() -> list[Path]:
    """Paths of the builtin background photos (scikit-image's data directory)."""
    import skimage

    root = Path(skimage.__file__).parent / "data"
    files = [root / name for name in BUILTIN_BACKGROUNDS if (root / name).is_file()]
    if not files:
        raise FileNotFoundError(f"no builtin background photos found in {root} (is scikit-image installed?)")
    return files


def background_files(spec: str) -> list[Path]:
    """Background image files of ``builtin``, ``none`` (empty list) or a directory."""
    if spec == "none":
        return []
    if spec == "builtin":
        return builtin_background_files()
    root = Path(spec)
    if not root.is_dir():
        raise FileNotFoundError(f"--backgrounds {spec}: not a directory (or 'builtin' / 'none')")
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"--backgrounds {spec}: no images ({', '.join(IMAGE_SUFFIXES)}) found")
    return files


@functools.lru_cache(maxsize=64)
def load_background(path: Path, size: int) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB photo with its short side scaled down to ``2 * size``; None if unreadable.

    Scaling once on load keeps every later crop-and-resize cheap; crops then span
    between 2/3 and 2 output sizes of the photo, a mild zoom range.
    """
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or min(img.shape[:2]) < 16:
        logger.warning("skipping unreadable background %s", path)
        return None
    s = 2 * size / min(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def random_crop(rng: np.random.Generator, photo: np.ndarray, size: int) -> np.ndarray:
    """A random square crop (a third to all of the short side), flipped at random, resized to size x size."""
    h, w = photo.shape[:2]
    side = int(rng.uniform(1 / 3, 1.0) * min(h, w))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = photo[y0 : y0 + side, x0 : x0 + side]
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if side > 2 * size else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interp)


def composite(rgb: np.ndarray, alpha: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """Put the object over a background: ``rgb + (1 - alpha) * background``.

    Args:
        rgb: (H, W, 3) uint8 object colour premultiplied by coverage (as rendered).
        alpha: (H, W) uint8 coverage.
        background: (H, W, 3) uint8, or None for black.
    Returns:
        (H, W, 3) uint8; anti-aliased edges blend into the photo instead of a dark fringe.
    """
    if background is None:
        return rgb
    a3 = cv2.merge([alpha, alpha, alpha])
    # cv2 arithmetic saturates and rounds in C: bg - bg * a / 255 + rgb, no float images
    return cv2.add(rgb, cv2.subtract(background, cv2.multiply(background, a3, scale=1.0 / 255.0)))


# ----------------------------------------------------------------------------- landmarks


def landmark_visibility(
    landmarks: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray, depth: np.ndarray, tol: float = 0.04
) -> np.ndarray:
    """Which landmarks are seen: in the image and not hidden behind the rendered surface.

    A landmark counts as visible when some rendered depth in its 3x3 pixel
    neighbourhood lies within ``tol`` (object units) of its own depth; the
    neighbourhood tolerates landmarks on silhouette edges and corners.

    Args:
        landmarks: (L, 3) object frame.
        cam_from_world: (4, 4).
        K: (3, 3).
        depth: (H, W) rendered z, 0 = background.
    Returns:
        (L,) bool.
    """
    p = landmarks @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = p[:, 2]
    uv = (p @ K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
    h, w = depth.shape
    c, r = np.round(uv).astype(np.int64).T  # (L,) pixel of each landmark
    inside = (z > 0) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
    padded = np.pad(depth, 1)  # zeros = background around the border
    offsets = np.array([(dr, dc) for dr in (0, 1, 2) for dc in (0, 1, 2)])
    rows = np.clip(r, 0, h - 1)[:, None] + offsets[:, 0]
    cols = np.clip(c, 0, w - 1)[:, None] + offsets[:, 1]
    win = padded[rows, cols]  # (L, 9) rendered depths around each landmark
    on = win > 0
    near = np.where(on, np.abs(win - z[:, None]) < tol, False).any(1)
    in_front = np.where(on, z[:, None] < win, True).all(1)  # nearer than every surface around it
    return inside & on.any(1) & (near | in_front)


# ----------------------------------------------------------------------------- jobs


@dataclass
class _Job:
    """One instance to render: all a worker needs, derived in the parent from the seed."""

    index: int
    object_id: str
    cams: np.ndarray  # (V, 4, 4)
    mesh_file: str | None = None


@dataclass
class _Result:
    index: int
    object_id: str
    records: list[dict]
    error: str | None = None


_WORKER: dict = {}


def _init_worker(cfg: RenderConfig, K: np.ndarray, root: str, backgrounds: list[Path], pool: bool = False) -> None:
    """Per-process state: the EGL renderer, K, the dataset's temporary root, the background files."""
    if pool:  # Ctrl-C reaches the whole process group; only the parent should act on it
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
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

    Keys: ``cameras``, ``shape``, ``lights``, ``backgrounds``. Deriving everything
    from ``SeedSequence([seed, index])`` makes a dataset independent of how
    instances are spread over workers, and lets anyone rebuild an instance.
    """
    cams, inst = np.random.SeedSequence([seed, index]).spawn(2)
    shape, lights, backgrounds = inst.spawn(3)
    return {"cameras": cams, "shape": shape, "lights": lights, "backgrounds": backgrounds}


def procedural_instance(category: str, seed: int, index: int) -> Instance:
    """Instance ``index`` of a procedural dataset rendered with ``seed`` (the same mesh and landmarks)."""
    instance = make_instance(category, np.random.default_rng(instance_seeds(seed, index)["shape"]))
    instance.mesh.metadata["kpn_procedural"] = True  # closed, outward-facing: one-sided rendering is safe
    return instance


def _render_job(job: _Job) -> _Result:
    """Build (or load) one instance, render and write its views; returns their records."""
    cfg: RenderConfig = _WORKER["cfg"]
    K, root, renderer = _WORKER["K"], _WORKER["root"], _WORKER["renderer"]
    seeds = instance_seeds(cfg.seed, job.index)
    if job.mesh_file is None:
        instance = procedural_instance(cfg.category, cfg.seed, job.index)
    else:
        try:
            instance = load_mesh_file(job.mesh_file)
        except ValueError as e:
            return _Result(job.index, job.object_id, [], str(e))
    renderer.set_instance(instance, np.random.default_rng(seeds["lights"]))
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
    for k, T in enumerate(job.cams):
        view = renderer.render(T)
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
    return _Result(job.index, job.object_id, records)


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
        cams = sample_cameras(
            np.random.default_rng(instance_seeds(cfg.seed, i)["cameras"]), 2 * cfg.pairs_per_model, cfg
        )
        yield _Job(i, object_id(cfg, i, src, mesh_root), cams, None if src is None else str(src))


def _run_jobs(cfg: RenderConfig, root: Path, backgrounds: list[Path], jobs: Iterator[_Job]) -> Iterator[_Result]:
    """Results in job order, from this process (workers == 1) or a process pool.

    Workers come from a forkserver: they start from a clean process (no inherited
    EGL context or torch threads) and each opens its own EGL context. A worker that
    dies makes the pool raise BrokenProcessPool instead of hanging.
    """
    K = intrinsics(cfg)  # here, so workers never import torch (kpn_core.geometry)
    if cfg.workers == 1:
        _init_worker(cfg, K, str(root), backgrounds)
        try:
            yield from map(_render_job, jobs)
        finally:
            _close_worker()
        return
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["kpn_core.render"])
    with concurrent.futures.ProcessPoolExecutor(
        cfg.workers, mp_context=ctx, initializer=_init_worker, initargs=(cfg, K, str(root), backgrounds, True)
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
            p = np.asarray(rec["landmarks"]) @ T[:3, :3].T + T[:3, 3]
            uv = (p @ K.T)[:, :2] / p[:, 2:3]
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
    cfg.elevation_deg = tuple(cfg.elevation_deg)
    mesh_root, sources = _mesh_sources(cfg)  # before the writer: bad paths fail early
    backgrounds = background_files(cfg.backgrounds)
    n_views = 0
    with DatasetWriter(out, dataset_meta(cfg), overwrite=overwrite) as writer:
        failed: list[str] = []
        picked: list[dict] = []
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
        writer.meta["generator"]["rendered_models"] = len(sources) - len(failed)
        writer.meta["generator"]["skipped_meshes"] = len(failed)
        if cfg.preview:
            from .viz import save_png

            save_png(writer.root / "preview.png", preview_sheet(writer.root, picked))
    logger.info("wrote %d views of %d models to %s", n_views, len(sources) - len(failed), out)
    return Path(out)
