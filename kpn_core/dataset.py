"""The kpn dataset format, version 1: one format for renders and SfM labels.

A dataset is a directory (see docs/dataset-format.md)::

    meta.json      {"format": "kpn-dataset", "version": 1, "image_size": [H, W], ...}
    views.jsonl    one view per line: id, image, mask, K, cam_from_world, object, landmarks?
    pairs.jsonl    one training pair per line: {"a": view id, "b": view id}
    images/ ...    PNG files referenced by relative path

Producers write through :class:`DatasetWriter`, which builds the dataset in a
hidden temporary sibling directory and renames it into place only when
:meth:`DatasetWriter.commit` is called, so an interrupted run never leaves a
directory that looks complete. Consumers call :func:`load_dataset`, which
validates every record and raises :class:`DatasetError` naming the file and line.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .files import umask_mode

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


def _check_rigid(T: np.ndarray, where: str) -> None:
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise DatasetError(f"{where}: cam_from_world[:3, :3] is not a rotation matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(f"{where}: cam_from_world's last row must be [0, 0, 0, 1]")


def _check_K(K: np.ndarray, where: str) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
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


def parse_view(record: dict, root: Path, where: str, n_landmarks: int | None, check_files: bool = True) -> View:
    """Validate one views.jsonl record and turn it into a :class:`View`."""
    for key in VIEW_KEYS:
        if key not in record:
            raise DatasetError(f"{where}: missing key {key!r}")
    if not isinstance(record["id"], str) or not record["id"]:
        raise DatasetError(f"{where}: id must be a non-empty string")
    K = _matrix(record["K"], (3, 3), "K", where)
    _check_K(K, where)
    T = _matrix(record["cam_from_world"], (4, 4), "cam_from_world", where)
    _check_rigid(T, where)
    image = root / str(record["image"])
    mask = None if record["mask"] is None else root / str(record["mask"])
    if check_files:
        for p, what in ((image, "image"), (mask, "mask")):
            if p is not None and not p.is_file():
                raise DatasetError(f"{where}: {what} file {p} is missing")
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
        check_files: also check that every image and mask file exists.
    Raises:
        DatasetError: naming the file (and line) of the first problem found.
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
    views_path = root / "views.jsonl"
    for lineno, record in _read_jsonl(views_path):
        where = f"{views_path}:{lineno}"
        view = parse_view(record, root, where, n_lm, check_files)
        if view.id in views:
            raise DatasetError(f"{where}: duplicate view id {view.id!r}")
        views[view.id] = view
    if not views:
        raise DatasetError(f"{views_path}: no views")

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
        if a.object != b.object:
            raise DatasetError(f"{where}: pair joins views of different objects ({a.object!r}, {b.object!r})")
        pairs.append((a.id, b.id))
    return Dataset(root, meta, views, pairs)


# ----------------------------------------------------------------------------- writing


def _finite_list(a: np.ndarray) -> list:
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("refusing to write a non-finite number")
    return [[float(x) for x in row] for row in a] if a.ndim == 2 else [float(x) for x in a]


def view_record(
    view_id: str,
    image: str,
    mask: str | None,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    object_id: str,
    landmarks: np.ndarray | None = None,
    **extra: Any,
) -> dict:
    """A views.jsonl record with the keys in canonical order."""
    rec: dict[str, Any] = {
        "id": view_id,
        "image": image,
        "mask": mask,
        "K": _finite_list(K),
        "cam_from_world": _finite_list(cam_from_world),
        "object": object_id,
    }
    if landmarks is not None:
        rec["landmarks"] = _finite_list(landmarks)
    rec.update(extra)
    return rec


class DatasetWriter:
    """Build a dataset in a temporary directory and move it into place atomically.

    Usage::

        with DatasetWriter(out, meta) as w:
            w.write_image("images/0001.png", rgb)       # relative path inside the dataset
            w.add_view(view_record(...))
            w.add_pair("0001", "0002")
        # commit happens on a clean exit of the with-block; on an exception the
        # temporary directory is deleted and ``out`` is left untouched.

    ``out`` must not exist unless ``overwrite`` is true; then the old dataset is
    replaced only after the new one is complete.
    """

    def __init__(self, out: str | os.PathLike, meta: dict, overwrite: bool = False):
        self.out = Path(out)
        if self.out.exists() and not overwrite:
            raise FileExistsError(f"{self.out} already exists (pass overwrite / --force to replace it)")
        self.meta = validate_meta(
            {"format": FORMAT_NAME, "version": FORMAT_VERSION, **meta}, "meta given to DatasetWriter"
        )
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".kpn-tmp-{self.out.name}-", dir=self.out.parent))
        self._views = (self.tmp / "views.jsonl").open("w")
        self._pairs = (self.tmp / "pairs.jsonl").open("w")
        self._ids: set[str] = set()
        self._committed = False

    @property
    def root(self) -> Path:
        """Directory into which files are being written (temporary until commit)."""
        return self.tmp

    def path(self, rel: str) -> Path:
        """Absolute temporary path of a dataset-relative file, creating its folder."""
        p = self.tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_image(self, rel: str, image: np.ndarray) -> str:
        """Write an (H, W, 3) RGB uint8 image or an (H, W) uint8 mask as PNG."""
        import cv2

        img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(self.path(rel)), img):
            raise OSError(f"could not write {rel}")
        return rel

    def add_view(self, record: dict) -> None:
        if record["id"] in self._ids:
            raise ValueError(f"duplicate view id {record['id']!r}")
        self._ids.add(record["id"])
        self._views.write(json.dumps(record, separators=(",", ":")) + "\n")

    def add_pair(self, a: str, b: str) -> None:
        self._pairs.write(json.dumps({"a": a, "b": b}) + "\n")

    def commit(self) -> Path:
        """Validate what was written and move it to ``out``; returns ``out``."""
        self._views.close()
        self._pairs.close()
        (self.tmp / "meta.json").write_text(json.dumps(self.meta, indent=2) + "\n")
        load_dataset(self.tmp)  # never publish something our own loader rejects
        os.chmod(self.tmp, umask_mode(0o777))  # mkdtemp made it 0700
        if self.out.exists():
            old = self.out.with_name(f".kpn-tmp-old-{self.out.name}-{os.getpid()}")
            os.rename(self.out, old)
            os.rename(self.tmp, self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.tmp, self.out)
        self._committed = True
        return self.out

    def abort(self) -> None:
        for f in (self._views, self._pairs):
            if not f.closed:
                f.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None and not self._committed:
            try:
                self.commit()
            except BaseException:
                self.abort()
                raise
        elif not self._committed:
            self.abort()

