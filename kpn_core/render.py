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
the camera model (with its domain randomisation) is kpn_core.cameras, the instances
(ids, seeds, sidecar landmarks, materials) kpn_core.instances, and the per-instance jobs
that worker processes run kpn_core.render_pool. This module is the dataset generator
itself: its config, the choice of mesh files, the preview and :func:`render_dataset`.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless; must precede any OpenGL import

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from . import config as kpn_config
from .cameras import view_distance
from .dataset_writer import DatasetWriter
from .geometry import project, transform_points
from .instances import split_of
from .photos import background_files, load_background
from .render_pool import instance_jobs, run_jobs
from .shapes import CATEGORIES, LANDMARK_NAMES, MESH_SUFFIXES, discover_mesh_files

logger = logging.getLogger(__name__)
SPLITS = ("all", "train", "test")  # of mesh files (RenderConfig.split)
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


# ----------------------------------------------------------------------------- mesh files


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
            for res in run_jobs(cfg, writer.root, backgrounds, instance_jobs(cfg, mesh_root, sources)):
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
