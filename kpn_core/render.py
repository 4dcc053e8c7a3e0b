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
this module (about 500 lines) is the dataset generator itself: its config, the camera
model, the per-instance jobs that worker processes run, and the preview sheet.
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
from .renderer import Renderer, landmark_visibility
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
    lo, hi = (math.radians(min(e, MAX_ELEVATION_DEG)) for e in cfg.elevation_deg)
    elev = np.arcsin(rng.uniform(math.sin(lo), math.sin(hi), n))
    azim = rng.uniform(0.0, 2 * math.pi, n)
    eye = cfg.distance * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    shift = rng.uniform(-1.0, 1.0, (n, 3)) * jitter_scale(cfg)
    up = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    # the orientation looking from eye at the origin, the centre moved by shift
    T = look_at(eye, np.zeros((n, 3)), up)
    T[:, :3, 3] = -np.einsum("nij,nj->ni", T[:, :3, :3], eye + shift)
    return T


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
    cfg.elevation_deg = tuple(cfg.elevation_deg)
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
