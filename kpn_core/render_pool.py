"""The render jobs: one per instance, run in this process or in a pool of worker processes.

The parent derives each job (its object id, cameras and intrinsics) from the seed; a
worker builds or loads the instance, renders its views, composites them on background
photos and writes the PNGs into the dataset's temporary root, returning the views'
records for the parent's :class:`kpn_core.dataset_writer.DatasetWriter`.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless; must precede any OpenGL import

import collections
import concurrent.futures
import multiprocessing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .cameras import intrinsics, sample_views
from .dataset_writer import view_record
from .instances import draw_material, instance_seeds, object_id, procedural_instance, with_sidecar_landmarks
from .photos import composite, load_background, random_crop
from .procs import die_with_parent
from .renderer import Renderer, draw_lights, landmark_visibility
from .shapes import load_mesh_file

if TYPE_CHECKING:
    from .render import RenderConfig

BACKGROUNDS_PER_INSTANCE = 4  # photos an instance's views crop from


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


def instance_jobs(cfg: RenderConfig, mesh_root: Path | None, sources: list[Path | None]) -> Iterator[_Job]:
    """One job per source (mesh file, or None for procedural), its cameras drawn from the instance's seeds."""
    for i, src in enumerate(sources):
        seeds = instance_seeds(cfg.seed, i)
        cams, Ks = sample_views(
            np.random.default_rng(seeds["cameras"]), np.random.default_rng(seeds["views"]), 2 * cfg.pairs_per_model, cfg
        )
        yield _Job(i, object_id(cfg, i, src, mesh_root), cams, Ks, None if src is None else str(src))


def run_jobs(cfg: RenderConfig, root: Path, backgrounds: list[Path], jobs: Iterator[_Job]) -> Iterator[_Result]:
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
