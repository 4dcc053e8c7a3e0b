"""The kpn dataset format, version 1: one format for renders and SfM labels.

A dataset is a directory (see docs/dataset-format.md)::

    meta.json      {"format": "kpn-dataset", "version": 1, "image_size": [H, W], ...}
    views.jsonl    one view per line: id, image, mask, K, cam_from_world, object, landmarks?
    pairs.jsonl    one training pair per line: {"a": view id, "b": view id}
    images/ ...    PNG files referenced by relative path

Producers write through :class:`kpn_core.dataset_writer.DatasetWriter`, which builds
the dataset in a hidden temporary sibling directory and renames it into place only when
it commits, so an interrupted run never leaves a directory that looks complete.
Consumers call :func:`load_dataset`, which validates every record and raises
:class:`DatasetError` naming the file and line; the image files' own checks are
kpn_core.image_files.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .image_files import png_header

FORMAT_NAME = "kpn-dataset"
FORMAT_VERSION = 1
SOURCES = ("render", "sfm")
META_KEYS = ("format", "version", "image_size", "category", "source", "landmark_names")
VIEW_KEYS = ("id", "image", "mask", "K", "cam_from_world", "object")


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message names file and line."""


@dataclass(frozen=True)
class View:
    """One stored image with its camera.

    Attributes:
        id: unique view id.
        image: absolute path of the RGB PNG.
        mask: absolute path of the silhouette PNG (nonzero = object), or None.
        K: (3, 3) float64 intrinsics in pixels of the stored image.
        cam_from_world: (4, 4) float64, OpenCV camera axes.
        object: instance id; views of one object share its world frame.
        landmarks: (L, 3) float64 named points in the world/object frame, or None.
        extra: every other key of the record, untouched (e.g. "source_image").
    """

    id: str
    image: Path
    mask: Path | None
    K: np.ndarray
    cam_from_world: np.ndarray
    object: str
    landmarks: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Dataset:
    """A loaded, validated dataset."""

    root: Path
    meta: dict
    views: dict[str, View]
    pairs: list[tuple[str, str]]

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of every stored image."""
        h, w = self.meta["image_size"]
        return int(h), int(w)

    @property
    def canonical_frame(self) -> bool:
        """Whether the world frame is the canonical object frame (+x front, +z up), so
        true orientation flags exist: ``meta["canonical_frame"]`` when present, else
        renders are and SfM scenes are not."""
        return bool(self.meta.get("canonical_frame", self.meta["source"] == "render"))

    @property
    def landmark_names(self) -> list[str]:
        return list(self.meta.get("landmark_names", []))

    def objects(self) -> list[str]:
        """Instance ids in first-seen order."""
        return list(dict.fromkeys(v.object for v in self.views.values()))


# ----------------------------------------------------------------------------- validation


def _matrix(value: Any, shape: tuple[int, int], what: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {what} is not a numeric matrix: {str(value)[:80]}") from None
    if arr.shape != shape:
        raise DatasetError(f"{where}: {what} must have shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{where}: {what} has a non-finite number")
    return arr


_EYE3, _LAST_ROW = np.eye(3), np.array([0.0, 0.0, 0.0, 1.0])


def _off(a: np.ndarray, b: Any) -> float:
    """Largest absolute difference (np.allclose is ten times slower on 3x3 matrices)."""
    return float(np.abs(a - b).max())


def _check_rigid(T: np.ndarray, where: str) -> None:
    R = T[:3, :3]
    if _off(R @ R.T, _EYE3) > 1e-4 or np.linalg.det(R) < 0:
        raise DatasetError(f"{where}: cam_from_world[:3, :3] is not a rotation matrix")
    if _off(T[3], _LAST_ROW) > 1e-5:
        raise DatasetError(f"{where}: cam_from_world's last row must be [0, 0, 0, 1]")


def _check_K(K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or _off(K[2], _LAST_ROW[1:]) > 1e-5 or K[1, 0] != 0:
        raise DatasetError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")


def _read_jsonl(path: Path) -> Iterable[tuple[int, dict]]:
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    with path.open() as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}:{lineno}: invalid JSON ({e.msg})") from None
            if not isinstance(record, dict):
                raise DatasetError(f"{path}:{lineno}: expected a JSON object")
            yield lineno, record


def _confined(root: Path, rel: Any, what: str, where: str, real_root: str | None = None) -> Path:
    """``root / rel`` if it names a file inside the dataset folder, symlinks resolved.

    Absolute paths, ``..`` escapes and symlinks leading out of ``root`` are refused:
    a dataset is a folder, and a consumer must never read (train on, or copy into a
    report) a file outside it because a record said so. ``real_root`` is
    ``os.path.realpath(root)`` when the caller has it (a dataset's records share it).
    """
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{where}: {what} must be a non-empty relative path, got {rel!r}")
    if os.path.isabs(rel):
        raise DatasetError(f"{where}: {what} path {rel!r} is absolute; paths must be relative to the dataset folder")
    path = root / rel
    real_root = os.path.realpath(root) if real_root is None else real_root
    # Usually no part is a link or "..": then root/rel is inside, and resolving it is not needed.
    inside = real_root
    for part in rel.split("/"):
        inside = os.path.join(inside, part)
        if part == ".." or os.path.islink(inside):
            break
    else:
        return path
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root:
        raise DatasetError(f"{where}: {what} path {rel!r} resolves outside the dataset folder {root} (to {real})")
    return path


def _check_image_files(views: dict[str, View], sources: dict[str, str], size: tuple[int, int]) -> None:
    """Every image and mask a whole PNG of ``size`` (H, W); all problems reported at once."""
    problems: list[str] = []
    for view in views.values():
        for p, what in ((view.image, "image"), (view.mask, "mask")):
            if p is None:
                continue
            try:
                hw = png_header(p)
            except (ValueError, OSError) as e:
                problems.append(f"{sources[view.id]}: {what} {e}")
                continue
            if hw != size:
                problems.append(
                    f"{sources[view.id]}: {what} {p} is {hw[1]}x{hw[0]}, but meta.json image_size says "
                    f"{size[1]}x{size[0]} (W x H)"
                )
    if problems:
        shown = "; ".join(problems[:5])
        more = f"; and {len(problems) - 5} more" if len(problems) > 5 else ""
        raise DatasetError(f"{len(problems)} bad image file(s): {shown}{more}")


def validate_meta(meta: Any, where: str) -> dict:
    """Check a meta.json object; returns it unchanged."""
    if not isinstance(meta, dict):
        raise DatasetError(f"{where}: expected a JSON object")
    for key in META_KEYS:
        if key not in meta:
            raise DatasetError(f"{where}: missing key {key!r}")
    if meta["format"] != FORMAT_NAME:
        raise DatasetError(f"{where}: format is {meta['format']!r}, expected {FORMAT_NAME!r}")
    if meta["version"] != FORMAT_VERSION:
        raise DatasetError(f"{where}: version {meta['version']!r} is not supported (this kpn reads {FORMAT_VERSION})")
    size = meta["image_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise DatasetError(f"{where}: image_size must be [H, W] with positive integers, got {size!r}")
    if meta["source"] not in SOURCES:
        raise DatasetError(f"{where}: source must be one of {list(SOURCES)}, got {meta['source']!r}")
    if not isinstance(meta["landmark_names"], list):
        raise DatasetError(f"{where}: landmark_names must be a list")
    return meta


def parse_view(
    record: dict,
    root: Path,
    where: str,
    n_landmarks: int | None,
    check_files: bool = True,
    real_root: str | None = None,
) -> View:
    """Validate one views.jsonl record and turn it into a :class:`View` (``real_root``: see :func:`_confined`)."""
    for key in VIEW_KEYS:
        if key not in record:
            raise DatasetError(f"{where}: missing key {key!r}")
    if not isinstance(record["id"], str) or not record["id"]:
        raise DatasetError(f"{where}: id must be a non-empty string")
    K = _matrix(record["K"], (3, 3), "K", where)
    _check_K(K, where)
    T = _matrix(record["cam_from_world"], (4, 4), "cam_from_world", where)
    _check_rigid(T, where)
    image = _confined(root, record["image"], "image", where, real_root)
    mask = None if record["mask"] is None else _confined(root, record["mask"], "mask", where, real_root)
    if check_files:
        for p, what in ((image, "image"), (mask, "mask")):
            if p is not None and not p.is_file():
                why = "is not a regular file" if os.path.lexists(p) else "is missing"
                raise DatasetError(f"{where}: {what} file {p} {why}")
    landmarks = None
    if record.get("landmarks") is not None:
        lm = record["landmarks"]
        n = len(lm) if isinstance(lm, list) else -1
        if n_landmarks is not None and n != n_landmarks:
            raise DatasetError(f"{where}: {n} landmarks, but meta.json names {n_landmarks}")
        landmarks = _matrix(lm, (n, 3), "landmarks", where)
    extra = {k: v for k, v in record.items() if k not in VIEW_KEYS and k != "landmarks"}
    return View(str(record["id"]), image, mask, K, T, str(record["object"]), landmarks, extra)


def load_dataset(root: str | os.PathLike, check_files: bool = True) -> Dataset:
    """Load and validate a dataset directory.

    Args:
        root: the dataset directory.
        check_files: also check that every image and mask file is a whole PNG of the
            size ``meta.json`` gives (header and end read, not decoded); all bad files
            are reported in one error.
    Raises:
        DatasetError: naming the file (and line) of the first problem found. Image and
        mask paths must resolve inside ``root`` (symlinks included) whatever ``check_files``.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a dataset directory")
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path}: file is missing (is {root} a kpn dataset?)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{meta_path}:{e.lineno}: invalid JSON ({e.msg})") from None
    validate_meta(meta, str(meta_path))
    n_lm = len(meta["landmark_names"]) or None

    views: dict[str, View] = {}
    sources: dict[str, str] = {}
    views_path = root / "views.jsonl"
    real_root = os.path.realpath(root)
    for lineno, record in _read_jsonl(views_path):
        where = f"{views_path}:{lineno}"
        view = parse_view(record, root, where, n_lm, check_files, real_root)
        if view.id in views:
            raise DatasetError(f"{where}: duplicate view id {view.id!r}")
        views[view.id] = view
        sources[view.id] = where
    if not views:
        raise DatasetError(f"{views_path}: no views")
    if check_files:
        _check_image_files(views, sources, (int(meta["image_size"][0]), int(meta["image_size"][1])))

    pairs: list[tuple[str, str]] = []
    pairs_path = root / "pairs.jsonl"
    for lineno, record in _read_jsonl(pairs_path):
        where = f"{pairs_path}:{lineno}"
        for key in ("a", "b"):
            if key not in record:
                raise DatasetError(f"{where}: missing key {key!r}")
            if record[key] not in views:
                raise DatasetError(f"{where}: {key} = {record[key]!r} is not a view id in views.jsonl")
        a, b = views[record["a"]], views[record["b"]]
        if a.id == b.id:
            raise DatasetError(f"{where}: pair of view {a.id!r} with itself (a and b must differ)")
        if a.object != b.object:
            raise DatasetError(f"{where}: pair joins views of different objects ({a.object!r}, {b.object!r})")
        pairs.append((a.id, b.id))
    return Dataset(root, meta, views, pairs)
