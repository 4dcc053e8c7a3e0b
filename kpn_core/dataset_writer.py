"""Writing a kpn dataset (format v1, kpn_core.dataset): records in canonical order, atomically.

:func:`view_record` makes a views.jsonl record; :class:`DatasetWriter` builds the dataset
in a hidden temporary sibling directory, validates it with the loader and renames it into
place, under an output lock, so an interrupted or concurrent writer never leaves a
directory that looks complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .dataset import FORMAT_NAME, FORMAT_VERSION, load_dataset, validate_meta
from .files import OutputLock, rename_noreplace, umask_mode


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
