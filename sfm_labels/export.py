"""Output stage: pair selection, the kpn dataset, report.json and the trajectory picture."""
from __future__ import annotations

import os
from itertools import combinations
from pathlib import Path

import numpy as np

from kpn_core import files


def parse_pairs(spec: str) -> str | int:
    """``all``, ``sequential`` or a positive integer N (pairs at most N apart in input order).

    Raises:
        ValueError: anything else.
    """
    if spec in ("all", "sequential"):
        return spec
    try:
        n = int(spec)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--pairs must be all, sequential or a positive integer, got {spec!r}")
    return n


def select_pairs(names: list[str], mode: str | int) -> list[tuple[str, str]]:
    """Candidate training pairs among views in input order (each unordered pair once, a before b).

    ``all``: every pair; ``sequential``: consecutive views; N: views at most N apart.
    """
    if mode == "all":
        return list(combinations(names, 2))
    gap = 1 if mode == "sequential" else int(mode)
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(i + gap + 1, len(names)))]


def sfm_meta(size: int, category: str) -> dict:
    """meta.json fields of an SfM-labelled dataset (besides format and version).

    SfM labels have no landmarks and no canonical object frame: the world frame is
    whatever the normalization made of the reconstruction (docs/sfm.md).
    """
    from kpn_core.config import DEFAULT_CAMERA_DISTANCE

    return {
        "image_size": [size, size],
        "category": category,
        "source": "sfm",
        "landmark_names": [],
        "canonical_frame": False,
        "camera_distance": DEFAULT_CAMERA_DISTANCE,
    }


def write_json(path: str | os.PathLike, data: dict) -> Path:
    """Write strict JSON atomically (kpn_core.files), numpy scalars and arrays as numbers and
    lists, non-finite numbers (e.g. the reprojection error of a model without points) as null."""
    return files.write_json(path, data, default=_json_default, nonfinite="null")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def plot_trajectory(
    path: str | os.PathLike,
    centers: np.ndarray,
    view_dirs: np.ndarray,
    points: np.ndarray,
    object_mask: np.ndarray,
    title: str = "",
) -> Path:
    """Top (x-y) and side (x-z) views of the camera path and the sparse points, as PNG.

    Args:
        centers: (N, 3) camera centres in input order (normalized world frame, z up).
        view_dirs: (N, 3) unit viewing directions.
        points: (P, 3) sparse points; object_mask: (P,) bool object points.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = 1.5 * float(np.max(np.abs(centers))) if len(centers) else 1.0
    near = np.all(np.abs(points) <= extent, axis=1)
    arrow = 0.12 * extent
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), dpi=100)
    for ax, (i, j, label) in zip(axes, [(0, 1, "top view (x, y)"), (0, 2, "side view (x, z)")], strict=True):
        ax.scatter(points[near & ~object_mask, i], points[near & ~object_mask, j], s=1, c="0.7", lw=0, label="scene")
        ax.scatter(points[object_mask, i], points[object_mask, j], s=3, c="tab:orange", lw=0, label="object")
        ax.plot(centers[:, i], centers[:, j], "-", c="tab:blue", lw=0.8, alpha=0.6)
        ax.quiver(centers[:, i], centers[:, j], view_dirs[:, i] * arrow, view_dirs[:, j] * arrow,
                  color="tab:blue", angles="xy", scale_units="xy", scale=1, width=0.004)
        ax.scatter(centers[:1, i], centers[:1, j], s=30, c="tab:green", zorder=3, label="first camera")
        ax.scatter([0], [0], marker="+", s=80, c="k", zorder=3, label="object centre")
        ax.set_aspect("equal")
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_title(label, fontsize=10)
        ax.grid(True, lw=0.3)
    axes[0].legend(loc="lower left", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def export_dataset(
    out: str | os.PathLike,
    meta: dict,
    views,
    pairs,
    finish,
    overwrite: bool = False,
) -> Path:
    """Write a kpn dataset atomically (``kpn_core.dataset_writer.DatasetWriter``).

    Args:
        out: dataset directory; nothing appears there unless everything was written.
        meta: meta.json fields besides format and version.
        views: iterable of (view_id, rgb (S, S, 3) uint8, mask (S, S) bool or None,
            K (3, 3), cam_from_world (4, 4), object_id, extra record fields).
        pairs: iterable of (a, b) view ids, consumed after the views.
        finish: callable(root: Path) that writes the extra files (report, picture)
            into the temporary root just before the commit.
    Returns:
        ``out``.
    """
    from kpn_core.dataset_writer import DatasetWriter, view_record

    with DatasetWriter(out, meta, overwrite=overwrite) as w:
        for view_id, rgb, mask, K, T, object_id, extra in views:
            image = w.write_image(f"images/{view_id}.png", rgb)
            mask_rel = None if mask is None else w.write_image(f"masks/{view_id}.png", mask.astype(np.uint8) * 255)
            w.add_view(view_record(view_id, image, mask_rel, K, T, object_id, **extra))
        for a, b in pairs:
            w.add_pair(a, b)
        finish(w.root)
    return Path(out)


def random_rigid(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) a uniformly random rotation and a translation of a few object sizes."""
    from scipy.spatial.transform import Rotation

    S = np.eye(4)
    S[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    S[:3, 3] = rng.normal(0.0, 2.0, 3)
    return S


def relabel_as_sfm(src: str | Path, out: str | Path, seed: int = 0, keep_masks: bool = True) -> Path:
    """Rewrite a rendered dataset as sfm-labels writes SfM labels, one arbitrary world frame per object.

    ``cam_from_world`` of each view becomes ``cam_from_world @ inv(S_obj)`` for a random
    rigid ``S_obj`` per object (new world = ``S_obj`` old world): relative poses between
    views of one object are unchanged, the canonical frame is gone. Images, K and pairs
    are kept; landmarks are dropped; masks too unless ``keep_masks`` (sfm-labels writes
    masks when given ``--masks``).
    """
    import cv2

    from kpn_core.dataset import load_dataset

    data = load_dataset(src)
    rng = np.random.default_rng(seed)
    frames = {obj: random_rigid(rng) for obj in sorted({v.object for v in data.views.values()})}

    def views():
        for v in data.views.values():
            rgb = cv2.cvtColor(cv2.imread(str(v.image), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            mask = cv2.imread(str(v.mask), cv2.IMREAD_GRAYSCALE) > 0 if keep_masks and v.mask is not None else None
            T = v.cam_from_world @ np.linalg.inv(frames[v.object])
            yield v.id.replace("/", "_"), rgb, mask, v.K, T, v.object, {"source_image": v.id}

    size = data.meta["image_size"][0]
    ids = {v.id: v.id.replace("/", "_") for v in data.views.values()}
    return export_dataset(out, sfm_meta(size, data.meta["category"]), views(),
                          [(ids[a], ids[b]) for a, b in data.pairs], lambda root: None)
