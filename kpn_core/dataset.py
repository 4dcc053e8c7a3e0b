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

import contextlib
import json
import os
import re
import shutil
import struct
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .files import OutputLock, rename_noreplace, umask_mode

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


def _confined(root: Path, rel: Any, what: str, where: str) -> Path:
    """``root / rel`` if it names a file inside the dataset folder, symlinks resolved.

    Absolute paths, ``..`` escapes and symlinks leading out of ``root`` are refused:
    a dataset is a folder, and a consumer must never read (train on, or copy into a
    report) a file outside it because a record said so.
    """
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{where}: {what} must be a non-empty relative path, got {rel!r}")
    if os.path.isabs(rel):
        raise DatasetError(f"{where}: {what} path {rel!r} is absolute; paths must be relative to the dataset folder")
    path = root / rel
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root:
        raise DatasetError(f"{where}: {what} path {rel!r} resolves outside the dataset folder {root} (to {real})")
    return path


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def png_header(path: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of a complete PNG file, read from its header; checks the file ends with IEND.

    A cheap check (two small reads) that every file of a dataset is a whole PNG of the
    right size, done at load so a bad file is found before training, not hours in.

    Raises:
        ValueError: not a regular file, not a PNG, or truncated (the reason names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: not a regular file")
    with p.open("rb") as f:
        head = f.read(24)
        if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
            raise ValueError(f"{p}: not a PNG file")
        w, h = struct.unpack(">II", head[16:24])
        f.seek(0, os.SEEK_END)
        if f.tell() < 24 + len(PNG_IEND):
            raise ValueError(f"{p}: truncated PNG file")
        f.seek(-len(PNG_IEND), os.SEEK_END)
        if f.read() != PNG_IEND:
            raise ValueError(f"{p}: truncated PNG file (no IEND chunk at its end)")
    if w == 0 or h == 0:
        raise ValueError(f"{p}: PNG of size {w}x{h}")
    return int(h), int(w)


JPEG_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".jfif")


def check_image_file(path: str | os.PathLike) -> Path:
    """Refuse what must not be decoded as an image: a missing or non-regular file (a FIFO
    would block ``imread`` forever, a device could be endless) or a truncated JPEG.

    libjpeg decodes a truncated JPEG to an image that is grey below the cut and only
    prints a warning; here a JPEG must end with its EOI marker (``FF D9``, trailing
    zero padding allowed), and one with other bytes after it (some cameras append
    data) is decoded by Pillow, which raises on a truncated file. A truncated PNG is
    refused by the decoder itself (``cv2.imread`` returns None).

    Returns:
        ``path`` as a Path.
    Raises:
        ValueError: naming the file and the problem.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror})") from None
    import stat as _stat

    if not _stat.S_ISREG(st.st_mode):
        raise ValueError(f"{p}: not a regular file (a pipe, device or folder is not read as an image)")
    try:
        with p.open("rb") as f:
            head = f.read(3)
            if head[:2] != b"\xff\xd8":
                return p
            f.seek(max(0, st.st_size - 4096))
            tail = f.read().rstrip(b"\x00")
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror})") from None
    if tail.endswith(b"\xff\xd9"):
        return p
    try:
        from PIL import Image, ImageFile

        ImageFile.LOAD_TRUNCATED_IMAGES = False
        with Image.open(p) as im:
            im.load()
    except Exception as e:  # OSError "image file is truncated", SyntaxError, ...
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{p}: truncated or corrupt JPEG ({why})") from None
    return p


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
    image = _confined(root, record["image"], "image", where)
    mask = None if record["mask"] is None else _confined(root, record["mask"], "mask", where)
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
    for lineno, record in _read_jsonl(views_path):
        where = f"{views_path}:{lineno}"
        view = parse_view(record, root, where, n_lm, check_files)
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


def is_dataset(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder whose meta.json says it is a kpn dataset (what
    ``overwrite`` may replace)."""
    meta = Path(path) / "meta.json"
    try:
        return Path(path).is_dir() and json.loads(meta.read_text()).get("format") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


class DatasetWriter:
    """Build a dataset in a temporary directory and move it into place atomically.

    Usage::

        with DatasetWriter(out, meta) as w:
            w.write_image("images/0001.png", rgb)       # relative path inside the dataset
            w.add_view(view_record(...))
            w.add_pair("0001", "0002")
        # commit happens on a clean exit of the with-block; on an exception the
        # temporary directory is deleted and ``out`` is left untouched.

    ``out`` must not exist unless ``overwrite`` is true, and then it must be a kpn
    dataset (``meta.json`` says so) or an empty folder: a folder of anything else is
    never deleted. The old dataset is replaced only after the new one is complete.
    While writing, ``.<out name>.kpn-lock`` next to ``out`` is locked, so a second
    writer into the same ``out`` fails at once; something that appears at ``out``
    meanwhile is never replaced (without ``overwrite``) and the commit fails instead.
    Temporary folders ``.kpn-tmp-<out name>.XXXXXXXX`` left by a killed writer are
    removed by the next writer of the same ``out``.
    """

    def __init__(self, out: str | os.PathLike, meta: dict, overwrite: bool = False):
        self.out = Path(out)
        self.overwrite = overwrite
        self._check_replaceable()
        self.meta = validate_meta(
            {"format": FORMAT_NAME, "version": FORMAT_VERSION, **meta}, "meta given to DatasetWriter"
        )
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._lock = OutputLock(self.out, "dataset")
        self._committed = False
        self._views = self._pairs = None
        try:
            self._check_replaceable()  # again, now that no other kpn writer can change it
            self._remove_stale()
            self.tmp = Path(tempfile.mkdtemp(prefix=f".kpn-tmp-{self.out.name}.", dir=self.out.parent))
            self._views = (self.tmp / "views.jsonl").open("w")
            self._pairs = (self.tmp / "pairs.jsonl").open("w")
        except BaseException:
            if hasattr(self, "tmp"):
                shutil.rmtree(self.tmp, ignore_errors=True)
            self._lock.release()
            raise
        self._ids: set[str] = set()

    def _check_replaceable(self) -> None:
        if not os.path.lexists(self.out):
            return
        if not self.overwrite:
            raise FileExistsError(f"{self.out} already exists (pass overwrite / --force to replace it)")
        if self.out.is_symlink() or not self.out.is_dir():
            raise FileExistsError(f"{self.out} exists and is not a kpn dataset folder; refusing to replace it")
        if not is_dataset(self.out) and any(self.out.iterdir()):
            raise FileExistsError(
                f"{self.out} exists and is not a kpn dataset (no kpn meta.json); refusing to replace it "
                f"even with --force: remove it yourself or choose another path"
            )

    def _remove_stale(self) -> None:
        """Temporary folders of an earlier, killed writer of this ``out`` (we hold the lock)."""
        pattern = re.compile(rf"^\.kpn-(tmp|old)-{re.escape(self.out.name)}\.[a-z0-9_]{{8}}$")
        for p in self.out.parent.iterdir():
            if pattern.match(p.name) and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)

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
            raise OSError(f"could not write {self.tmp / rel} (disk full or not writable?)")
        return rel

    def add_view(self, record: dict) -> None:
        if record["id"] in self._ids:
            raise ValueError(f"duplicate view id {record['id']!r}")
        self._ids.add(record["id"])
        self._views.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")

    def add_pair(self, a: str, b: str) -> None:
        self._pairs.write(json.dumps({"a": a, "b": b}) + "\n")

    def commit(self) -> Path:
        """Validate what was written and move it to ``out``; returns ``out``.

        Raises:
            FileExistsError: something that is not ours appeared at ``out`` meanwhile.
        """
        self._views.close()
        self._pairs.close()
        (self.tmp / "meta.json").write_text(json.dumps(self.meta, indent=2, allow_nan=False) + "\n")
        load_dataset(self.tmp)  # never publish something our own loader rejects
        os.chmod(self.tmp, umask_mode(0o777))  # mkdtemp made it 0700
        try:
            self._check_replaceable()
        except FileExistsError as e:
            raise FileExistsError(f"{e} (it appeared while the dataset was being written)") from None
        if os.path.lexists(self.out):
            old = Path(tempfile.mkdtemp(prefix=f".kpn-old-{self.out.name}.", dir=self.out.parent))
            os.rename(self.out, old / "data")  # a rename inside one folder: atomic
            try:
                rename_noreplace(self.tmp, self.out)
            except BaseException:
                os.rename(old / "data", self.out)  # put the old one back
                shutil.rmtree(old, ignore_errors=True)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            try:
                rename_noreplace(self.tmp, self.out)
            except FileExistsError:
                raise FileExistsError(
                    f"{self.out} appeared while the dataset was being written; not replaced"
                ) from None
        self._committed = True
        self._lock.release()
        return self.out

    def abort(self) -> None:
        """Remove the temporary folder and release the lock, even when closing files fails
        (a full disk makes the final flush fail)."""
        try:
            for f in (self._views, self._pairs):
                if f is not None and not f.closed:
                    with contextlib.suppress(OSError):
                        f.close()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self._lock.release()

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
