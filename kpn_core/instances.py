"""The instances of a rendered dataset: their ids, random streams, shapes and materials.

Instance ``index`` of a dataset with ``seed`` draws everything from its own
``SeedSequence([seed, index])`` (:func:`instance_seeds`), so anyone can rebuild it
(:func:`procedural_instance`); mesh files bring their landmarks in a sidecar file
(:func:`with_sidecar_landmarks`) and are split into train and test by a hash of their path
(:func:`split_of`).
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .shapes import Instance, make_instance

if TYPE_CHECKING:
    from .render import RenderConfig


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


def draw_material(rng: np.random.Generator, cfg: RenderConfig):
    """Per-instance surface parameters (:class:`kpn_core.renderer.Material`)."""
    from .renderer import Material

    tint = 1.0 - rng.uniform(0.0, cfg.material_tint, 3) if cfg.material_tint > 0 else np.ones(3)
    return Material(
        tuple(float(t) for t in tint), float(rng.uniform(*cfg.roughness)), float(rng.uniform(*cfg.metallic))
    )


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
